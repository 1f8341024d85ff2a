# Cartons and paper (Tetra Pak, boxes): flat tops, picked by suction.
category: carton
labels: [carton, paper]
enabled: true
priority: 5
bin: paper
tool: suction
suction: {target_kpa: -70, weakest_kpa: -60, strongest_kpa: -80, timeout_ms: 600, dwell_ms: 200}
release_ms: 80
speed_scale: 1.0
size: {width_mm: [45, 125], length_mm: [70, 225]}   # plausible short / long edge seen on the belt; outside: not picked (merged or partial view)
