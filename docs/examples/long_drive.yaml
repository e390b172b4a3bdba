# a 900 s drive on a longer waterfront avenue (docs/odometry.md "Open"): fgnss simulate --scenario docs/examples/long_drive.yaml --seed 7 --out DIR
preset: dynamic_drive
name: long_drive
duration_s: 900.0
street:
  length_m: 6500.0
ego:
  stops_x_m: [500.0, 1300.0, 2200.0, 3300.0, 4400.0]
  stop_s: 20.0
buses:
  stops_x_m: [250.0, 700.0, 1000.0, 1400.0, 1900.0, 2600.0, 3100.0, 3800.0, 4600.0, 5200.0]
  moving_count: 900
lidar:
  rate_hz: 1.0
