# Keyframe poses refined by the mapping node's bundle adjustment, published on
# /nis_slam/keyframe_poses so that the tracking node can correct its trajectory.

# stamp = time of the bundle adjustment step; frame_id = "map".
std_msgs/Header header

# Frame indices (Keyframe.frame_index) of the refined keyframes, K entries.
uint32[] frame_indices

# Refined camera-to-world poses, K entries, poses[i] belongs to frame_indices[i]:
# position in metres in the "map" frame, unit quaternion, OpenCV camera axes
# (x right, y down, z forward).
geometry_msgs/Pose[] poses

# Version of the map (MapUpdate.version) produced by the same bundle adjustment step.
uint64 map_version
