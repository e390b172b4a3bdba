"""The GTSAM engine: per-epoch graphs (`fgo-epoch`), the drive graph shared by the batch
smoother (`fgo`), online iSAM2 (`isam2`) and the fixed-lag smoother (`fixed-lag-ne`)."""
