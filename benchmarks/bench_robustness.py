"""Robustness of the offline SLAM (#5): unusable frames, a 1-second gap, a sudden 20 cm jump.

On a project synthetic room (generated into ``--work``, or reused), the full SLAM
(:class:`nis_slam_core.slam.Slam` as ``nis-slam run`` drives it, ``configs/synthetic.yaml``
with a small mapping budget) runs once per scenario on the same frames:

* ``baseline``: every frame;
* ``invalid_depth``: two frames with all depth 0 and one with all depth NaN/inf (must be
  dropped and counted, the run goes on);
* ``gap_1s``: the frames of one second (``--fps`` frames) after ``--at`` are left out;
* ``jump_20cm``: after frame ``--at`` the input skips ahead to the first frame whose camera is
  at least 20 cm from it (a sudden jump; the handheld path also turns on the way).

Per scenario: frames fed, the largest camera move between consecutive fed frames (ground
truth), dropped, lost, re-localised, ATE RMSE and largest
position error (cm, after Horn alignment, over the frames that got a pose), and
``derailed``: ATE above ``--derail-factor`` x the baseline's + 1 cm. A table, then one JSON line.

    .venv/bin/python benchmarks/bench_robustness.py [--frames 120] [--width 320 --height 240]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nis_slam_core.config import apply_overrides, load_config  # noqa: E402
from nis_slam_core.datasets import open_sequence  # noqa: E402
from nis_slam_core.eval.ate import Trajectory, evaluate_ate  # noqa: E402
from nis_slam_core.slam import Slam  # noqa: E402
from nis_slam_core.synthetic import generate_scene  # noqa: E402
from results_file import record_result, small_image  # noqa: E402

SMALL_BUDGET = ["mapping.first_frame_iterations=100", "mapping.iterations=15", "mapping.rays=1024"]


def scenarios(seq, at: int, fps: float, n: int) -> dict[str, tuple[list[int], dict[int, str]]]:
    """name -> (frame indices fed in order, {frame index: corruption})."""
    every = list(range(n))
    gap = int(round(fps))
    start = seq.poses_gt[at][:3, 3]
    far = next((i for i in range(at + 1, n) if np.linalg.norm(seq.poses_gt[i][:3, 3] - start) >= 0.20), None)
    if far is None:
        raise SystemExit(f"the camera never gets 20 cm from frame {at} within {n} frames: use more --frames")
    return {
        "baseline": (every, {}),
        "invalid_depth": (every, {at: "zero", at + 1: "zero", at + 10: "nan"}),
        "gap_1s": ([i for i in every if not at < i <= at + gap], {}),
        "jump_20cm": ([i for i in every if not at < i < far], {}),
    }


def corrupt(depth: np.ndarray, how: str) -> np.ndarray:
    if how == "zero":
        return np.zeros_like(depth)
    bad = np.full_like(depth, np.nan)
    bad[::2] = np.inf
    return bad


def run(name: str, seq, cfg, frames: list[int], corruption: dict[int, str]) -> dict:
    torch.manual_seed(cfg.seed)
    slam = Slam(cfg, seq.intrinsics, cfg.semantic.n_classes, bounds=np.stack([seq.room_bounds[0] - 0.5,
                                                                            seq.room_bounds[1] + 0.5]),
                initial_pose=seq.poses_gt[0])
    used: list[int] = []
    t0 = time.perf_counter()
    for i in tqdm(frames, desc=name, unit="frame"):
        f = seq[i]
        depth = corrupt(f.depth, corruption[i]) if i in corruption else f.depth
        res = slam.process(i, f.color, depth)
        if res is not None:
            used.append(i)
    wall = time.perf_counter() - t0
    _, poses = slam.trajectory()
    stamps = np.asarray([seq.timestamps[i] for i in used], np.float64)
    gt = Trajectory(np.asarray(seq.timestamps, np.float64), np.stack(seq.poses_gt))
    ate = evaluate_ate(Trajectory(stamps, poses), gt)
    steps = [np.linalg.norm(seq.poses_gt[j][:3, 3] - seq.poses_gt[i][:3, 3]) for i, j in zip(frames, frames[1:])]
    return {"frames_fed": len(frames), "largest_step_cm": round(100 * float(max(steps)), 1), "poses": len(used), "dropped": slam.dropped, "lost": slam.lost,
            "relocalised": slam.relocalised, "ate_cm": round(ate.rmse_cm, 3), "max_error_cm": round(float(ate.errors.max()) * 100, 3),
            "wall_s": round(wall, 1)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", default="out/bench_robustness")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--at", type=int, default=40, help="frame after which the gap / jump happens")
    p.add_argument("--derail-factor", type=float, default=2.0)
    p.add_argument("--only", nargs="*", help="scenario names to run (default all)")
    p.add_argument("--set", action="append", default=[], help="extra config override section.key=value")
    a = p.parse_args()
    scene = Path(a.work) / f"scene_s{a.seed}_{a.width}x{a.height}_f{a.frames}"
    if not (scene / "scene.yaml").is_file():  # written last: a complete scene is reused
        generate_scene(scene, seed=a.seed, n_frames=a.frames, width=a.width, height=a.height, fps=a.fps,
                       progress=True, overwrite=True)
    seq = open_sequence(scene)
    cfg = load_config(ROOT / "configs" / "synthetic.yaml")
    cfg = apply_overrides(cfg, SMALL_BUDGET + a.set)
    cfg.semantic.n_classes = len(seq.class_names)
    torch.set_num_threads(cfg.threads)
    results: dict[str, dict] = {}
    for name, (frames, corruption) in scenarios(seq, a.at, a.fps, len(seq)).items():
        if a.only and name not in a.only:
            continue
        results[name] = run(name, seq, cfg, frames, corruption)
        print(f"[bench] {name}: {results[name]}", flush=True)
    base = results.get("baseline", {}).get("ate_cm")
    for name, r in results.items():
        r["derailed"] = None if base is None else bool(r["ate_cm"] > a.derail_factor * base + 1.0)
    print(f"\n{'scenario':<14}{'fed':>5}{'step cm':>9}{'poses':>7}{'dropped':>9}{'lost':>6}{'reloc':>7}{'ATE cm':>9}"
          f"{'max cm':>9}{'derailed':>10}")
    for name, r in results.items():
        print(f"{name:<14}{r['frames_fed']:>5}{r['largest_step_cm']:>9.1f}{r['poses']:>7}{r['dropped']:>9}{r['lost']:>6}{r['relocalised']:>7}"
              f"{r['ate_cm']:>9.2f}{r['max_error_cm']:>9.2f}{str(r['derailed']):>10}")
    figures = {"scene": str(scene), "size": [a.width, a.height], "frames": a.frames, "at": a.at,
               "config": "configs/synthetic.yaml + " + ", ".join(SMALL_BUDGET + a.set),
               "machine": f"{platform.machine()} {os.cpu_count()} cpu, torch {torch.__version__}, "
                          f"{cfg.threads} thread(s)", "scenarios": results}
    print(json.dumps(figures))
    record_result("robustness", figures, p, a, lab=["small mapping budget", *small_image(a.width, a.height)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
