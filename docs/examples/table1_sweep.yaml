# Table I of Wen et al. (T-ITS 2019): S_threshold and SNR_threshold of the bus criterion,
# swept on the embedded static bus-stop dataset (docs/sweep.md).
drives:
  - name: busstop_static
    dataset: busstop_static
methods: [wls-ef, wls-ef-ne]
set: ["gating.detector=bus"]
grid:
  gating.s_threshold: [5, 10, 20]
  gnss.snr_threshold_dbhz: [40, 45, 50]
