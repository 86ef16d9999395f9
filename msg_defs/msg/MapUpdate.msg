# A full snapshot of the implicit map's learnable parameters (lattice/hash-grid features and
# decoder MLP weights), published by the mapping node on /nis_slam/map_update so that the
# tracking node can load them into its own copy of the same nis_slam_core model.
# Plain numeric arrays only: never a pickle.

# stamp = time the snapshot was taken; frame_id = "map".
std_msgs/Header header

# Monotonically increasing map version, incremented after each mapping (bundle adjustment) step.
uint64 version

# Scene encoding the parameters belong to, e.g. "permutohedral" or "hashgrid".
string encoding_kind

# Parameter layout: P named tensors, all float32, concatenated in `data`.
# Tensor i is named names[i] (the model's state-dict key, e.g. "geometry_mlp.0.weight"),
# occupies data[offsets[i] : offsets[i] + counts[i]] (in elements, not bytes) and is stored
# row-major (C order). names, offsets, counts and shape_ranks all have P entries.
string[] names
uint32[] offsets
uint32[] counts

# Shapes: tensor i has shape_ranks[i] dimensions; their sizes are the next shape_ranks[i]
# entries of shape_dims (all tensors' dimensions concatenated in order, so shape_dims has
# sum(shape_ranks) entries). The product of a tensor's dimensions equals counts[i]
# (a rank-0 scalar has count 1).
uint32[] shape_dims
uint32[] shape_ranks

# All parameters concatenated, float32, sum(counts) elements.
float32[] data

# Axis-aligned bounds of the mapped volume in the "map" frame, metres:
# [min_x, min_y, min_z, max_x, max_y, max_z].
float64[6] bounds
