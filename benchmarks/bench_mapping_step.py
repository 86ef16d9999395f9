"""Profile of one mapping iteration: ms per iteration by stage, reference and fused path side by side.

Maps a few keyframes of a synthetic room (GT poses) at the default config, then times
``Mapper.optimize`` iterations with ``mapping.kernels`` = reference and fused alternately on the
same map (blocks of iterations interleaved, so load drift on a shared machine hits both; also
the reference path at the former sampling, 32 stratified samples over [near, far]), with
the mapper's stage clock (batch, sample, smoothness, forward, backward, step) and the process
CPU time per iteration (all threads; less distorted than wall time on a shared machine), and
the median over the blocks of each path's wall ms per iteration (a slow spell of the machine
moves it less than the mean; ``median_speedup*``). ``--ops`` adds a
torch.profiler count of the operators one iteration of each path runs. Also reports how many of
the samples per ray carry weight (> 1e-4, the decoders' cut; and > 1e-2). Last line: one JSON
object, also appended to ``results/mapping_step.jsonl`` (``benchmarks/results_file.py``).

    .venv/bin/python benchmarks/bench_mapping_step.py                 # 640x480, 2048 rays, 2 threads
    .venv/bin/python benchmarks/bench_mapping_step.py --ops --iterations 10
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP (see bench_tracking.py)

import argparse  # noqa: E402
import copy  # noqa: E402
import ctypes  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's package, whatever the environment has installed

from nis_slam_core.config import SlamConfig, apply_overrides  # noqa: E402
from nis_slam_core.datasets import open_sequence  # noqa: E402
from nis_slam_core.mapping import KeyframeInput, Mapper, StageClock  # noqa: E402
from nis_slam_core.render import pixel_rays, render_rays, sample_depths  # noqa: E402
from nis_slam_core.slam import Semantics2D  # noqa: E402
from nis_slam_core.synthetic import generate_scene  # noqa: E402
from results_file import record_result, small_image  # noqa: E402

PATHS = ("reference", "fused")
# The mapping rays' stratified samples before render.mapping_n_uniform / mapping_uniform_span:
# 32 over [near, far] (43 per ray), run on the reference path as the baseline.
BASELINE = "reference_paper_samples"


def keep_heap() -> None:
    """Keep freed memory in glibc's heap (no mmap per large block, no trimming): an iteration
    allocates and frees tens of MB of temporaries, and with the defaults many of them come back
    as fresh pages that fault in again on first touch."""
    libc = ctypes.CDLL("libc.so.6")
    m_trim_threshold, m_mmap_threshold = -1, -3
    if not (libc.mallopt(m_mmap_threshold, 1 << 30) and libc.mallopt(m_trim_threshold, 1 << 31)):
        raise SystemExit("mallopt failed")


def open_scene(args):
    """The synthetic room's sequence (generated once under ``--work``)."""
    width, height = (int(v) for v in args.size.lower().split("x"))
    n_frames = args.keyframes * args.keyframe_every
    scene_dir = Path(args.work) / f"scene_s{args.seed}_{n_frames}_{width}x{height}"
    if not (scene_dir / "scene.yaml").is_file():
        generate_scene(scene_dir, seed=args.seed, n_frames=n_frames, width=width, height=height)
    return open_sequence(scene_dir, kind="synthetic")


def new_mapper(cfg: SlamConfig, seq) -> Mapper:
    """An empty mapper over the room's box padded by 0.5 m."""
    cfg.semantic.n_classes = len(seq.class_names)
    room = seq.room_bounds
    return Mapper(cfg, seq.intrinsics, len(seq.class_names), bounds=np.stack([room[0] - 0.5, room[1] + 0.5]))


