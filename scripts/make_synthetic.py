#!/usr/bin/env python3
"""Generate a synthetic RGB-D scene folder (see nis_slam_core.synthetic for the layout).

  .venv/bin/python scripts/make_synthetic.py out/synthetic/room0 --seed 0 --frames 2000
  .venv/bin/python scripts/make_synthetic.py out/synthetic/tiny --frames 30 --size 160 120

Prints the scene's figures last as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nis_slam_core.synthetic import generate_scene  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="scene folder to write")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    ap.add_argument("--room", type=float, nargs=3, default=(7.0, 6.0, 3.0), metavar=("X", "Y", "Z"))
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--depth-noise", action="store_true", help="Kinect-like depth noise")
    ap.add_argument("--mesh-max-edge", type=float, default=0.1, help="GT mesh edge length (m)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing scene folder")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    res = generate_scene(
        args.out,
        seed=args.seed,
        n_frames=args.frames,
        width=args.size[0],
        height=args.size[1],
        room_size=tuple(args.room),
        fps=args.fps,
        depth_noise=args.depth_noise,
        mesh_max_edge=args.mesh_max_edge,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    print(
        json.dumps(
            {
                "path": str(res.path),
                "frames": res.n_frames,
                "width": res.intrinsics.width,
                "height": res.intrinsics.height,
                "trajectory_m": round(res.trajectory_length_m, 3),
                "mean_speed_mps": round(res.mean_speed, 3),
                "mean_turn_dps": round(res.mean_turn_rate_deg, 2),
                "mesh_faces": res.mesh_faces,
                **{k: round(v, 2) for k, v in res.timings.items()},
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
