# Per-pixel 2-D semantic segmentation of one colour image, published by the segmentation
# node on /nis_slam/segmentation.

# stamp = the stamp of the segmented colour image (used to pair it with its depth and
# colour); frame_id = the colour image's frame_id.
std_msgs/Header header

# Resolution of the arrays below, in pixels (may be smaller than the colour image).
uint32 width
uint32 height

# Number of classes C.
uint16 num_classes

# Per-pixel class id (argmax of the probabilities), row-major, height * width entries.
uint16[] labels

# Per-pixel confidence of the label in [0, 1], row-major, height * width entries.
float32[] confidence

# Per-pixel class probabilities, row-major H x W x C (C fastest), each pixel summing to 1.
# Empty when the model only gives labels and confidence.
float32[] class_probabilities

# Class names, C entries; class id k is class_names[k].
string[] class_names