def first_map(args, cfg: SlamConfig) -> dict[str, object]:
    """Time to the first usable map: the first keyframe's iterations run in steps; after each
    the tracker (default "sdf" mode, started at the keyframe's pose) tracks the next frame;
    usable = tracked (ok), its residual under the tracker's lost threshold
    (``max_surface_residual`` truncations) and its pose within 1 cm of the ground truth."""
    from nis_slam_core.tracking import Tracker

    seq = open_scene(args)
    cfg = copy.deepcopy(cfg)
    cfg.mapping.first_frame_iterations = 0  # every iteration is run (and timed) below
    mapper = new_mapper(cfg, seq)
    f0, f1 = seq[0], seq[1]
    mapper.add_keyframe(KeyframeInput(0, f0.color, f0.depth, f0.pose_gt,
                                      Semantics2D.from_labels(f0.labels_gt, len(seq.class_names)).probs))
    rows, spent, done = [], 0.0, 0
    limit = Tracker.max_surface_residual * cfg.model.truncation
    for n in (1, 2, 3, 5, 10, 15, 20, 30, 40, 60, 80, 100):
        t0 = time.perf_counter()
        mapper.optimize(n - done, optimize_poses=False)
        spent += time.perf_counter() - t0
        done = n
        tracker = Tracker(cfg, seq.intrinsics, len(seq.class_names))
        tracker.update_map(mapper.snapshot())
        tracker.set_pose(f0.pose_gt)
        res = tracker.track(f1.color, f1.depth)
        err_cm = 100.0 * float(np.linalg.norm(res.pose[:3, 3] - f1.pose_gt[:3, 3]))
        usable = bool(res.ok and res.residual < limit and err_cm < 1.0)
        rows.append({"iterations": n, "seconds": round(spent, 2), "residual_mm": round(1000 * res.residual, 2),
                     "pose_error_cm": round(err_cm, 3), "ok": bool(res.ok), "usable": usable})
        print(rows[-1])
        if len([r for r in rows if r["usable"]]) >= 3:
            break
    first = next((r for r in rows if r["usable"]), None)
    return {"lost_threshold_mm": round(1000 * limit, 1), "steps": rows,
            "usable_after_s": None if first is None else first["seconds"],
            "usable_after_iterations": None if first is None else first["iterations"]}


def build_mapper(args, cfg: SlamConfig) -> tuple[Mapper, object]:
    """A mapper over ``--keyframes`` keyframes (every ``--keyframe-every`` frames) of the room."""
    seq = open_scene(args)
    mapper = new_mapper(cfg, seq)
    for k in range(args.keyframes):
        f = seq[k * args.keyframe_every]
        sem = Semantics2D.from_labels(f.labels_gt, len(seq.class_names)).probs
        mapper.add_keyframe(KeyframeInput(k * args.keyframe_every, f.color, f.depth, f.pose_gt, sem))
        if k > 0:
            mapper.optimize(args.fit_iterations)
    return mapper, seq


def weighted_samples(mapper: Mapper) -> dict[str, float]:
    """Mean samples per ray (of M_c + M_f) whose normalised weight exceeds 1e-4 and 1e-2, and
    those (and the weight mass) beyond the depth-guided band, and the samples behind it (no loss
term reaches them), over one batch of the mapper's rays."""
    cfg, cam = mapper.cfg, mapper.camera
    r = cfg.render
    with torch.no_grad():
        b = mapper._batch(cfg.mapping.rays)
        c2w = torch.stack(mapper.poses0)[b["kf"]]
        rays = pixel_rays(c2w, b["u"], b["v"], cam)
        z = sample_depths(b["depth"], r.mapping_n_uniform, r.n_surface, r.near, r.far, r.surface_range, mapper.gen,
                          inner_range=r.surface_inner_range, uniform_to_depth=r.mapping_uniform_span == "depth")
        w = render_rays(mapper.model, rays, z, r.delta, color=False, semantics=False).weights
        outside = (z - b["depth"][:, None]).abs() > r.surface_range  # beyond the depth-guided band
    return {"samples": int(w.shape[1]),
            "weight_gt_1e-4": round(float((w > 1e-4).sum(1).float().mean()), 2),
            "weight_gt_1e-2": round(float((w > 1e-2).sum(1).float().mean()), 2),
            "outside_band_weight_gt_1e-4": round(float(((w > 1e-4) & outside).sum(1).float().mean()), 3),
            "weight_mass_outside_band": round(float((w * outside).sum(1).mean()), 4),
            "behind_band": round(float((z > b["depth"][:, None] + r.surface_range).sum(1).float().mean()), 2)}


