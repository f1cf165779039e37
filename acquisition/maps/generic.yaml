# Generic chamber map: a template for other controllers, and the default map of
# the simulated chamber (thermocal chamber-sim).
#
# Each register entry:
#   address   register address on the wire (0-based)
#   type      int16 | uint16 | int32 | uint32 | float32
#   scale     engineering value = raw * scale + offset  (default 1, 0)
#   offset
#   writable  false for read-only registers (default true)
#   run_value / stop_value   for "run": the raw values meaning running / stopped
# Map-level: table (holding | input, which function reads the registers),
# word_order (big | little: which 16-bit word of a 32-bit value comes first),
# limits_c (what the controller itself accepts; the rig's safety limits apply too).
name: generic
description: Generic float32 big-endian map with a run/stop register
table: holding
word_order: big
registers:
  process_value: {address: 0, type: float32, writable: false}
  setpoint:      {address: 2, type: float32}
  run:           {address: 4, type: uint16, run_value: 1, stop_value: 0}
limits_c: [-70.0, 180.0]
