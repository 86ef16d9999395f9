# ScanNet: the paper's settings — 40 tracking and 50 mapping iterations.
tracking:
  iterations: 40
  # The default 2048 SDF points per frame: 8192 averaged the noisy, quantised depth better while
  # the first keyframe's map was fitted to its ray-database subset only; since it fits the whole
  # image (b77c47e) they gain little for 4x the time. ATE cm, 2048 -> 8192
  # (benchmarks/bench_tracking.py --set threads=1, small mapping budget, distorted TUM images):
  # TUM fr2/desk 0.85 -> 0.82, fr1/desk 0.28 -> 0.26, 7-Scenes 0.79 -> 0.72 (Open3D 0.86 / 0.31 /
  # 4.17); tracking 27-33 -> 113-139 ms per frame on one loaded core.
mapping:
  iterations: 50
render:
  far: 6.0
