"""Spatial encodings of 3-D points: permutohedral lattice, cube hash grid, positional."""
