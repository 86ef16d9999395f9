# 7-Scenes (Kinect v1): real-data settings as for ScanNet.
tracking:
  iterations: 40
mapping:
  iterations: 50
render:
  far: 4.0
