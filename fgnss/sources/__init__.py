"""Where a drive's data comes from, as time-aligned frames: drives (RINEX/UBX + a bag, a PCD
folder, the simulator) and their pairing (`drive`), live and replayed epoch streams
(`stream`). Above `io/` (file formats); nothing here computes on the data (the LiDAR stages
are `fgnss.stages`)."""
