# Wen, Zhang & Hsu, IEEE T-ITS 2019, Table I parameters.
gnss:
  systems: [G, C]
  elevation_mask_deg: 20.0   # ele_thres
  weighting: paper           # eq. (8)
  snr_threshold_dbhz: 45.0   # SNR_threshold
  paper_weight:
    T_dbhz: 50.0             # not in Table I: value of the authors' GraphGNSSLib
    a: 30.0
    A: 32.0
    F_dbhz: 10.0
gating:
  detector: bus
  policy: drop
  theta_thres_deg: 5.0       # theta_thres
  s_threshold: 10.0          # S_threshold
output:
  methods: [ls, ls-ef, wls-ef]
