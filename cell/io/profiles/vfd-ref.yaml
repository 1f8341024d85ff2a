# Reference conveyor drive (VFD), Modbus RTU slave 6, 38400 baud.
# 0x2000/0x2001/0x2101/0x2103 are the reference facts; the status word at 0x3000 is the
# usual one of this drive family (1 fwd, 2 rev, 3 stopped) and is optional for the driver.
name: vfd-ref
kind: conveyor
description: reference conveyor VFD (belt speed ratio 1:10)
default_unit: 6
registers:
  command:     {address: 0x2000, access: w,
                values: {run_forward: 0x0012, run_reverse: 0x0022, stop: 0x0001}}
  setpoint:    {address: 0x2001, access: rw, scale: 0.01, unit: "%", min: 0, max: 100,
                description: "frequency setpoint, percent x 100 (0-10000)"}
  fault:       {address: 0x2101, access: r, values: {none: 0}, description: "error code, 0 = none"}
  output_freq: {address: 0x2103, access: r, scale: 0.01, unit: Hz, description: "output frequency, Hz x 100"}
  status:      {address: 0x3000, access: r,
                values: {running_forward: 1, running_reverse: 2, stopped: 3}}
params:
  rated_hz: 50.0
