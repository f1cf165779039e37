# Watlow Series F4 (single-channel ramping controller), static set-point mode.
# Addresses are the register numbers on the wire (0-based PDU addresses), as the
# F4 manual lists them.  Temperatures are signed 16-bit integers in tenths of a
# degree (decimal point setting 0.0): 25.0 degC <-> 250.
#
# The F4 has no single "run" register for static set-point operation (it holds
# the set point written to register 300), so start/stop are not mapped: stop()
# then does nothing and the sweep's safe state is a set point.  Add "run:" with
# the address and values from your controller's manual if you use one.
name: watlow-f4
description: Watlow F4, int16 in tenths of a degree, SP 300, PV 100
table: holding            # holding registers: read with function 3, write with 6/16
word_order: big
registers:
  process_value: {address: 100, type: int16, scale: 0.1, writable: false}
  setpoint:      {address: 300, type: int16, scale: 0.1}
limits_c: [-73.0, 204.0]  # controller-side clamp; the rig's safety limits are tighter
