#!/usr/bin/env python3
"""`make demo`: NIS-SLAM as a ROS 2 node system on a small synthetic sequence, end to end.

    .venv/bin/python scripts/demo.py --out out/demo [--frames 80] [--width 160 --height 120]
                                     [--rate 1.0] [--params launch_scripts/demo_params.yaml]

1. renders a furnished room and a hand-held RGB-D sequence with ground truth
   (``nis_slam_core.synthetic.generate_scene``; reused when already there),
2. converts it to a rosbag2 (``nis_slam_ros.bag.convert_sequence``),
3. runs ``nis-slam-launch`` on it: segmentation (the shipped ONNX model, when present),
   tracking and mapping nodes as separate processes, the bag player, the save services,
4. evaluates the saved trajectory (ATE RMSE after rigid alignment, cm) and the mesh
   (accuracy / completion / completion ratio against the ground-truth mesh, both culled to
   the cameras' frusta) and prints where everything is; ``OUT/metrics.json`` holds them.

As evaluations do, the run is anchored to the scene: the tracking node starts at the first
ground-truth pose (``initial_pose``) and the map box is the room (``map_bounds``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from nis_slam_ros.node_config import DEFAULT_MODEL  # noqa: E402


def scene(out: Path, args) -> Path:
    from nis_slam_core.synthetic import generate_scene

    folder = out / "scene"
    wanted = {"frames": args.frames, "width": args.width, "height": args.height, "seed": args.seed}
    stamp = folder / "demo_scene.json"
    if stamp.is_file() and json.loads(stamp.read_text()) == wanted:
        print(f"[demo] reusing the scene in {folder}")
        return folder
    t0 = time.perf_counter()
    generate_scene(folder, seed=args.seed, n_frames=args.frames, width=args.width, height=args.height,
                   overwrite=True, progress=True)
    stamp.write_text(json.dumps(wanted))
    print(f"[demo] scene rendered in {time.perf_counter() - t0:.1f} s: {folder}")
    return folder


def bag(out: Path, scene_dir: Path, depth_encoding: str = "16UC1") -> Path:
    """out/bag: the scene as a rosbag2, depth as a sensor driver sends it (16UC1 mm) or
    32FC1 metres."""
    from nis_slam_ros.bag import convert_sequence

    folder = out / "bag"
    if folder.exists():
        shutil.rmtree(folder)
    report = convert_sequence(scene_dir, folder, progress=False, depth_encoding=depth_encoding)
    print(f"[demo] bag of {report.frames} frames, {depth_encoding} depth ({report.bag_bytes / 1e6:.1f} MB): {folder}")
    return folder


def params(out: Path, args, scene_dir: Path) -> Path:
    """The demo params, anchored to the scene as evaluations do (NICE-SLAM / Co-SLAM): the first
    frame's pose is the ground truth's and the map box is the room's, so trajectory and mesh
    are in the ground-truth frame. No segmentation node when no model is shipped."""
    from nis_slam_core.datasets import open_sequence
    from nis_slam_core.geometry import pose_to_tum

    seq = open_sequence(scene_dir)
    data = yaml.safe_load(Path(args.params).read_text())
    room = np.asarray(seq.room_bounds)
    sections = {"tracking_node": {"initial_pose": " ".join(f"{v:.9f}" for v in pose_to_tum(seq.poses_gt[0]))},
                "mapping_node": {"map_bounds": " ".join(f"{v:.3f}" for v in np.concatenate([room[0] - 0.5,
                                                                                           room[1] + 0.5]))}}
    for name, values in sections.items():
        data.setdefault(name, {}).setdefault("ros__parameters", {}).update(values)
    if not DEFAULT_MODEL.is_file() or args.no_segmentation:
        print(f"[demo] no segmentation ({'--no-segmentation' if args.no_segmentation else f'{DEFAULT_MODEL} missing'})")
        data.setdefault("tracking_node", {}).setdefault("ros__parameters", {})["use_segmentation"] = False
    path = out / "params.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def launch_command(bag_dir: Path, run: Path, params_file: Path, rate: float,
                   domain_id: int | None = None) -> tuple[list[str], dict[str, str]]:
    """(command, environment) of ``nis-slam-launch`` on the bag; the ROS domain defaults to one
    derived from the process id."""
    domain = domain_id if domain_id is not None else 1 + os.getpid() % 200
    cmd = [sys.executable, "-m", "nis_slam_ros.launch", "--bag", str(bag_dir), "--out", str(run),
           "--params", str(params_file), "--rate", str(rate), "--domain-id", str(domain)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    return cmd, env


def evaluate(run: Path, scene_dir: Path) -> dict:
    from nis_slam_core.datasets import open_sequence
    from nis_slam_core.eval.ate import Trajectory, evaluate_ate, read_tum_trajectory
    from nis_slam_core.eval.mesh_metrics import cull_reconstruction, mesh_metrics
    from nis_slam_core.mesh import read_ply

    seq = open_sequence(scene_dir)
    est = read_tum_trajectory(run / "trajectory.txt")
    gt = Trajectory(np.asarray(seq.timestamps, np.float64), np.stack(seq.poses_gt))
    ate = evaluate_ate(est, gt)
    metrics = {"frames": len(seq), "poses": len(est), "ate": ate.as_report()}
    mesh = read_ply(run / "mesh.ply")  # in the ground-truth frame: the first pose was anchored
    if not mesh.is_empty:
        used = np.stack(seq.poses_gt[:: max(1, len(seq) // 40)])
        culled = cull_reconstruction(mesh, used, seq.intrinsics, max_depth=8.0)
        gt_mesh = cull_reconstruction(read_ply(seq.mesh_path), used, seq.intrinsics, max_depth=8.0)
        metrics["mesh"] = mesh_metrics(culled, gt_mesh, num_points=50_000).as_report()
        metrics["mesh"] |= {"vertices": mesh.num_vertices, "faces": mesh.num_faces}
    return metrics


def preview(run: Path) -> Path:
    """run/preview.png: the mesh by colour and by class, seen from above a corner of the room."""
    import cv2

    from nis_slam_core.geometry import Intrinsics
    from nis_slam_core.mesh import read_ply
    from nis_slam_core.viz import mesh_preview, overview_pose

    mesh, semantic = read_ply(run / "mesh.ply"), read_ply(run / "semantic_mesh.ply")
    camera = Intrinsics(420.0, 420.0, 319.5, 239.5, 640, 480)
    pose = overview_pose(mesh)
    image = np.concatenate([mesh_preview(mesh, pose, camera), mesh_preview(semantic, pose, camera)], axis=1)
    path = run / "preview.png"
    cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    return path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/demo")
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rate", type=float, default=1.0, help="bag playback speed factor (1 = recorded 30 Hz)")
    parser.add_argument("--params", default=str(REPO / "launch_scripts" / "demo_params.yaml"))
    parser.add_argument("--no-segmentation", action="store_true")
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS_DOMAIN_ID (default: one derived from the process id)")
    args = parser.parse_args()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene_dir = scene(out, args)
    bag_dir = bag(out, scene_dir)
    params_file = params(out, args, scene_dir)
    run = out / "run"
    cmd, env = launch_command(bag_dir, run, params_file, args.rate, args.domain_id)
    print(f"[demo] running the node system (logs in {run / 'logs'}):\n  {' '.join(cmd)}", flush=True)
    result = subprocess.run(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    if result.returncode != 0:
        print(f"[demo] the node system failed (exit {result.returncode}); see {run / 'logs'}", file=sys.stderr)
        return result.returncode
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    metrics = evaluate(run, scene_dir)
    trk, mp = summary.get("tracking_node", {}), summary.get("mapping_node", {})
    metrics |= {"wall_s": round(time.perf_counter() - t0, 1), "keyframes": mp.get("keyframes"),
                "tracking_latency_ms": trk.get("latency"), "tracking_step_ms": trk.get("tracking_step"),
                "segmentation_ms": summary.get("segmentation_node", {}).get("latency"),
                "mapping_step_ms": mp.get("mapping_step"),
                "drops": {n: summary.get(n, {}).get("drops") for n in ("segmentation_node", "tracking_node",
                                                                        "mapping_node")}}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    ate = metrics["ate"]
    print(f"[demo] {metrics['poses']} poses for {metrics['frames']} frames, ATE RMSE {ate['ate_rmse_cm']:.2f} cm")
    if "mesh" in metrics:
        m = metrics["mesh"]
        print(f"[demo] mesh: accuracy {m['accuracy_cm']:.2f} cm, completion {m['completion_cm']:.2f} cm, "
              f"completion ratio {m['completion_ratio_percent']:.1f} % ({m['faces']} faces)")
    if "mesh" in metrics:
        preview(run)
    for name in ("trajectory.txt", "keyframes.txt", "mesh.ply", "semantic_mesh.ply", "map.npz", "preview.png"):
        print(f"[demo] {name:18s} {run / name}")
    print(f"[demo] metrics            {out / 'metrics.json'}")
    print(f"[demo] done in {metrics['wall_s']:.0f} s")
    print(json.dumps({"ate_rmse_cm": ate["ate_rmse_cm"], "poses": metrics["poses"], "frames": metrics["frames"],
                      "mesh": metrics.get("mesh"), "wall_s": metrics["wall_s"], "out": str(out)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
