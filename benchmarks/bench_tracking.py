"""Tracking accuracy and speed: NIS-SLAM (each tracking mode) vs Open3D RGB-D odometry.

On a project synthetic room and the generator's stress scenes where geometry says little
(``stress_wall``, ``stress_wall_floor``, ``stress_corridor``, ``stress_corridor_plain``: see
:mod:`nis_slam_core.synthetic.stress`; generated into the work folder, or reused) and on
every real sequence in ``../shared/data``, in one run and on the same frames: NIS-SLAM full
SLAM (tracking + mapping, :class:`nis_slam_core.slam.Slam` as ``nis-slam run`` drives it, the
dataset's ``configs/<kind>.yaml``) once per tracking mode, and Open3D's frame-to-frame tensor
RGB-D odometry, both its multi-scale point-to-plane ("open3d") and its hybrid method
("open3d-hybrid": point-to-plane and intensity, what the photometric term is measured against);
TUM's distorted Freiburg images are undistorted for both, as ``nis-slam run`` and the
tracking node do. Modes: the paper's "render", "sdf+render", "sdf" (the configs' tracking,
with the photometric term where it is on), "sdf-geometry" ("sdf" with
``tracking.photometric_weight=0``: depth alone, to show what texture adds) and "sdf-ba"
("sdf" with ``mapping.optimize_poses=true``: the paper's keyframe pose refinement, which the
configs leave off, to show what it does to the trajectory). Printed per
sequence and method: ATE RMSE (cm, Horn/Umeyama alignment, over the frames with ground truth;
for NIS-SLAM the mean of ``--runs`` runs with config seeds s, s + 1, ... (s: the config's,
0 unless ``--set seed=...``), whose sampling of points and rays moves it by about as much as
the methods differ on the short real sequences),
tracking ms/frame, mapping ms/keyframe, whole-run wall time against the sequence's duration,
the share of frames reported degenerate (whole system / depth terms alone), Open3D ms/frame;
a table, then one JSON line.

Mapping at the paper's settings costs minutes per keyframe on a loaded 2-core CPU, so the
default run maps with a smaller budget (``--mapping-budget``, the same for every mode) and
says so in the JSON; ``--mapping-budget paper`` keeps the configs' settings.

    .venv/bin/python benchmarks/bench_tracking.py                          # ~20-40 min, 2 cores
    .venv/bin/python benchmarks/bench_tracking.py --frames 100 --modes sdf --real-frames 20
    .venv/bin/python benchmarks/bench_tracking.py --frames 2000 --mapping-budget paper
    .venv/bin/python benchmarks/bench_tracking.py --sequences stress_wall,stress_corridor_plain --seed 1

OpenMP threads wait passively (``OMP_WAIT_POLICY=PASSIVE`` unless set): PyTorch and the
compiled encoding kernels each run their own OpenMP pool, and actively spinning pools made
every step several times slower on a shared 2-core machine.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch / open3d load OpenMP

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from nis_slam_core.config import SlamConfig, apply_overrides, config_from_dict, load_config  # noqa: E402
from nis_slam_core.datasets import open_sequence, undistorted  # noqa: E402
from nis_slam_core.datasets.base import RGBDSequence  # noqa: E402
from nis_slam_core.eval.ate import Trajectory, evaluate_ate  # noqa: E402
from nis_slam_core.geometry import Intrinsics  # noqa: E402
from nis_slam_core.slam import Slam  # noqa: E402
from nis_slam_core.synthetic import generate_scene  # noqa: E402
from nis_slam_core.synthetic.stress import STRESS_SCENES  # noqa: E402
from nis_slam_core.tracking import TrackResult  # noqa: E402
from results_file import record_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODES = ("sdf", "sdf-geometry", "sdf-ba", "sdf+render", "render")
DEFAULT_MODES = ("sdf", "sdf-geometry", "sdf-ba", "render")
VARIANTS = {  # mode -> (tracking method, overrides after the configs and --set)
    "sdf-geometry": ("sdf", ["tracking.photometric_weight=0"]),  # without the photometric term
    "sdf-ba": ("sdf", ["mapping.optimize_poses=true"]),  # with the paper's keyframe pose refinement
}
# Mapping budgets: the shipped configs' settings, or a small one that fits a loaded 2-core box.
BUDGETS = {
    "paper": {},
    "small": {"mapping": {"first_frame_iterations": 100, "iterations": 15, "rays": 1024}},
}
REAL = {  # name -> folder under --data
    "tum_fr2_desk": "tum_fr2_desk_first50/rgbd_dataset_freiburg2_desk",
    "tum_fr1_desk": "tum_fr1_desk_9frames/rgbd_dataset_freiburg1_desk",
    "7scenes_redkitchen": "7scenes_redkitchen_150-199_png",
    "icl_livingroom1": "icl_nuim_augmented_livingroom1_micro",
}


class IclNuimSequence(RGBDSequence):
    """The augmented ICL-NUIM living room 1 folder of ``../shared/data`` (Redwood layout:
    ``image/%05d.jpg``, ``depth/%05d.png`` uint16 mm, ``camera_primesense.json``, ground truth
    for frames 0-4 in ``gt_trajectory_frames_00000-00004.log``); 30 fps timestamps."""

    kind = "icl"

    def __init__(self, root: Path):
        cam = json.loads((root / "camera_primesense.json").read_text())
        k = np.asarray(cam["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # column-major
        intr = Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], int(cam["width"]), int(cam["height"]))
        colors = sorted((root / "image").glob("*.jpg"))
        depths = [root / "depth" / (p.stem + ".png") for p in colors]
        lines = (root / "gt_trajectory_frames_00000-00004.log").read_text().split("\n")
        gt: dict[int, np.ndarray] = {}
        for i in range(0, len(lines) - 4, 5):
            head = lines[i].split()
            if len(head) == 3:
                gt[int(head[0])] = np.array([[float(x) for x in lines[i + j].split()] for j in range(1, 5)])
        super().__init__(root, name="icl_livingroom1", intrinsics=intr, depth_scale=1000.0,
                         timestamps=np.arange(len(colors)) / 30.0, color_paths=colors, depth_paths=depths,
                         poses_gt=[gt.get(i) for i in range(len(colors))])


@dataclass
class RunResult:
    """One method on one sequence. Times in milliseconds / seconds."""

    ate_cm: float | None
    frames: int
    wall_s: float
    track_ms: list[float] = field(default_factory=list)
    keyframe_ms: list[float] = field(default_factory=list)  # mapping per keyframe, the first excluded
    first_keyframe_ms: float = 0.0
    lost: int = 0
    degenerate: float | None = None  # share of tracked frames whose whole system has a weak direction
    geometry_degenerate: float | None = None  # the same for the depth terms alone


def timed(store: list[float], fn):
    """``fn`` wrapped so that each call's wall time (ms) is appended to ``store``."""
    def call(*args, **kwargs):
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            store.append(1e3 * (time.perf_counter() - t))
    return call


