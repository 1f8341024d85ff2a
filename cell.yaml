# The reference cell of the HECE-IC paper (Omron Hornet 565, Basler camera, RS485 belt).
# Units are in the option names; every option is checked by `cell check`.
name: reference-cell

timing:
  scan_period_ms: 2.0        # PLC scan period
  watchdog_ms: 100           # a scan stalled longer than this faults the cell
  stats_window: 5000         # scans in the rolling lateness/duration statistics
  rt_priority: 0             # SCHED_FIFO priority when the host allows (0 = off)
  # io_rt_priority: 49       # the bus loops and the robot driver (default: rt_priority - 1)
  scan_nice: -10             # without rt_priority: the scan thread's nice (needs CAP_SYS_NICE)
  io_nice: -5                # ... and the bus loops' (the log line scan.priorities says what each got)
  gil_switch_us: 25          # a thread holding the interpreter lock gives it up this soon
  scan_holds_lock: true      # ... but not the scan: from its wake-up to its write it keeps it
  spin_us: 120               # the scan spins (does not sleep) at least this long before a deadline,
  spin_max_us: 1200          # and, with rt_priority, up to this long while the host wakes it late (0: fixed)
  cpu_affinity: auto         # the scan alone on the last CPU (auto, on 2+ CPUs), or e.g. [1]; [] leaves it to the kernel
  other_cpus: auto           # every other thread, the vision worker: the other CPUs (auto), or e.g. [0]
  gc_slack_ms: 1.0           # run the garbage collector only with this much slack left
  shutdown_ms: 2000          # SIGTERM → safe outputs → exit within this
  pick_timeout_ms: 4000      # deadline of any single pick state

buses:
  rs485:                     # belt encoder and conveyor drive share this line
    driver: modbus_rtu
    serial: /dev/ttyUSB0
    baud: 38400
    timeout_ms: 500
  tool485:                   # gripper with valve, vacuum sensor
    driver: modbus_rtu
    serial: /dev/ttyUSB1
    baud: 115200
    timeout_ms: 200

devices:
  encoder:  {kind: encoder,  bus: rs485,   unit: 10, profile: encoder-ref, every: 1, stale_ms: 150}
  conveyor: {kind: conveyor, bus: rs485,   unit: 6,  profile: vfd-ref,     every: 10, stale_ms: 1000}
  gripper:  {kind: gripper,  bus: tool485, unit: 2,  profile: rmaxis-ref,  every: 1, stale_ms: 300}
  vacuum:   {kind: vacuum,   bus: tool485, unit: 3,  profile: vacuum-ref,  every: 1, stale_ms: 300}
  # e-stop and guard contacts, wired to the gripper's direct inputs (the hard-wired safety chain
  # stops the robot on its own; this lets the cell halt, fault and refuse to start with it)
  safety:   {kind: safety,   bus: tool485, unit: 2,  profile: safety-ref,  every: 2, stale_ms: 300}
  robot:    {kind: robot, driver: robot_tcp, host: 192.168.0.10, port: 43000, poll_hz: 40,
             reply_delay_ms: 10, timeout_ms: 500, stale_ms: 200}  # the server sleeps 10 ms per read
  camera:   {kind: camera, driver: opencv, source: "0", latency_ms: 180, fps: 60,
             width: 1600, height: 1200, stale_ms: 1000}

belt:
  nominal_speed_mm_s: 104    # the paper's sorting runs
  max_speed_mm_s: 500        # 30 m/min; faster encoder jumps are rejected as impossible
  speed_pct: 20.8            # drive setpoint that gives the nominal speed
  counts_per_mm: 5.12        # 1024 counts per 200 mm wheel turn (nominal; calibration measures Ke)
  wrap_counts: 51200         # 50 turns of 1024 counts
  width_mm: 600
  forward: true
  on_stop: stop              # belt on stop, fault and SIGTERM: stop | keep

lines:
  upstream_mm: 790           # L1: board camera position → upstream line (nominal)
  downstream_mm: 750         # L2: upstream → downstream line (nominal)

robot:
  home: [0, 0, -790]
  belt_z_mm: -970            # the robot server refuses anything below this
  safe_z_mm: -880            # travel height over the belt
  max_speed_mm_s: 5000       # Hornet 565 class: 5 m/s, 50 m/s² (no faster)
  max_accel_mm_s2: 50000
  travel_speed_pct: 100
  approach_speed_pct: 60
  workspace:
    z_min_mm: -968           # floor, 2 mm above the belt surface
    z_max_mm: -700
    frame_half_mm: 396       # reference server: |x|,|y| <= 396 after rotating the target by -30°
    frame_rotation_deg: -30
    radius_mm: 565           # Hornet 565 working diameter 1130 mm
  kinematics:
    base_radius_mm: 225
    platform_radius_mm: 75
    upper_arm_mm: 315
    lower_arm_mm: 825
    arm_angles_deg: [90, 210, 330]

tools:                       # from the flange, paper eq. 28
  gripper: {rotation_deg: 30, offset_mm: [0, 0, 0]}
  suction: {rotation_deg: 30, offset_mm: [157, 0, -20]}
  max_opening_mm: 130
  empty_below_mm: 8          # fingers closed past this opening → nothing between them

bins:                        # the reference cell's four bins
  - {name: plastic,     at: [-473, 96, -810]}
  - {name: glass_metal, at: [-344, -107, -810]}
  - {name: paper,       at: [-236, -310, -810]}
  - {name: residual,    at: [-131, -485, -810]}

# robots:                    # several robots along this belt (README "Several robots along one belt")
#   degraded: true           # one robot stopped: the others sort on (false: the line stops)
#   line:
#     - {name: r1}           # the sections above and the first robot/gripper/vacuum/safety device
#     - {name: r2, offset_mm: 1200, devices: {robot: robot2, gripper: gripper2, vacuum: vacuum2, safety: safety2}}

vision:
  detector: classical        # classical | onnx
  model: ""                  # ONNX file when detector is onnx
  labels: ""                 # optional labels file (else the model's metadata)
  classes: {}                # the model's class names -> recipe labels, e.g. {bottle: plastic_bottle, can: metal_can}
  threads: 1
  min_confidence: 0.5
  on_down: pause             # vision lost: finish picks in flight, then pause | fault
  restart_backoff_ms: 500
  nice: 10                   # the worker's nice value: the scan and the bus loops have the CPU first

policy:
  name: intercept            # intercept | baseline (the reference software's policy)
  retries: 0                 # re-try a failed pick while the object is in the window
  unknown: skip              # unknown or low-confidence objects: skip | reject
  min_confidence: 0.9        # class confidence (vote over all views) needed to pick: split votes fill wrong bins
                             # (the classical detector; the shipped ONNX model scores lower: 0.5)
  reject_bin: ""
  max_targets: 64
  duplicate_mm: 55

paths:
  calibration: var/calibration.yaml
  recipes: recipes
  stats_db: var/stats.db
  record: ""                 # set to a file to record every scan for replay
  socket: var/cell.sock      # the service uses /run/cell/cell.sock

web:                         # the operator's page and /metrics for Prometheus (served by `cell run`)
  enabled: true
  host: 127.0.0.1            # this machine only; another address (the plant network port) only when written here
  port: 8470
  token_file: ""             # a file holding the operator token: without it the page is read-only
  preview_fps: 4             # camera pictures per second to an open page (none while no page is open)
  push_hz: 4                 # state updates per second to an open page
  metrics: true              # http://host:port/metrics

sim:
  scenario: paper-clean
  host: 127.0.0.1
  modbus_port: 5020
  robot_port: 43000
  frame_port: 43100
  seed: 1
