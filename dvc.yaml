# Recordings under data/raw/<unit>/*.parquet -> calibrations, tables, reports.
stages:
  calibrate:
    cmd: thermocal calibrate data/raw -o out --params params.yaml
    deps:
      - data/raw
    params:
      - fit
      - segmentation
      - thermal
      - accel
      - mag
      - tables
    outs:
      - out/cal
      - out/tables
      - out/reports
    metrics:
      - out/metrics.json:
          cache: false
