# Plastic bottles (PET, HDPE): gripped across the short side, light force.
category: plastic_bottle
labels: [plastic_bottle]
enabled: true
priority: 6
bin: plastic
tool: gripper
gripper: {force_n: 10, opening_margin: 0.10, close_ms: 150}
release_ms: 80
speed_scale: 1.0
size: {width_mm: [45, 90], length_mm: [140, 300]}   # plausible short / long edge seen on the belt; outside: not picked (merged or partial view)
