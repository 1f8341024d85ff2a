# Reference belt encoder: absolute multi-turn, Modbus RTU slave 10, 38400 baud.
# 1024 counts per turn, 50 turns -> the count wraps at 51200; measuring wheel perimeter 200 mm.
name: encoder-ref
kind: encoder
description: absolute multi-turn belt encoder (1024 counts/turn, 50 turns, 200 mm wheel)
default_unit: 10
registers:
  count:     {address: 0, width: 32, word_order: little, access: r, unit: counts,
              description: "holding 0 = low 16 bits, holding 1 = high 16 bits"}
  mode:      {address: 6, access: w, values: {query: 0}, description: "0 = query (polled) mode"}
  zero:      {address: 8, access: w, values: {zero: 1}, description: "write 1 to zero the count"}
  direction: {address: 9, access: w, values: {ccw_up: 1}, description: "1 = count up counter-clockwise"}
  sample_ms: {address: 10, access: w, unit: ms, description: "sampling time of the encoder's own speed value"}
params:
  counts_per_wrap: 51200
  counts_per_turn: 1024
  perimeter_mm: 200.0
setup:           # written on every (re)connect
  - {register: mode, value: 0}
  - {register: direction, value: 1}
  - {register: sample_ms, value: 10}
