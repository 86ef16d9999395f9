# One RGB-D frame with its tracked pose and 2-D semantics, sent by the tracking node to the
# mapping node on /nis_slam/keyframe. Keyframes enter the map's keyframe ray database;
# non-keyframes (is_keyframe = false) are only used for multi-view semantic fusion.

# stamp = capture time of the colour image; frame_id = "map".
std_msgs/Header header

# Index of the frame in the input stream (0-based, counts every input frame, not only keyframes).
uint32 frame_index

# Camera-to-world pose of the colour camera in the "map" frame: position in metres,
# orientation as a unit quaternion. Camera axes follow OpenCV: x right, y down, z forward.
geometry_msgs/Pose pose

# Pinhole intrinsics of the colour image, in pixels, at the colour image resolution.
float64 fx
float64 fy
float64 cx
float64 cy

# Colour image, encoding "rgb8", width x height pixels.
sensor_msgs/Image color

# Depth image registered to the colour image, same width and height, encoding "32FC1",
# depth along the camera z axis in metres; 0 (or a non-finite value) marks an invalid pixel.
sensor_msgs/Image depth

# Resolution of the semantic arrays below, in pixels. May be smaller than the colour image
# (the segmentation may run at a reduced resolution); both are 0 when no semantics are known.
uint32 semantic_width
uint32 semantic_height

# Per-pixel class id, row-major, semantic_height * semantic_width entries, each < num_classes.
uint16[] labels

# Per-pixel confidence of the label in [0, 1], row-major, semantic_height * semantic_width entries.
float32[] confidence

# Number of semantic classes C.
uint16 num_classes

# Per-pixel class probabilities, row-major H x W x C (C fastest), each pixel summing to 1.
# Empty when only labels and confidence are known.
float32[] class_probabilities

# true for a keyframe (inserted into the map), false for a non-keyframe kept only for
# multi-view semantic fusion into the following keyframes.
bool is_keyframe
