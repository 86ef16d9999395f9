# TUM RGB-D (Kinect v1, noisy depth up to ~4 m): the ScanNet-like real-data settings.
tracking:
  iterations: 40
mapping:
  iterations: 50
render:
  far: 4.0
