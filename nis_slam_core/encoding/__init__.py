"""Spatial encodings of 3-D points: permutohedral lattice, cube hash grid, positional."""

from nis_slam_core.encoding.hashgrid import HashGridEncoding
from nis_slam_core.encoding.permutohedral import PermutohedralEncoding
from nis_slam_core.encoding.positional import PositionalEncoding

__all__ = ["HashGridEncoding", "PermutohedralEncoding", "PositionalEncoding"]
