# Replica (NICE-SLAM/iMAP preprocessing): the paper's settings — 40 tracking and 100 mapping
# iterations. Everything not named here is the typed default (nis_slam_core/config.py).
tracking:
  iterations: 40
  # Clean, finely quantised depth: one final Gauss-Newton step on 8192 points after the
  # 2048-point fit (see TrackingConfig.final_points): ICL-NUIM ATE 0.033 -> 0.013 cm, Open3D
  # 0.030 (benchmarks/bench_tracking.py --set threads=1), for about 30 ms more per frame.
  final_iterations: 1
mapping:
  iterations: 100
render:
  far: 8.0
