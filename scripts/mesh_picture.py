#!/usr/bin/env python3
"""A picture of a `nis-slam run` mesh: per frame, the real image beside the mesh seen from
that frame's estimated pose (headless, no OpenGL).

    .venv/bin/python scripts/mesh_picture.py RUN_DIR --sequence PATH [--frame N ...]
                                             [--semantic] [--scale F] --out picture.png

RUN_DIR holds the run's ``mesh.ply`` (``semantic_mesh.ply`` with ``--semantic``) and
``trajectory.txt``; a frame's pose is the trajectory entry with its timestamp. One row per
``--frame`` (default: the first, middle and last frame of the trajectory).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nis_slam_core.datasets import open_sequence  # noqa: E402
from nis_slam_core.eval.ate import read_tum_trajectory  # noqa: E402
from nis_slam_core.mesh import read_ply  # noqa: E402
from nis_slam_core.viz import mesh_preview  # noqa: E402


def frame_pose(traj, stamp: float, index: int, path: Path) -> np.ndarray:
    """The trajectory's pose [4,4] at ``stamp`` (within 1 ms)."""
    k = int(np.argmin(np.abs(traj.timestamps - stamp)))
    if abs(traj.timestamps[k] - stamp) > 1e-3:
        raise SystemExit(f"frame {index} has no pose in {path}")
    return traj.poses[k]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--sequence", required=True, help="the dataset folder the run was made from")
    p.add_argument("--frame", type=int, action="append", help="frame index; repeatable")
    p.add_argument("--semantic", action="store_true", help="also show semantic_mesh.ply")
    p.add_argument("--scale", type=float, default=1.0, help="resize the picture by this factor")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    run = Path(args.run_dir)
    seq = open_sequence(args.sequence)
    traj = read_tum_trajectory(run / "trajectory.txt")
    if len(traj) == 0:
        raise SystemExit(f"{run / 'trajectory.txt'}: no poses")
    stamps = np.asarray(seq.timestamps, np.float64)
    frames = args.frame or [int(np.argmin(np.abs(stamps - traj.timestamps[k])))
                            for k in (0, len(traj) // 2, len(traj) - 1)]
    meshes = [read_ply(run / "mesh.ply")] + ([read_ply(run / "semantic_mesh.ply")] if args.semantic else [])
    rows = []
    for index in frames:
        if not 0 <= index < len(seq):
            raise SystemExit(f"--frame {index}: the sequence has {len(seq)} frames")
        pose = frame_pose(traj, stamps[index], index, run / "trajectory.txt")
        rows.append(np.concatenate([seq[index].color] + [mesh_preview(m, pose, seq.intrinsics) for m in meshes], axis=1))
    picture = np.concatenate(rows, axis=0)
    if args.scale != 1.0:
        size = (round(picture.shape[1] * args.scale), round(picture.shape[0] * args.scale))
        picture = cv2.resize(picture, size, interpolation=cv2.INTER_AREA)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), picture[..., ::-1]):
        raise SystemExit(f"could not write {out}")
    print(f"frames {frames}: {out} ({picture.shape[1]}x{picture.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