def op_counts(mapper: Mapper) -> dict[str, object]:
    """Operators (count, self CPU ms) of one iteration, by torch.profiler."""
    from torch.profiler import ProfilerActivity, profile

    mapper.optimize(1)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        mapper.optimize(1)
    events = [e for e in prof.key_averages() if not e.key.startswith("ProfilerStep")]
    top = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)[:8]
    return {"ops": int(sum(e.count for e in events if e.key.startswith("aten::"))),
            "top_self_ms": {e.key: round(e.self_cpu_time_total / 1000.0, 2) for e in top}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="640x480")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--keyframes", type=int, default=4)
    p.add_argument("--keyframe-every", type=int, default=5)
    p.add_argument("--init-iterations", type=int, default=100, help="first keyframe's iterations")
    p.add_argument("--fit-iterations", type=int, default=20, help="iterations after each later keyframe")
    p.add_argument("--iterations", type=int, default=60, help="timed iterations per path")
    p.add_argument("--block", type=int, default=5, help="iterations per interleaved block")
    p.add_argument("--keep-heap", action="store_true",
                   help="glibc: no mmap for large blocks, no heap trimming (keep_heap)")
    p.add_argument("--no-baseline", dest="baseline", action="store_false",
                   help="skip the reference path at the former 43 samples per ray")
    p.add_argument("--ops", action="store_true", help="count the operators per iteration (torch.profiler)")
    p.add_argument("--first-map", action="store_true",
                   help="only measure the time to the first usable map (first keyframe, next frame tracked)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--work", default=str(ROOT / "out" / "bench_mapping_step"))
    args = p.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    if args.keep_heap:
        keep_heap()
    cfg = apply_overrides(SlamConfig(), args.set)
    cfg.threads = args.threads
    cfg.mapping.first_frame_iterations = args.init_iterations
    torch.set_num_threads(args.threads)
    torch.manual_seed(cfg.seed)
    if args.first_map:
        result = {"benchmark": "mapping_first_map", "size": args.size, "threads": args.threads,
                  "kernels": cfg.mapping.kernels, **first_map(args, cfg),
                  "load_avg": [round(x, 2) for x in os.getloadavg()]}
        print(json.dumps(result))
        record_result("mapping_step", result, p, args, lab=small_image(*size))
        return
    t0 = time.perf_counter()
    mapper, _ = build_mapper(args, cfg)
    setup_s = time.perf_counter() - t0
    mapper.cfg.mapping.kernels = "fused"
    if not mapper.uses_fused_kernels():
        raise SystemExit("the fused kernels do not apply (build them: python -m nis_slam_core.encoding._build)")

    r = mapper.cfg.render
    own = (r.mapping_n_uniform, r.mapping_uniform_span)
    runs = (BASELINE, *PATHS) if args.baseline else PATHS

    def use(run: str) -> None:
        mapper.cfg.mapping.kernels = "reference" if run == BASELINE else run
        r.mapping_n_uniform, r.mapping_uniform_span = (32, "far") if run == BASELINE else own

    clocks = {k: StageClock() for k in runs}
    for k in runs:  # warm-up
        use(k)
        mapper.optimize(2)
    cpu = {k: 0.0 for k in runs}  # process CPU seconds (all threads): less hit by a shared machine
    blocks: dict[str, list[float]] = {k: [] for k in runs}  # wall ms per iteration of each block
    done = 0
    while done < args.iterations:
        n = min(args.block, args.iterations - done)
        for k in runs:
            use(k)
            mapper.clock = clocks[k]
            c0, t0 = time.process_time(), time.perf_counter()
            mapper.optimize(n)
            cpu[k] += time.process_time() - c0
            blocks[k].append(1000.0 * (time.perf_counter() - t0) / n)
        done += n
    mapper.clock = None
    use(BASELINE)
    weighted_paper = weighted_samples(mapper)
    use("fused")
    ms = {k: {s: round(1000.0 * v / c.iterations, 2) for s, v in c.seconds.items()} for k, c in clocks.items()}
    total = {k: round(sum(v.values()), 2) for k, v in ms.items()}
    median_block = {k: round(float(np.median(v)), 2) for k, v in blocks.items()}
    for k in runs:
        print(f"{k:>23}: {total[k]:7.1f} ms/iteration  " + "  ".join(f"{s} {v:.1f}" for s, v in ms[k].items()))
    result = {
        "benchmark": "mapping_step", "size": args.size, "rays": cfg.mapping.rays, "threads": args.threads,
        "samples_per_ray": cfg.render.mapping_n_uniform + cfg.render.n_surface,
        "ms_per_iteration": total, "stages_ms": ms,
        "speedup": round(total["reference"] / total["fused"], 2),
        "cpu_ms_per_iteration": {k: round(1000.0 * cpu[k] / args.iterations, 2) for k in runs},
        "cpu_speedup": round(cpu["reference"] / cpu["fused"], 2),
        "median_block_ms": median_block,
        "median_speedup": round(median_block["reference"] / median_block["fused"], 2),
        **({"speedup_vs_baseline": round(total[BASELINE] / total["fused"], 2),
            "median_speedup_vs_baseline": round(median_block[BASELINE] / median_block["fused"], 2),
            "cpu_speedup_vs_baseline": round(cpu[BASELINE] / cpu["fused"], 2)} if args.baseline else {}),
        "weighted": weighted_samples(mapper), "weighted_paper_samples": weighted_paper,
        "iterations": args.iterations, "keep_heap": args.keep_heap, "setup_s": round(setup_s, 1),
        "load_avg": [round(x, 2) for x in os.getloadavg()],
    }
    if args.ops:
        for k in PATHS:
            mapper.cfg.mapping.kernels = k
            result[f"ops_{k}"] = op_counts(mapper)
    print(json.dumps(result))
    record_result("mapping_step", result, p, args, lab=small_image(*size))


if __name__ == "__main__":
    main()