def ate(seq: RGBDSequence, indices: list[int], poses: np.ndarray) -> float | None:
    """ATE RMSE (cm) of poses [N,4,4] at frame ``indices`` against the frames with GT."""
    gt_idx = [i for i in range(len(seq)) if seq.poses_gt[i] is not None]
    if len(gt_idx) < 3 or len(indices) < 3:
        return None
    est = Trajectory(np.asarray(seq.timestamps, np.float64)[indices], poses)
    gt = Trajectory(np.asarray(seq.timestamps, np.float64)[gt_idx], np.stack([seq.poses_gt[i] for i in gt_idx]))
    return evaluate_ate(est, gt, max_difference=1e-3).rmse_cm


def run_nis(seq: RGBDSequence, n: int, cfg: SlamConfig) -> RunResult:
    """Full NIS-SLAM over the first n frames, as ``nis-slam run`` does (no semantics input)."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    room = getattr(seq, "room_bounds", None)
    bounds = None if room is None else np.stack([room[0] - 0.5, room[1] + 0.5])
    slam = Slam(cfg, seq.intrinsics, cfg.semantic.n_classes, bounds=bounds, initial_pose=seq.poses_gt[0])
    track_ms: list[float] = []
    map_ms: list[float] = []
    results: list[TrackResult] = []
    track = slam.tracker.track

    def recorded(*args, **kwargs) -> TrackResult:
        results.append(track(*args, **kwargs))
        return results[-1]

    slam.tracker.track = timed(track_ms, recorded)  # timing instrumentation only
    slam.mapper.add_keyframe = timed(map_ms, slam.mapper.add_keyframe)
    slam.mapper.optimize = timed(map_ms, slam.mapper.optimize)
    per_kf: list[float] = []
    t0 = time.perf_counter()
    for i in tqdm(range(n), desc=f"NIS-SLAM {cfg.tracking.method}", unit="frame", mininterval=10):
        f = seq[i]
        before = len(map_ms)
        slam.process(i, f.color, f.depth, None, f.pose_gt)
        if len(map_ms) > before:
            per_kf.append(sum(map_ms[before:]))
    wall = time.perf_counter() - t0
    idx, poses = slam.trajectory()
    reported = [r for r in results if r.information is not None]
    share = (lambda key: round(float(np.mean([getattr(r, key) for r in reported])), 3)) if reported else (lambda key: None)
    return RunResult(ate(seq, idx, poses), len(idx), wall, track_ms, per_kf[1:], per_kf[0] if per_kf else 0.0, slam.lost,
                     share("degenerate"), share("geometry_degenerate"))


def run_open3d(seq: RGBDSequence, n: int, depth_max: float, hybrid: bool = False) -> RunResult:
    """Open3D tensor frame-to-frame RGB-D odometry (multi-scale point-to-plane, or with
    ``hybrid`` point-to-plane and intensity; identity initialisation, Open3D's default 3-level
    criteria) over the first n frames. A frame whose system Open3D finds singular keeps the
    last pose and counts in the result's ``lost``."""
    import open3d as o3d

    odo = o3d.t.pipelines.odometry
    cam = seq.intrinsics
    k = o3d.core.Tensor(cam.K, o3d.core.Dtype.Float64)

    def rgbd(frame) -> "o3d.t.geometry.RGBDImage":
        return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(np.ascontiguousarray(frame.color)),
                                        o3d.t.geometry.Image(np.ascontiguousarray(frame.depth, dtype=np.float32)))

    poses = [np.asarray(seq.poses_gt[0] if seq.poses_gt[0] is not None else np.eye(4), np.float64)]
    times: list[float] = []
    failed = 0
    t0 = time.perf_counter()
    prev = rgbd(seq[0])
    for i in range(1, n):
        f = seq[i]
        t = time.perf_counter()
        cur = rgbd(f)
        try:
            res = odo.rgbd_odometry_multi_scale(prev, cur, k, depth_scale=1.0, depth_max=depth_max,
                                                method=odo.Method.Hybrid if hybrid else odo.Method.PointToPlane)
            rel = res.transformation.numpy()  # source (previous) camera -> target (current) camera
        except RuntimeError:  # "Singular 6x6 linear system detected, tracking failed": the pose stays
            rel = np.eye(4)
            failed += 1
        times.append(1e3 * (time.perf_counter() - t))
        poses.append(poses[-1] @ np.linalg.inv(rel))
        prev = cur
    wall = time.perf_counter() - t0
    return RunResult(ate(seq, list(range(n)), np.stack(poses)), n, wall, times, lost=failed)


