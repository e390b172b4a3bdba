# UrbanNav Hong Kong drives (IPNL-POLYU/UrbanNavDataset): u-blox M8T / F9P RINEX (GPS +
# BeiDou), ROS1 bag with /velodyne_points (HDL-32E) and /imu/data (Xsens), NovAtel SPAN-CPT
# truth. Step by step in docs/urbannav.md. Use with: fgnss solve --config urbannav ...
gnss:
  systems: [G, C]            # the M8T tracks GPS + BeiDou
  elevation_mask_deg: 15.0   # a moving car in TST: 20 deg leaves too few satellites at times
  weighting: paper           # eq. (8) C/N0-elevation weights
gating:
  detector: bus+map          # LiDAR boxes ray-traced with the INS yaw + the static map
  policy: drop               # dropped NLOS; `inflate` keeps them at sigma x 32
lidar:
  ego_box_m: [-2.5, 2.5, -1.2, 1.2]  # the data-collection car around the roof LiDAR
graph:
  robust_kernel: cauchy      # tst2019 fgo: 3D MAE 9.87 m, RMS H 5.22 m (huber 13.12 / 8.78)
  motion: dynamic            # a drive: no drive-level static assumption (stops are detected)
extrinsics:
  # UrbanNav-HK extrinsic.yaml (HK-Medium-Urban-1 / TST-20210517): body = the Xsens IMU;
  # ANTENNA_T_IMU translation (x right, y forward, z up) = (0, 0.86, -0.31) m, "measured
  # manually (+-0.1)". Read as the IMU seen from the antenna, the antenna sits 0.86 m behind
  # and 0.31 m above the IMU: (-0.86, 0, 0.31) in our body frame (x forward, y left, z up).
  # The SPAN truth is 0.14 m above the IMU (body_T_SPAN); the remaining 0.14 m is left to
  # the truth comparison. Check both against your drive's extrinsic.yaml.
  # The graph modes estimate the body origin (the IMU); the epoch solvers the antenna.
  lidar_xyz_m: [0.0, 0.0, 0.28]    # CENTER_LiDAR_T_IMU: the HDL-32E 0.28 m above the IMU
  lidar_rpy_deg: [0.0, 0.0, 0.0]
  antenna_xyz_m: [-0.86, 0.0, 0.31]
output:
  methods: [ls, ls-ef, wls-ef, wls-ef-ne, fgo, fgo-ne, isam2-ne]
