# The paper's condition 2 (Table V): the same feed with leaves and paper scraps and a
# cluttered, stained belt that confuse the detector.
name: paper-complex
seed: 1
belt_speed_mm_s: 104
belt_width_mm: 600
feed:
  kind: rounds
  rounds: 10               # 10 trials of 10 objects = the paper's 100 grasps per method
  per_round: 10
  round_length_mm: 2000    # one round is scattered over this much belt
  round_gap_mm: 1400       # 3.4 m per round at 104 mm/s: ~1100 objects/h presented (paper: 979 sorted/h at 90 %)
  touching: 0.20
  overlapping: 0.05
mix:                       # percent; paper 7 / plastic 53 / metal 13 / fruit 13 / other 15
  carton: 7
  plastic_bottle: 43
  bag: 10
  metal_can: 13
  fruit: 13
  glass_bottle: 6
  other: 8
distractors_per_m: 6          # leaves and scraps per metre of belt
clutter: 0.7
camera:
  resolution: [800, 600]
  mount_deg: 90            # turned on its mount: the 800 px side spans the belt (711 mm > 600 mm wide)
  fps: 15
  focal_px: 900            # nominal; the truth below differs
  exposure_ms: 3
  latency_ms: 60
  jitter_ms: 5
  noise_sigma: 2
truth:                     # true minus nominal: what calibration has to find
  camera:
    position_mm: [4.0, -3.0, 6.0]
    rotation_deg: [0.6, -0.4, 1.2]
    focal_pct: 1.5
    principal_px: [5.0, -4.0]
    distortion: [-0.09, 0.05, 0.0006, -0.0004, 0.0]
  robot:
    position_mm: [3.0, -5.0, 1.5]
    yaw_deg: 0.7
  belt:
    direction_deg: 0.8
    tilt_deg: [0.05, -0.03]
    encoder_pct: -0.6      # worn measuring wheel
    drive_speed_pct: 1.5   # the drive runs the belt 1.5 % faster than its data sheet says
tools:
  bin_radius_mm: 80
  cup_leak: 0.0
  wrong_tool_success: 0.25
  touch_noise: middle      # paper Table II
