# Replica (NICE-SLAM/iMAP preprocessing): the paper's settings — 40 tracking and 100 mapping
# iterations. Everything not named here is the typed default (nis_slam_core/config.py).
tracking:
  iterations: 40
  # Clean, finely quantised depth: one final Gauss-Newton step on 4096 points after the
  # 2048-point fit (see TrackingConfig.final_points) averages the quantisation; 8192 points are
  # more accurate still but no longer keep 30 FPS on one core.
  final_iterations: 1
  final_points: 4096
mapping:
  iterations: 100
render:
  far: 8.0
