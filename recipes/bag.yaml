# Plastic bags and film: too thin to grip, picked by suction.
category: bag
labels: [bag, film]
enabled: true
priority: 4
bin: plastic
tool: suction
suction: {target_kpa: -70, weakest_kpa: -60, strongest_kpa: -80, timeout_ms: 600, dwell_ms: 200}
release_ms: 80
speed_scale: 1.0
size: {width_mm: [50, 240], length_mm: [90, 330]}   # plausible short / long edge seen on the belt; outside: not picked (merged or partial view)