def config_for(kind: str, mode: str, budget: str, overrides: list[str]) -> SlamConfig:
    """configs/<kind>.yaml, the mapping budget, the tracking mode, then --set overrides."""
    cfg = SlamConfig()
    path = ROOT / "configs" / f"{kind}.yaml"
    if path.is_file():
        cfg = load_config(path, cfg)
    cfg = config_from_dict(BUDGETS[budget], cfg)
    method, extra = VARIANTS.get(mode, (mode, []))
    cfg.tracking.method = method
    return apply_overrides(cfg, overrides + extra)


def mean(xs: list[float]) -> float | None:
    return round(float(np.mean(xs)), 1) if xs else None


def summarise(runs: list[RunResult]) -> dict:
    """One mode's figures over its runs (consecutive config seeds): ate_cm the mean ATE (None if a run has
    none), ate_cm_runs each run's, times averaged over all runs' frames and keyframes, lost
    the worst run's, the degenerate shares averaged."""
    ates = [r.ate_cm for r in runs]
    shares = (lambda key: None if any(getattr(r, key) is None for r in runs)
              else round(float(np.mean([getattr(r, key) for r in runs])), 3))
    return {"ate_cm": None if None in ates else float(np.mean(ates)),
            "ate_cm_runs": [None if a is None else round(a, 4) for a in ates],
            "track_ms_per_frame": mean([t for r in runs for t in r.track_ms]),
            "mapping_ms_per_keyframe": mean([t for r in runs for t in r.keyframe_ms]),
            "first_keyframe_ms": round(float(np.mean([r.first_keyframe_ms for r in runs]))),
            "wall_s": round(float(np.mean([r.wall_s for r in runs])), 1), "lost": max(r.lost for r in runs),
            "degenerate": shares("degenerate"), "geometry_degenerate": shares("geometry_degenerate")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=150, help="synthetic scene frames (0: no synthetic scene)")
    p.add_argument("--stress-frames", type=int, default=120, help="frames of each stress scene")
    p.add_argument("--size", default="640x480", help="synthetic scene image size WxH")
    p.add_argument("--seed", type=int, default=0, help="seed of the generated scenes")
    p.add_argument("--runs", type=int, default=3,
                   help="NIS-SLAM runs per sequence and mode, config seeds s..s+runs-1 from the config's "
                        "seed s (their sampling of points and rays); ATE is their mean (Open3D is "
                        "deterministic: one run)")
    p.add_argument("--real-frames", type=int, default=50,
                   help="at most this many frames per real sequence (never past its last GT pose)")
    p.add_argument("--modes", default=",".join(DEFAULT_MODES),
                   help=f"comma-separated tracking modes of {MODES} (sdf+render, slow on a CPU, on request)")
    p.add_argument("--render-frames", type=int, default=10,
                   help="frames per sequence for the slow 'render' mode (0: all the others use)")
    p.add_argument("--mapping-budget", choices=sorted(BUDGETS), default="small")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value for every NIS-SLAM run, e.g. tracking.sdf_points=1024 or seed=1")
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    p.add_argument("--sequences", default=",".join(["synthetic", *(f"stress_{k}" for k in STRESS_SCENES), *REAL]),
                   help="comma-separated subset to run")
    p.add_argument("--work", default=str(ROOT / "out" / "bench_tracking"))
    args = p.parse_args()
    modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise SystemExit(f"--modes: unknown {bad}; choose from {MODES}")
    if args.runs < 1:
        raise SystemExit(f"--runs must be >= 1, got {args.runs}")
    width, height = (int(v) for v in args.size.lower().split("x"))
    torch.set_num_threads(SlamConfig().threads)
    t_start = time.perf_counter()

    sequences: list[tuple[str, RGBDSequence, int]] = []
    wanted = set(args.sequences.split(","))
    if args.frames > 0 and "synthetic" in wanted:
        scene = Path(args.work) / f"scene_s{args.seed}_{args.frames}_{width}x{height}"
        if not (scene / "scene.yaml").is_file():
            generate_scene(scene, seed=args.seed, n_frames=args.frames, width=width, height=height, overwrite=True)
        sequences.append(("synthetic", open_sequence(scene, kind="synthetic"), args.frames))
    for kind in STRESS_SCENES:
        if f"stress_{kind}" not in wanted:
            continue
        scene = Path(args.work) / f"stress_{kind}_s{args.seed}_{args.stress_frames}_{width}x{height}"
        if not (scene / "scene.yaml").is_file():
            generate_scene(scene, seed=args.seed, n_frames=args.stress_frames, width=width, height=height,
                           overwrite=True, stress=kind)
        sequences.append((f"stress_{kind}", open_sequence(scene, kind="synthetic"), args.stress_frames))
    data = Path(args.data)
    for name, rel in REAL.items():
        if name not in wanted:
            continue
        path = data / rel
        if not path.is_dir():
            raise SystemExit(f"{path}: real sequence missing (--data points at ../shared/data)")
        seq = IclNuimSequence(path) if name.startswith("icl") else undistorted(open_sequence(path))  # as nis-slam run
        last_gt = max(i for i in range(len(seq)) if seq.poses_gt[i] is not None)
        sequences.append((name, seq, min(last_gt + 1, args.real_frames)))  # frames after the last GT pose add no ATE

    rows: dict[str, dict] = {}
    for name, seq, n in sequences:
        kind = seq.kind if seq.kind != "icl" else "replica"  # ICL-NUIM: clean synthetic depth, like Replica
        cfg0 = config_for(kind, MODES[0], args.mapping_budget, args.set)
        duration = float(seq.timestamps[n - 1] - seq.timestamps[0]) + 1.0 / 30.0
        row: dict = {"frames": n, "size": f"{seq.intrinsics.width}x{seq.intrinsics.height}",
                     "gt_frames": sum(seq.poses_gt[i] is not None for i in range(n)),
                     "duration_s": round(duration, 2), "config": kind}
        o3d_res = run_open3d(seq, n, cfg0.render.far)
        row["open3d"] = {"ate_cm": o3d_res.ate_cm, "ms_per_frame": mean(o3d_res.track_ms), "failed_frames": o3d_res.lost}
        o3d_hybrid = run_open3d(seq, n, cfg0.render.far, hybrid=True)
        row["open3d-hybrid"] = {"ate_cm": o3d_hybrid.ate_cm, "ms_per_frame": mean(o3d_hybrid.track_ms),
                                "failed_frames": o3d_hybrid.lost}
        for mode in modes:
            m = n if mode != "render" or args.render_frames <= 0 else min(n, args.render_frames)
            cfg = config_for(kind, mode, args.mapping_budget, args.set)
            runs = [run_nis(seq, m, apply_overrides(cfg, [f"seed={cfg.seed + k}"])) for k in range(args.runs)]
            entry = summarise(runs)
            entry["frames"] = m
            seq_s = float(seq.timestamps[m - 1] - seq.timestamps[0]) + 1.0 / 30.0
            entry["wall_over_duration"] = round(entry["wall_s"] / seq_s, 2)
            if m < n:  # Open3D on the same frames as this shorter run
                short = run_open3d(seq, m, cfg0.render.far)
                entry["open3d_same_frames_ate_cm"] = short.ate_cm
                entry["open3d_hybrid_same_frames_ate_cm"] = run_open3d(seq, m, cfg0.render.far, hybrid=True).ate_cm
            row[mode] = entry
            print(f"[{name}] {mode}: {json.dumps(entry)}", flush=True)
        rows[name] = row

    def fmt(x) -> str:
        return "-" if x is None else f"{x:.2f}" if isinstance(x, float) else str(x)

    print()
    head = (f"{'sequence':<24}{'method':<14}{'frames':>7}{'ATE cm':>9}{'track ms':>10}{'map ms/kf':>11}{'wall/dur':>10}"
            f"{'lost':>6}{'degen':>7}{'geo deg':>9}")
    print(head)
    print("-" * len(head))
    for name, row in rows.items():
        for i, method in enumerate(("open3d", "open3d-hybrid")):
            o = row[method]
            print(f"{name if i == 0 else '':<24}{method:<14}{row['frames']:>7}{fmt(o['ate_cm']):>9}"
                  f"{fmt(o['ms_per_frame']):>10}{'-':>11}{'-':>10}{'-':>6}{'-':>7}{'-':>9}")
        for mode in modes:
            e = row[mode]
            print(f"{'':<24}{mode:<14}{e['frames']:>7}{fmt(e['ate_cm']):>9}{fmt(e['track_ms_per_frame']):>10}"
                  f"{fmt(e['mapping_ms_per_keyframe']):>11}{fmt(e['wall_over_duration']):>10}{e['lost']:>6}"
                  f"{fmt(e['degenerate']):>7}{fmt(e['geometry_degenerate']):>9}")
    result = {
        "sequences": rows, "modes": modes, "mapping_budget": args.mapping_budget,
        "mapping_overrides": BUDGETS[args.mapping_budget], "set": args.set, "threads": SlamConfig().threads,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"), "load_average_1min": round(os.getloadavg()[0], 2),
        "total_s": round(time.perf_counter() - t_start, 1),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),  # whole process
    }
    print(json.dumps(result))
    record_result("tracking", result, p, args,
                  lab=["mapping budget below the shipped configs'"] if BUDGETS[args.mapping_budget] else [])


if __name__ == "__main__":
    main()
