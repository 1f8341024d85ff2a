# Metal cans.
category: metal_can
labels: [metal_can]
enabled: true
priority: 6
bin: glass_metal
tool: gripper
gripper: {force_n: 13, opening_margin: 0.10, close_ms: 150}
release_ms: 80
speed_scale: 1.0
size: {width_mm: [42, 78], length_mm: [85, 190]}   # plausible short / long edge seen on the belt; outside: not picked (merged or partial view)
