# Reference electric force-controlled two-finger gripper with the suction valve, Modbus RTU
# slave 2 (115200 baud on the reference cell).  The reference publishes the operations, not
# the register numbers; this map is ours: parameters at 0x0100.., state at 0x0200...
name: gripper-ref
kind: gripper
description: force-controlled two-finger gripper, 130 mm opening, integrated suction valve
default_unit: 2
registers:
  command:    {address: 0x0100, access: w, values: {stop: 0, move: 1, push: 2},
               description: "move = go to target opening; push = close with force limit"}
  target:     {address: 0x0101, access: rw, scale: 0.1, unit: mm, min: 0, max: 130}
  force:      {address: 0x0102, access: rw, scale: 0.1, unit: N, min: 0, max: 100}
  push_limit: {address: 0x0103, access: rw, scale: 0.1, unit: mm, min: 0, max: 130,
               description: "a push stops at this opening if nothing is between the fingers"}
  valve:      {address: 0x0104, access: rw, values: {off: 0, on: 1}}
  position:   {address: 0x0200, access: r, scale: 0.1, unit: mm}
  moving:     {address: 0x0201, access: r}
  holding:    {address: 0x0202, access: r, description: "1 = push stopped on an object"}
  fault:      {address: 0x0203, access: r, values: {none: 0, overtemperature: 1, stall: 2}}
params:
  max_opening_mm: 130.0
  max_force_n: 100.0
