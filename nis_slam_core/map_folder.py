"""The files of a saved map: what ``nis-slam run`` writes beside its trajectory and what the
mapping node's save_map writes, so that either can be loaded again (the node's load_map).

A map folder holds ``map.npz`` (the map's parameters: :func:`~nis_slam_core.model.save_checkpoint`,
with the class names, the camera and the keyframes' frame indices), ``mapper_state.npz``
(everything mapping needs to go on: :mod:`~nis_slam_core.mapper_state`), ``keyframes.txt``
(the keyframes' refined poses, TUM), ``mesh.ply`` and ``semantic_mesh.ply`` (class colours).
Each file is written atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .eval.ate import Trajectory, write_tum_trajectory
from .fileio import atomic_path
from .mapper_state import STATE_FILE, save_mapper_state
from .mapping import Mapper
from .mesh import SemanticMesh, semantic_colored, write_ply
from .model import save_checkpoint

MAP_FILES = ("map.npz", STATE_FILE, "keyframes.txt")
MESH_FILES = ("mesh.ply", "semantic_mesh.ply")


def write_map_files(folder: Path, mapper: Mapper, stamps: dict[int, int], classes: list[str]) -> None:
    """``map.npz``, ``mapper_state.npz`` and ``keyframes.txt`` of ``mapper`` into ``folder``;
    ``stamps``: frame index -> stamp (ns) of its keyframes (0 where unknown)."""
    if mapper.model is None:
        raise RuntimeError("no map to save yet")
    cam = mapper.camera
    save_checkpoint(folder / "map.npz", mapper.model, mapper.version, extra={
        "classes": list(classes), "intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height],
        "frame_indices": [int(i) for i in mapper.frame_indices]})
    save_mapper_state(folder / STATE_FILE, mapper, stamps)
    seconds = np.array([stamps.get(int(i), 0) for i in mapper.frame_indices], np.float64) / 1e9
    with atomic_path(folder / "keyframes.txt") as tmp:
        write_tum_trajectory(tmp, Trajectory(seconds, mapper.keyframe_poses()))


def write_mesh_files(folder: Path, mesh: SemanticMesh) -> None:
    """``mesh.ply`` (the mesh's own colours) and ``semantic_mesh.ply`` (class colours)."""
    with atomic_path(folder / "mesh.ply") as tmp:
        write_ply(tmp, mesh)
    with atomic_path(folder / "semantic_mesh.ply") as tmp:
        write_ply(tmp, semantic_colored(mesh))
