# Triangle mesh extracted from the implicit map, with per-vertex colour and semantic class,
# published by the mapping node on /nis_slam/semantic_mesh.

# stamp = extraction time; frame_id = "map".
std_msgs/Header header

# Vertex positions in the "map" frame, metres, N x 3 row-major (x0, y0, z0, x1, ...).
float32[] vertices

# Triangles as vertex indices, M x 3 row-major, counter-clockwise seen from outside
# (normals point out of the surface, towards free space).
uint32[] triangles

# Per-vertex colour, N x 3 row-major rgb, 0..255.
uint8[] colors

# Per-vertex semantic class id, N entries, each < C = len(class_names).
uint16[] labels

# Class names, C entries; class id k is class_names[k].
string[] class_names

# Display colour of each class, C x 3 row-major rgb, 0..255.
uint8[] class_colors

# Version of the map (MapUpdate.version) the mesh was extracted from.
uint64 map_version
