# Safety contacts of the reference cell on the RM-Axis gripper's direct inputs (holding 160,
# "hardware_direct_input" of the vendor SDK's Config.h; int32, high word first like every SDK
# int32).  The reference software reads neither: the wiring is ours, stated here — the e-stop's
# NC channel on input 0, the guard door's safety switch on input 1, each reading 1 while its
# circuit is closed.  A module of its own (a Modbus digital-input block) takes a profile like
# this one with its own address and unit.
name: safety-ref
kind: safety
description: e-stop and guard contacts on the gripper's direct inputs (1 = circuit closed = safe)
default_unit: 2
registers:
  inputs: {address: 160, access: r, width: 32, description: "direct input word, bit i = input i"}
params:
  estop_bit: 0
  guard_bit: 1
