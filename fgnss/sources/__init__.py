"""Where a drive's data comes from, as time-aligned frames: drives (RINEX/UBX + a bag, a PCD
folder, the simulator) and their pairing (`drive`), live and replayed epoch streams
(`stream`), and the per-frame LiDAR stage shared by batch and live (`obstacles`: detect,
track, project into the skyplot). Above `io/` (file formats) and the stages."""
