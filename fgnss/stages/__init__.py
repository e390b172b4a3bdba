"""The LiDAR stages over a drive's frames (no I/O): detection, tracking and the detectors'
view per epoch (`obstacles`), the causal static map (`mapstage`), LiDAR odometry
(`odometry`), and the passes over a drive that the batch runs (`lidar_pass`). The live
engine steps the same classes one frame at a time."""
