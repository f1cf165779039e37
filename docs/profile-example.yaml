# Example sweep profile for `thermocal sweep --rig RIG.yaml --profile THIS -o DIR`.
# Times in seconds, temperatures in °C, rates in °C/min.
name: three-point-25-85-m40-25
mode: chamber            # chamber (Modbus) | dryer-freezer (operator mode, see below)
poll_s: 5                # how often PV, SP and the units' temperatures are read

# A step is complete when, continuously for its soak_s:
#   |PV - SP| <= pv_tolerance_c  and  |slope of every unit's own temp_c| <= unit_slope_c_per_min
# (slope fitted over slope_window_s).  Any break or comms outage restarts the soak.
stability:
  pv_tolerance_c: 0.5
  unit_slope_c_per_min: 0.05
  slope_window_s: 120

expected_rate_c_per_min: 3    # only for the time-left estimate of plain steps

steps:
  - {setpoint_c: 25, soak_s: 600}                       # step: SP written at once
  - {ramp_to_c: 85, rate_c_per_min: 2, soak_s: 1800}    # ramp: SP moved at 2 °C/min
  - {setpoint_c: -40, soak_s: 1800}
  - {setpoint_c: 25, soak_s: 600}

# Used only with mode: dryer-freezer (no chamber):
dryer_freezer:
  hot_c: 55            # heat with the hair dryer until every unit is this warm
  span_c: 60           # then freezer; stop when every unit has covered this span ...
  coverage: 0.6        # ... and this fraction of the orientation sphere (72 equal-area cells)
  max_duration_s: 7200
  poll_s: 1

# The rig file provides the safety limits, e.g.
#   chamber:
#     map: watlow-f4            # watlow-f4 | watlow-f4t | generic | path/to/map.yaml
#     transport: tcp            # tcp | rtu | rtu-over-tcp
#     host: 192.168.10.20
#     port: 502
#     device_id: 1
#     setpoint_limits_c: [-45, 90]
#   units:
#     - {id: U0001, rated_temp_c: [-40, 85]}
#   safety:
#     safe_setpoint_c: 25
#     safe_stop: false
#     approach_timeout_s: 1800
#     settle_timeout_s: 7200
#     unit_temp_margin_c: 5
#     comms_lost_timeout_s: 300
