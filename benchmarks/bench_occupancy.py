"""Occupancy grid of a synthetic room against its ground-truth floor plan, with a picture.

    .venv/bin/python benchmarks/bench_occupancy.py [--out docs/occupancy.png] [--frames 48 --size 80x60]

Renders a synthetic room (``nis_slam_core.synthetic``), maps every ``--keyframe-every``-th
frame with the real Mapper at ground-truth poses, takes the grid of the map
(:func:`nis_slam_core.occupancy.mapper_occupancy`) and the ground truth (the GT mesh's surface
within the robot's height band; free = inside the room and not occupied), and writes a PNG
with three panels (ground truth, grid, differences) plus, as the last line on stdout, one
JSON line with the IoU of the free and occupied cells where the grid observed and its
coverage, also appended to ``results/occupancy.jsonl`` (a lab record at the default 80x60
frames: the grid's cells are 10 cm, far coarser than a pixel's footprint). The test
tests/core/test_occupancy.py checks the same pipeline.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for _path in (ROOT, ROOT / "benchmarks"):
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))

from results_file import record_result, small_image  # noqa: E402

from nis_slam_core.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyParams  # noqa: E402


def map_room(folder: Path, seed: int, frames: int, width: int, height: int, room: tuple[float, float, float],
             keyframe_every: int):
    """(mapper, GT mesh) of a synthetic room mapped from its keyframes at GT poses."""
    import torch

    from nis_slam_core.config import config_from_dict
    from nis_slam_core.datasets import open_sequence
    from nis_slam_core.mapping import KeyframeInput, Mapper
    from nis_slam_core.mesh import read_ply
    from nis_slam_core.synthetic import generate_scene

    generate_scene(folder, seed=seed, n_frames=frames, width=width, height=height, room_size=room, texture_size=64)
    seq = open_sequence(folder)
    cfg = config_from_dict({
        "seed": 0, "threads": 1, "encoding": {"log2_hashmap_size": 14},
        "mapping": {"rays": 1024, "rays_per_keyframe": 2048, "first_frame_iterations": 60, "iterations": 30,
                    "optimize_poses": False, "map_half_extent": max(room) / 2 + 1.0},
        "render": {"far": 8.0, "n_uniform": 16, "n_surface": 8},
    })
    torch.manual_seed(0)
    mapper = Mapper(cfg, seq.intrinsics, n_classes=11)
    for i in range(0, len(seq), keyframe_every):
        frame = seq[i]
        mapper.add_keyframe(KeyframeInput(i, frame.color, frame.depth, frame.pose_gt))
        mapper.optimize()
    return mapper, read_ply(folder / "mesh_gt.ply")


def floor_plan(grid, gt_mesh, params: OccupancyParams, room, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(occupied, inside the room) ground truth [rows, cols] bool on the grid's cells."""
    from nis_slam_core.occupancy import surface_columns

    occupied = surface_columns(gt_mesh.vertices, gt_mesh.faces, params, grid.origin, grid.cells.shape, margin)
    xs, ys = grid.centres()
    inside = (np.abs(xs)[None] < room[0] / 2) & (np.abs(ys)[:, None] < room[1] / 2)
    return occupied, inside


def picture(grid, occupied_gt, inside_gt, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shade = {UNKNOWN: (0.6, 0.6, 0.6), FREE: (1.0, 1.0, 1.0), OCCUPIED: (0.0, 0.0, 0.0)}
    gt = np.where(occupied_gt, OCCUPIED, np.where(inside_gt, FREE, UNKNOWN))

    def rgb(cells):
        out = np.zeros((*cells.shape, 3))
        for value, colour in shade.items():
            out[cells == value] = colour
        return out

    known = grid.cells != UNKNOWN
    diff = np.full((*grid.cells.shape, 3), 0.6)
    diff[known & (grid.cells == gt)] = (1.0, 1.0, 1.0)
    diff[known & (grid.cells == OCCUPIED) & (gt != OCCUPIED)] = (0.85, 0.1, 0.1)  # false obstacle
    diff[known & (grid.cells == FREE) & (gt == OCCUPIED)] = (0.1, 0.3, 0.9)  # missed obstacle
    x0, y0 = grid.origin
    rows, cols = grid.cells.shape
    extent = (x0, x0 + cols * grid.resolution, y0, y0 + rows * grid.resolution)
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.4))
    for ax, img, name in zip(axes, (rgb(gt), rgb(grid.cells), diff),
                             ("ground truth (mesh in the band)", "occupancy grid of the map",
                              "differences (red: false obstacle, blue: missed)")):
        ax.imshow(img, origin="lower", extent=extent, interpolation="nearest")
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    from nis_slam_core.occupancy import mapper_occupancy, score_floor_plan

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "occupancy.png", help="PNG to write")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--frames", type=int, default=48)
    p.add_argument("--size", default="80x60", help="WxH pixels")
    p.add_argument("--room", default="4,3.5,2.6", help="room size x,y,z metres")
    p.add_argument("--keyframe-every", type=int, default=4)
    p.add_argument("--resolution", type=float, default=0.1)
    p.add_argument("--min-height", type=float, default=0.1)
    p.add_argument("--max-height", type=float, default=1.0)
    args = p.parse_args(argv)
    width, height = (int(v) for v in args.size.lower().split("x"))
    room = tuple(float(v) for v in args.room.split(","))
    params = OccupancyParams(resolution=args.resolution, min_height=args.min_height, max_height=args.max_height)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        mapper, gt = map_room(Path(tmp) / "room", args.seed, args.frames, width, height, room, args.keyframe_every)
    t1 = time.monotonic()
    grid = mapper_occupancy(mapper, params)
    grid_s = time.monotonic() - t1
    margin = params.surface_distance(0.5 * mapper.cfg.model.truncation)  # the grid's own rule
    occupied, inside = floor_plan(grid, gt, params, room, margin)
    score = score_floor_plan(grid, occupied, inside)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    picture(grid, occupied, inside, args.out,
            f"synthetic room seed {args.seed}, {len(mapper.frame_indices)} keyframes: free IoU {score.free_iou:.3f}, "
            f"occupied IoU {score.occupied_iou:.3f}, coverage {score.coverage:.2f} "
            f"({args.resolution} m cells, band {args.min_height}-{args.max_height} m)")
    figures = {"free_iou": round(score.free_iou, 4), "occupied_iou": round(score.occupied_iou, 4),
               "coverage": round(score.coverage, 4), "cells": grid.counts(), "keyframes": len(mapper.frame_indices),
               "grid_s": round(grid_s, 2), "mapping_s": round(t1 - t0, 1), "picture": str(args.out)}
    record_result("occupancy", figures, p, args, lab=small_image(width, height))
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
