# Replica (NICE-SLAM/iMAP preprocessing): the paper's settings — 40 tracking and 100 mapping
# iterations. Everything not named here is the typed default (nis_slam_core/config.py).
tracking:
  iterations: 40
  # Clean, finely quantised depth: one final Gauss-Newton step on 8192 points after the
  # 2048-point fit (see TrackingConfig.final_points) averages the quantisation; it keeps a
  # 640x480 frame near 15 ms on one core (benchmarks/bench_tracking.py, ICL-NUIM).
  final_iterations: 1
  final_points: 8192
mapping:
  iterations: 100
render:
  far: 8.0
