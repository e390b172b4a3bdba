# fgnss default configuration. Every key is documented in docs/configuration.md.
gnss:
  systems: [G, C]            # RINEX letters: G GPS, R GLONASS, E Galileo, C BeiDou, J QZSS
  elevation_mask_deg: 20.0   # elevation filter of the -EF methods (paper: ele_thres 20 deg)
  weighting: paper           # paper = eq. (8) | rtklib = RTKLIB 2.4.3 SPP variance | unit
  iono: klobuchar            # klobuchar | none
  tropo: saastamoinen        # saastamoinen | none
  snr_threshold_dbhz: 45.0   # SNR_threshold of the paper's exclusion criterion (Table I)
  compat: icd                # icd = follow the ICDs | rtklib = reproduce RTKLIB 2.4.3's choices
  paper_weight:              # eq. (8); T is not in Table I (50 = the authors' own code)
    T_dbhz: 50.0
    a: 30.0
    A: 32.0
    F_dbhz: 10.0
  rtklib_weight:
    err: [100.0, 0.003, 0.003]
    efact_glonass: 1.5
  sigma0_m: 1.0              # scale of unit/paper variances (m), used by the factor graph
  humidity: 0.7              # Saastamoinen relative humidity
  use_unhealthy: false
  exclude: []                # satellites removed in every epoch, e.g. [G23, C07]
  min_cn0_dbhz: 0.0          # C/N0 mask (0 = none)
  fde: none                  # none | raim: exclude the worst satellite while the chi-square test fails
  chi2_alpha: 0.001          # false-alarm rate of each fix's chi-square test (RTKLIB: 0.001)
  fde_max_exclusions: 5      # satellites FDE may exclude from one epoch
solver:
  max_iter: 10               # Gauss-Newton iterations before the Levenberg-Marquardt fallback
  tol_m: 1.0e-4              # Gauss-Newton convergence: |dx| below this (m)
  lm_max_iter: 50
  lm_rel_tol: 1.0e-12        # LM relative step criterion |h| <= eps (|x| + eps)
  max_gdop: 30.0             # epochs with a larger GDOP get status high_gdop (RTKLIB: 30)
gating:
  detector: bus+map          # bus (paper's Alg. 3) | bus-ray | panorama | map | bus+map | none
  map_test: ray              # map detectors: ray (height-map skyline) | panorama (Kumar)
  facade_extension_m: 60.0   # map: a facade whose top the top beam cut may go this much higher
  cn0_drop_db: 5.0           # map: under such a facade, NLOS if this far below line-of-sight C/N0
  policy: drop               # drop | robust | inflate
  theta_thres_deg: 5.0
  s_threshold: 10.0
  max_pdop: 10.0             # geometry guard: never drop below 4 + (systems - 1) or above this PDOP
  inflate_factor: 1000.0     # inflate (and the guard): variance factor of gated observations
  huber_k: 1.345             # robust, epoch solvers: Huber threshold on normalised residuals
  irls_iterations: 3         # robust, epoch solvers: re-weighting passes
graph:
  robust_kernel: cauchy      # cauchy | huber | dcs | gm | tukey | none (docs/graph.md)
  robust_all: true           # drive graphs: kernel on every pseudorange (else only gated ones)
  accel_psd_m2ps3: 1.0       # constant velocity, white-noise acceleration PSD
  accel_psd_up_m2ps3: 0.01   # its vertical (nav up) component: cars climb gently
  clock_rw_m: 1.0            # receiver clock random walk (m/sqrt(s))
  drift_rw_mps: 0.1          # clock drift random walk (m/s/sqrt(s))
  isb_rw_m: 0.01             # inter-system clock bias random walk (m/sqrt(s)); 0: unlinked
  clock_jump_m: 1000.0       # larger clock steps are treated as receiver clock jumps
  prior_pos_m: 100.0         # first-epoch priors about the WLS fix
  prior_vel_mps: 30.0
  prior_clock_s: 1.0e-2      # first-epoch receiver clock prior (s) about the WLS clock
  prior_drift: 1.0e-5        # first-epoch clock drift prior (s/s)
  static_accel_psd_m2ps3: 1.0e-8  # motion PSD between two epochs of a static drive (m^2/s^3)
  stop_accel_psd_m2ps3: 1.0e-4    # ... between two epochs of a stop in a drive (a car at a light)
  jump_clock_sigma_s: 1.0e-2 # after a receiver clock jump the clock link is this loose (s)
  lag_s: 10.0                # fixed-lag-ne window (s)
  max_gap_s: 120.0          # a longer time gap restarts the graph (status gap_restart)
  relinearize_threshold: 0.5 # iSAM2: relinearise a state that moved more, in metres of range
                             # (m, m/s, clock and drift times c, 10 m per rad of attitude)
  relinearize_skip: 1        # iSAM2: relinearisation check every N updates
  online_extra_updates: 0    # iSAM2: extra relinearisation passes per epoch
  covariance: true           # batch: per-epoch marginal covariances
  batch_rel_tol: 1.0e-4      # optimiser stop (relative cost decrease); 1e-10 for um agreement
  motion: auto               # auto | static | dynamic (zero-velocity factors when static)
  static_spread_m: 30.0      # auto: static when 68 % of WLS fixes lie within this of their median
  zero_velocity_mps: 0.01    # zero-velocity factor sigma (static drives and detected stops)
  stationary_detection: true # moving drives: stops = Doppler speed below stationary_speed_mps ...
  stationary_speed_mps: 0.2  # ... (m/s); a declared stop ends above twice this
  stationary_min_s: 3.0      # ... for at least this long
  stop_pr_corr_s: 30.0       # a stop's pseudorange errors persist this long (s): after its first
                             # epoch each weighs dt/this (0: independent epochs; docs/graph.md)
  doppler: true              # GTSAM DopplerFactors when the observations carry Doppler
  doppler_sigma_mps: 0.2     # range-rate sigma (m/s)
  heading_factor: true       # use the INS yaw: attitude prior on the body pose
  attitude_sigma_deg: [2.0, 2.0, 0.5]  # roll, pitch (level vehicle assumed), yaw
  nonholonomic: true         # with a yaw: velocity across the heading is ~0
  heading_lateral_mps: 0.3   # its sigma (m/s)
extrinsics:                  # sensors in the body frame (x fwd, y left, z up; m, deg)
  lidar_xyz_m: [0.0, 0.0, 0.0]    # LiDAR origin
  lidar_rpy_deg: [0.0, 0.0, 0.0]  # LiDAR to body roll, pitch, yaw
  antenna_xyz_m: [0.0, 0.0, 0.0]  # GNSS antenna: the graph modes estimate the body origin
                             # (e.g. the truth's IMU); by default the antenna is the origin
output:
  methods: [ls, ls-ef, wls-ef]
  truth_max_gap_s: 1.5       # truth is interpolated across gaps no longer than this (s)
  report: true               # report.md + report.html (figures embedded) + plots/
  exports: [kml, geojson, tum]  # per method, besides .csv and RTKLIB .pos: Google Earth,
                             # GeoJSON, TUM trajectory for evo (ENU about the first truth point)
  tum_time: gpst             # TUM timestamps: gpst (s since 1980-01-06) | unix (UTC s since 1970)
