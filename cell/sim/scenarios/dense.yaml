# A continuous random feed beyond one robot's capacity: 2 objects/s at 0.3 m/s
# (7200 objects/h against the paper's 979 objects/h), with touching and overlapping objects.
name: dense
seed: 7
belt_speed_mm_s: 300
belt_width_mm: 600
feed:
  kind: continuous
  rate_per_s: 2.0
  duration_s: 0            # forever
  touching: 0.15
  overlapping: 0.05
distractors_per_m: 1
clutter: 0.2
camera:
  resolution: [800, 600]
  mount_deg: 90            # turned on its mount: the 800 px side spans the belt (711 mm > 600 mm wide)
  fps: 15
  focal_px: 900
  exposure_ms: 2
  latency_ms: 60
  jitter_ms: 5
  noise_sigma: 2
truth:
  camera:
    position_mm: [-3.0, 4.0, -5.0]
    rotation_deg: [-0.5, 0.7, -0.9]
    focal_pct: -1.0
    principal_px: [-6.0, 3.0]
    distortion: [-0.11, 0.07, -0.0005, 0.0003, 0.0]
  robot:
    position_mm: [-4.0, 2.0, 1.0]
    yaw_deg: -0.5
  belt:
    direction_deg: -0.6
    tilt_deg: [-0.04, 0.02]
    encoder_pct: 0.8
    drive_speed_pct: -2.0
tools:
  bin_radius_mm: 80
  cup_leak: 0.0
  wrong_tool_success: 0.25
  touch_noise: middle
