# Watlow F4T controller.  Temperatures are IEEE-754 float32 in degrees Celsius
# spread over two registers, LOW WORD FIRST (word_order: little).
# Addresses are the register numbers on the wire (0-based PDU addresses).
#
# Profile start/stop registers differ between F4T firmware and configuration, so
# start/stop are not mapped; set "run:" from your controller's manual to use them.
name: watlow-f4t
description: Watlow F4T, float32 low word first, SP 2782, PV 2820
table: holding
word_order: little
registers:
  process_value: {address: 2820, type: float32, writable: false}
  setpoint:      {address: 2782, type: float32}
limits_c: [-73.0, 204.0]
