"""ROS 2 nodes and tools around nis_slam_core (rclpy, Fast DDS, rosbag2)."""

import nis_slam_core  # noqa: F401  - first, so its OpenMP wait policy is set before torch loads
