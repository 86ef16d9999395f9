"""NIS-SLAM core: neural implicit semantic RGB-D SLAM, with no ROS dependency.

Everything numerical lives here (encodings, decoders, rendering, losses, tracking, mapping,
semantic fusion, meshes, segmentation inference, datasets, evaluation). The ROS 2 nodes in
``nis_slam_ros`` are thin wrappers around it.
"""

__version__ = "0.1.0"
