# Reproduce RTKLIB 2.4.3 rnx2rtkp single point positioning (L1, broadcast iono, Saastamoinen).
gnss:
  elevation_mask_deg: 15.0
  weighting: rtklib
  compat: rtklib
output:
  methods: [wls-ef]
