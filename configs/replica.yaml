# Replica (NICE-SLAM/iMAP preprocessing): the paper's settings — 40 tracking and 100 mapping
# iterations. Everything not named here is the typed default (nis_slam_core/config.py).
tracking:
  iterations: 40
mapping:
  iterations: 100
render:
  far: 8.0
