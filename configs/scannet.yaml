# ScanNet: the paper's settings — 40 tracking and 50 mapping iterations.
tracking:
  iterations: 40
mapping:
  iterations: 50
render:
  far: 6.0
