# TUM RGB-D (Kinect v1, noisy depth up to ~4 m): the ScanNet-like real-data settings.
tracking:
  iterations: 40
  # Kinect v1 takes colour 10-20 ms apart from depth (TUM's timestamps) with a rolling
  # shutter: the photometric odometry only where the depth leaves a direction free.
  photometric_frames: degenerate
mapping:
  iterations: 50
render:
  far: 4.0
