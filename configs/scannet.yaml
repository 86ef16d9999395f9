# ScanNet: the paper's settings — 40 tracking and 50 mapping iterations.
tracking:
  iterations: 40
  # colour from a separate camera, not taken with the depth: the photometric odometry only
  # where the depth leaves a direction free (as tum.yaml)
  photometric_frames: degenerate
mapping:
  iterations: 50
render:
  far: 6.0
