# Replica (NICE-SLAM/iMAP preprocessing): the paper's settings — 40 tracking and 100 mapping
# iterations. Everything not named here is the typed default (nis_slam_core/config.py).
tracking:
  iterations: 40
  # Clean, finely quantised depth: one final Gauss-Newton step on 4096 points after the
  # 2048-point fit (see TrackingConfig.final_points): ICL-NUIM ATE 0.033 -> 0.022 cm, Open3D
  # 0.030 (benchmarks/bench_tracking.py). 8192 points give 0.013 cm for ~10 ms more per frame
  # (36-37 ms in total, below 30 FPS on one core); set final_points: 8192 where accuracy matters more.
  final_iterations: 1
  final_points: 4096
mapping:
  iterations: 100
render:
  far: 8.0
