"""NIS-SLAM core: neural implicit semantic RGB-D SLAM, with no ROS dependency.

Everything numerical lives here (encodings, decoders, rendering, losses, tracking, mapping,
semantic fusion, meshes, segmentation inference, datasets, evaluation). The ROS 2 nodes in
``nis_slam_ros`` are thin wrappers around it.
"""

import os

# OpenMP threads (PyTorch's runtime and the one the encoding kernels link) spin-wait for work
# by default. Where other processes compete for the cores (the three nodes on one 2-core robot,
# a shared machine) spinning threads starve the working ones by orders of magnitude; on an
# idle machine it makes no difference. OpenMP reads this when it loads, so it takes effect where nis_slam_core is
# imported before torch (the CLI, the nodes); a value the user set wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
