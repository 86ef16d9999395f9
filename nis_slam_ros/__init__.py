"""ROS 2 nodes and tools around nis_slam_core (rclpy, Fast DDS, rosbag2)."""
