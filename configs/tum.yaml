# TUM RGB-D (Kinect v1, noisy depth up to ~4 m): the ScanNet-like real-data settings.
tracking:
  iterations: 40
  # Consumer-sensor depth is noisy and quantised: 4x the default 2048 points per frame average it.
  # ATE cm, 2048 -> 8192 (benchmarks/bench_tracking.py, small mapping budget, mean of seeds 0
  # and 1): TUM fr2/desk 0.90 -> 0.84, fr1/desk 0.35 -> 0.31, 7-Scenes (seed 0) 0.71 -> 0.68;
  # Open3D odometry 0.86 / 0.31 / 4.17. Tracking costs about 2.5x as much per frame.
  sdf_points: 8192
mapping:
  iterations: 50
render:
  far: 4.0
