# Table I of Wen et al. (T-ITS 2019): S_threshold and SNR_threshold of the bus criterion,
# swept on the embedded static bus-stop dataset (docs/sweep.md).
drives:
  - name: busstop_static
    dataset: busstop_static
methods: [wls-ef, wls-ef-ne]
set: ["gating.detector=bus"]
grid:
  gating.s_threshold: [10, 300, 1000]     # deg^2 of skyplot area beyond the bus edge
  gnss.snr_threshold_dbhz: [35, 40, 45]   # C/N0 at or above: taken as LOS
