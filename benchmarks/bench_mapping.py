"""Mapping with ground-truth poses on a synthetic room: mesh Accuracy / Completion / ratio.

Generates (or reuses) a project synthetic scene, maps it with the GT poses (no tracking),
extracts the mesh, culls both meshes to what the cameras saw (frustum + occlusion on a subset
of the views, as NICE-SLAM/Co-SLAM evaluate) and prints the paper's reconstruction metrics,
the map size reported by the code, wall time and peak RSS. ``--set mapping.kernels=reference``
(or ``fused``) picks the mapping iteration's path. Last line: one JSON object.

    .venv/bin/python benchmarks/bench_mapping.py --frames 2000 --size 640x480   # Replica-sized
    .venv/bin/python benchmarks/bench_mapping.py --frames 200 --size 320x240    # quick look
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP (see bench_tracking.py)

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from nis_slam_core.config import SlamConfig, apply_overrides, load_config  # noqa: E402
from nis_slam_core.datasets import open_sequence  # noqa: E402
from nis_slam_core.eval.ate import Trajectory, write_tum_trajectory  # noqa: E402
from nis_slam_core.eval.mesh_metrics import cull_reconstruction, mesh_metrics  # noqa: E402
from nis_slam_core.mesh import read_ply, semantic_colored, write_ply  # noqa: E402
from nis_slam_core.model import save_checkpoint  # noqa: E402
from nis_slam_core.semantics2d import Semantics2D  # noqa: E402
from nis_slam_core.slam import Slam  # noqa: E402
from nis_slam_core.synthetic import generate_scene  # noqa: E402
from results_file import record_result, small_image  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=2000)
    p.add_argument("--size", default="640x480")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", default=str(ROOT / "configs" / "synthetic.yaml"))
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value, e.g. mapping.iterations=20")
    p.add_argument("--work", default=str(ROOT / "out" / "bench_mapping"))
    p.add_argument("--out", default=None, help="result folder (default: WORK/result)")
    p.add_argument("--eval-views", type=int, default=40, help="views used for occlusion culling")
    args = p.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    work = Path(args.work)
    scene_dir = work / f"scene_s{args.seed}_{args.frames}_{width}x{height}"
    if not (scene_dir / "scene.yaml").is_file():
        generate_scene(scene_dir, seed=args.seed, n_frames=args.frames, width=width, height=height)
    seq = open_sequence(scene_dir, kind="synthetic")

    cfg = load_config(args.config, SlamConfig())
    cfg = apply_overrides(cfg, args.set)
    cfg.mapping.optimize_poses = False
    cfg.semantic.n_classes = len(seq.class_names)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)

    room = seq.room_bounds
    slam = Slam(cfg, seq.intrinsics, len(seq.class_names), bounds=np.stack([room[0] - 0.5, room[1] + 0.5]),
                use_gt_poses=True)
    t0 = time.perf_counter()
    for i in tqdm(range(len(seq)), desc="mapping (GT poses)", unit="frame", mininterval=10):
        f = seq[i]
        slam.process(i, f.color, f.depth, Semantics2D.from_labels(f.labels_gt, len(seq.class_names)), f.pose_gt)
    map_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    mesh = slam.mesh(class_names=list(seq.class_names))
    mesh_s = time.perf_counter() - t1
    out = Path(args.out) if args.out else work / "result"
    out.mkdir(parents=True, exist_ok=True)
    write_ply(out / "mesh.ply", mesh)
    write_ply(out / "semantic_mesh.ply", semantic_colored(mesh))
    save_checkpoint(out / "map.npz", slam.mapper.model, slam.mapper.version)  # for nis-slam render / a closer look
    # the poses it was mapped with, so scripts/mesh_picture.py can show the mesh from any frame
    write_tum_trajectory(out / "trajectory.txt", Trajectory(np.asarray(seq.timestamps), np.stack(seq.poses_gt)))

    views = np.linspace(0, len(seq) - 1, min(args.eval_views, len(seq))).astype(int)
    poses = np.stack([seq.poses_gt[i] for i in views])
    depths = np.stack([seq[i].depth for i in views])
    gt = read_ply(seq.mesh_path)
    gt_c = cull_reconstruction(gt, poses, seq.intrinsics, depth_maps=depths)
    rec_c = cull_reconstruction(mesh, poses, seq.intrinsics, depth_maps=depths)
    metrics = mesh_metrics(rec_c, gt_c).as_report()
    n_kf = len(slam.mapper.frame_indices)
    result = {
        "frames": len(seq), "size": f"{width}x{height}", "keyframes": n_kf,
        "accuracy_cm": round(metrics["accuracy_cm"], 3), "completion_cm": round(metrics["completion_cm"], 3),
        "completion_ratio_percent": round(metrics["completion_ratio_percent"], 2),
        "map_bytes": slam.mapper.model.size_bytes(), "map_mib": round(slam.mapper.model.size_bytes() / 2**20, 3),
        "mapping_s": round(map_s, 1), "ms_per_keyframe": round(1000 * map_s / max(n_kf, 1), 1),
        "mesh_s": round(mesh_s, 1), "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "mapping_iterations": cfg.mapping.iterations, "rays": cfg.mapping.rays, "threads": cfg.threads,
        "encoding_backend": slam.mapper.model.grid.backend,
        "kernels": "fused" if slam.mapper.uses_fused_kernels() else "reference",
        "samples_per_ray": cfg.render.mapping_n_uniform + cfg.render.n_surface, "set": args.set,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    record_result("mapping", result, p, args, lab=small_image(width, height))


if __name__ == "__main__":
    main()
