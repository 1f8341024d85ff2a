# Everything else the detector names "other".
category: other
labels: [other]
enabled: true
priority: 2
bin: residual
tool: gripper
gripper: {force_n: 13, opening_margin: 0.10, close_ms: 150}
release_ms: 80
speed_scale: 1.0
size: {width_mm: [30, 110], length_mm: [40, 170]}   # plausible short / long edge seen on the belt; outside: not picked (merged or partial view)
