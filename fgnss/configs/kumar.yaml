# Kumar, Sato, Oishi, Ikeuchi: NLOS exclusion with a 3D map built by the laser scanner.
# The accumulated static map (fgnss.stages.mapstage) rendered at the antenna as an
# elevation x azimuth occupancy image; a satellite is NLOS when the window about it is
# occupied above the threshold; positioning by WLS (Gauss-Newton, Levenberg-Marquardt
# when it does not converge), without and with the exclusion.
gnss:
  elevation_mask_deg: 15.0
gating:
  detector: map
  map_test: panorama
  panorama_window_deg: 2.0   # the window averaged about each satellite (deg)
  panorama_threshold: 0.3    # its occupied share that means NLOS
  policy: drop
output:
  methods: [wls-ef, wls-ef-ne]
