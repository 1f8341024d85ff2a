# Fruit and vegetables: soft, gripped gently.
category: fruit
labels: [fruit, vegetable]
enabled: true
priority: 3
bin: residual
tool: gripper
gripper: {force_n: 8, opening_margin: 0.10, close_ms: 150}
release_ms: 80
speed_scale: 0.8
size: {width_mm: [45, 105], length_mm: [45, 115]}   # plausible short / long edge seen on the belt; outside: not picked (merged or partial view)
