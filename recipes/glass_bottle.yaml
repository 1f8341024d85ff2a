# Glass bottles: heavy and fragile; 20 N holds them, slower moves avoid swinging.
category: glass_bottle
labels: [glass_bottle]
enabled: true
priority: 7
bin: glass_metal
tool: gripper
gripper: {force_n: 20, opening_margin: 0.10, close_ms: 200}
release_ms: 120
speed_scale: 0.6
size: {width_mm: [48, 90], length_mm: [170, 320]}   # plausible short / long edge seen on the belt; outside: not picked (merged or partial view)
