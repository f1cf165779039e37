# thermocal settings (read by `thermocal fit/calibrate --params params.yaml` and dvc.yaml).
fit:
  t_ref_c: 25.0        # reference temperature of every polynomial, °C
  drop_nan: false      # true: drop rows with NaN instead of failing
  mounting: null       # e.g. "down=-z,forward=+y": outputs in device axes (right, forward, up)
segmentation: {}       # static detection (see README "Temperature models")
thermal: {}            # bias-vs-temperature model choices and limits
accel: {}              # accelerometer calibration
mag:
  method: auto         # magnetic method (see README "Magnetic calibration")
tables:
  grid_step_c: 1.0     # compensation-table temperature grid, °C
