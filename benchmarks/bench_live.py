"""Live operation: the node system keeping pace with a 30 Hz camera (issue #14).

    .venv/bin/python benchmarks/bench_live.py [--sequences synthetic,synthetic_noisy,fr2desk,7scenes] [--frames 300]
                                              [--seed 11] [--rate 1.0] [--params launch_scripts/params.yaml]
                                              [--out out/bench_live] [--reference SEQS] [--no-cli]
                                              [--set SECTION.KEY=VALUE ...]

Per sequence, the bag (640x480 as recorded, depth 16UC1 mm as drivers send it) is played at
``--rate`` (1 = the recorded 30 Hz) into ``nis-slam-launch`` with ``--params`` unchanged but
for the anchoring every evaluation does (the first pose is the ground truth's; synthetic
scenes also get the room as map box). A separate probe process (this one, its own DDS
participant) notes when each colour image and each /nis_slam/pose appeared on the wire and
every node's status (queue lengths); psutil samples each node's CPU and peak RSS.

Figures per sequence: the fraction of frames with a pose, image-to-pose latency p50/p95,
the queues' growth (mean queued over the last quarter of the run minus the first quarter,
per node), the ATE of the poses as published (not after the run's refinement) and of the
saved trajectory, the seconds from the last image to the saved final mesh, per-node CPU %
and peak RSS; with the reference (default), ``nis-slam run`` on the exact schedule with the
same core config, its ATE and, for synthetic scenes, both meshes' Accuracy / Completion; with
``--no-cli`` off, ``nis-slam run --live`` (the live schedule in one process) on the synthetic
scene. The synthetic scene's seed 11 is held out (the live defaults were tuned on seed 7).

``ok`` per sequence: pose fraction >= 0.95, latency p50 <= 50 ms and p95 <= 100 ms, no queue
growing, live ATE <= 1.0 cm (synthetic) or <= 1.5 x the exact ATE (real sequences and the
synthetic room with Kinect-like depth noise, ``synthetic_noisy``), mesh
Accuracy and Completion within 20 % of exact. Prints a table, one JSON line per sequence as it
finishes, and all of them last as one JSON line.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nis_slam_core.config import save_config  # noqa: E402
from nis_slam_core.datasets import open_sequence  # noqa: E402
from nis_slam_core.eval.ate import Trajectory, evaluate_ate, read_tum_trajectory  # noqa: E402
from nis_slam_core.geometry import pose_to_tum  # noqa: E402
from nis_slam_ros.node_config import config_from_params_file  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from results_file import record_result  # noqa: E402


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench_nodes = _load("bench_nodes", ROOT / "benchmarks" / "bench_nodes.py")
demo = _load("demo", ROOT / "scripts" / "demo.py")

SHARED = (ROOT / ".." / "shared" / "data").resolve()
SYNTHETIC = ("synthetic", "synthetic_noisy")
REAL = {"fr2desk": SHARED / "tum_fr2_desk_first50" / "rgbd_dataset_freiburg2_desk",
        "7scenes": SHARED / "7scenes_redkitchen_150-199_png"}
TARGETS = {"pose_fraction": 0.95, "latency_p50_ms": 50.0, "latency_p95_ms": 100.0, "synthetic_ate_cm": 1.0,
           "real_ate_ratio": 1.5, "mesh_ratio": 1.2}


class StatusProbe(bench_nodes.Probe):
    """The images/poses probe, also recording every node's status (queue lengths over time)."""

    def __init__(self, domain_id: int, params: Path):
        super().__init__(domain_id, params)
        from std_msgs.msg import String

        topics = config_from_params_file(params, "tracking_node")[0].topics
        self.statuses: list[tuple[float, dict]] = []
        self.node.create_subscription(String, topics.status.name, self._on_status, 50)

    def _on_status(self, msg) -> None:
        try:
            body = json.loads(msg.data)
        except ValueError:
            return
        with self.lock:
            self.statuses.append((time.time_ns(), body))  # the clock of the images' arrival times

    def queue_growth(self, window: tuple[int, int] | None) -> dict[str, dict]:
        """Per node: the largest queue seen and mean(last quarter) - mean(first quarter) of the
        statuses that arrived while frames were streaming: ``window`` (ns, first image to last
        pose; None: none). After the input ends the deferred keyframes go to mapping at once:
        a queue then says nothing about keeping pace."""
        with self.lock:
            rows = [(t, b) for t, b in self.statuses if window is not None and window[0] <= t <= window[1]]
        out = {}
        for name in bench_nodes.NODES:
            q = [(t, b.get("queued", 0) + b.get("pending_keyframes", 0)) for t, b in rows if b.get("node") == name]
            if len(q) < 4:
                continue
            vals = np.array([v for _, v in q], np.float64)
            k = max(1, len(vals) // 4)
            out[name] = {"max_queued": int(vals.max()), "growth": round(float(vals[-k:].mean() - vals[:k].mean()), 2)}
        return out


def prepare(name: str, args, work: Path) -> tuple[Path, bool]:
    """(dataset folder, synthetic?) of a sequence; synthetic scenes are rendered once
    ("synthetic_noisy": the same room and path with Kinect-like depth noise)."""
    if name in SYNTHETIC:
        noisy = name == "synthetic_noisy"
        folder = work / f"{name}_s{args.seed}_{args.frames}"
        stamp = folder / "bench_scene.json"
        wanted = {"frames": args.frames, "seed": args.seed, "size": [640, 480], "depth_noise": noisy}
        if not (stamp.is_file() and json.loads(stamp.read_text()) == wanted):
            from nis_slam_core.synthetic import generate_scene

            print(f"[bench] rendering the {name} scene ({args.frames} frames, seed {args.seed})", flush=True)
            generate_scene(folder, seed=args.seed, n_frames=args.frames, width=640, height=480, overwrite=True,
                           progress=True, depth_noise=noisy)
            stamp.write_text(json.dumps(wanted))
        return folder, True
    folder = REAL[name]
    if not folder.is_dir():
        raise FileNotFoundError(f"{name}: {folder} not found (../shared/data)")
    return folder, False


def anchored_params(params: Path, seq, synthetic: bool, out: Path, overrides: list[str]) -> Path:
    """``params`` with the first pose anchored to ground truth (and the room as map box), and
    ``overrides`` ("section.key=value", YAML values) applied to every node's ``slam``."""
    data = yaml.safe_load(params.read_text())
    slam = data.setdefault("/**", {}).setdefault("ros__parameters", {}).setdefault("slam", {})
    for item in overrides:
        key, sep, value = item.partition("=")
        *sections, name = key.split(".")
        if not sep or not name:
            raise SystemExit(f"--set {item!r}: expected SECTION.KEY=VALUE")
        node = slam
        for section in sections:
            node = node.setdefault(section, {})
        node[name] = yaml.safe_load(value)
    sections = {"tracking_node": {"initial_pose": " ".join(f"{v:.9f}" for v in pose_to_tum(seq.poses_gt[0]))}}
    if synthetic:
        room = np.asarray(seq.room_bounds)
        sections["mapping_node"] = {"map_bounds": " ".join(f"{v:.3f}" for v in np.concatenate([room[0] - 0.5,
                                                                                               room[1] + 0.5]))}
    for node, values in sections.items():
        data.setdefault(node, {}).setdefault("ros__parameters", {}).update(values)
    path = out / "params.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def ate_cm(est: Trajectory | None, seq) -> float | None:
    if est is None or len(est) < 3:
        return None
    gt = Trajectory(np.asarray(seq.timestamps, np.float64), np.stack(seq.poses_gt))
    return round(evaluate_ate(est, gt).rmse * 100, 3)


def mesh_figures(run: Path, seq) -> dict | None:
    if getattr(seq, "mesh_path", None) is None or not (run / "mesh.ply").is_file():
        return None
    m = demo.evaluate(run, Path(seq.root)).get("mesh")
    return None if m is None else {k: round(m[k], 3) for k in ("accuracy_cm", "completion_cm",
                                                               "completion_ratio_percent", "faces")}


def run_nodes(args, bag: Path, params: Path, run: Path, seq) -> dict:
    """The node system at ``--rate``, probed: the figures of one sequence."""
    domain = 1 + os.getpid() % 200
    cmd, env = demo.launch_command(bag, run, params, args.rate, domain)
    cmd += ["--timeout", f"{len(seq) / 30.0 / args.rate + 300:.0f}", "--drain-timeout", "120"]
    run.mkdir(parents=True, exist_ok=True)
    print(f"[bench] node system x{args.rate:g} (logs in {run / 'logs'}):\n  {' '.join(cmd)}", flush=True)
    probe = StatusProbe(domain, params)
    import subprocess

    try:
        t0 = time.perf_counter()
        with open(run / "launch.out", "w") as so, open(run / "launch.err", "w") as se:
            proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=so, stderr=se)
        sampler = bench_nodes.Sampler(proc)
        try:
            finished = bench_nodes.wait_or_timeout(proc, args.timeout, "the node system")
        finally:
            sampler.close()
            sampler.sample()
            bench_nodes.stop_process(proc, list(sampler.seen.values()))
    finally:
        probe.close()
    got = probe.report()
    f = got["figures"]
    write_frame_times(run / "frame_times.tsv", probe)
    last_image_ns = max(probe.images.values()) if probe.images else None
    mesh_file = run / "mesh.ply"
    finish_s = (round(mesh_file.stat().st_mtime - last_image_ns / 1e9, 1)
                if mesh_file.is_file() and last_image_ns else None)
    saved = read_tum_trajectory(run / "trajectory.txt") if (run / "trajectory.txt").is_file() else None
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else {}
    trk = summary.get("tracking_node", {})
    return {
        "launcher_exit": proc.returncode, "finished": finished, "wall_s": round(time.perf_counter() - t0, 1),
        "frames_sent": len(seq), "frames_in": f["frames_in"], "poses_out": f["poses_out"],
        "pose_fraction": round(len({s for s, _, _ in probe.poses}) / max(len(seq), 1), 3),
        "latency_p50_ms": f["latency_ms_median"], "latency_p95_ms": f["latency_ms_p95"],
        "first_pose_s": f["first_pose_s"], "queues": probe.queue_growth(got["window"]),
        "ate_published_cm": ate_cm(got["trajectory"], seq), "ate_saved_cm": ate_cm(saved, seq),
        "tracking_states": {k[6:]: v for k, v in trk.get("events", {}).items() if k.startswith("state_")},
        "keyframes": summary.get("mapping_node", {}).get("keyframes"),
        "tracking_drops": trk.get("drops"), "final_map_s": finish_s,
        "mesh": mesh_figures(run, seq), "processes": sampler.report(got["window"]),
    }


def write_frame_times(path: Path, probe: StatusProbe) -> None:
    """One row per colour image the probe saw: its stamp and when it and its first pose
    arrived (ns, the probe's clock; empty: no pose), so a run's latency can be read frame by
    frame."""
    with probe.lock:
        images = dict(probe.images)
        poses: dict[int, int] = {}
        for stamp, arrival, _ in probe.poses:
            poses.setdefault(stamp, arrival)
    rows = ["stamp_ns\timage_arrival_ns\tpose_arrival_ns"]
    rows += [f"{s}\t{a}\t{poses.get(s, '')}" for s, a in sorted(images.items())]
    path.write_text("\n".join(rows) + "\n")


def run_cli(args, folder: Path, config: Path, out: Path, live: bool, seq) -> dict:
    """``nis-slam run`` (exact, or --live at --rate) with the nodes' core config."""
    import subprocess

    cmd = [str(Path(sys.executable).with_name("nis-slam")), "run", str(folder), "--out", str(out), "--config",
           str(config), "--semantic-eval-frames", "0", "--overwrite"]  # the folder of an earlier run is reused
    if live:
        cmd += ["--live", "--rate", str(args.rate)]
    print(f"[bench] {'live' if live else 'exact'} CLI:\n  {' '.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    with open(str(out) + ".log", "w") as log:
        proc = subprocess.run(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                              timeout=args.timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"nis-slam run failed (exit {proc.returncode}); see {out}.log")
    m = json.loads((out / "metrics.json").read_text())
    res = {"wall_s": round(time.perf_counter() - t0, 1), "ate_saved_cm": ate_cm(read_tum_trajectory(
        out / "trajectory.txt"), seq), "mesh": mesh_figures(out, seq)}
    if live:
        lv = m["live"]
        res |= {"pose_fraction": lv["pose_fraction"], "latency_p50_ms": lv["latency_ms_p50"],
                "latency_p95_ms": lv["latency_ms_p95"], "states": lv["states"], "final_map_s": lv["finish_s"],
                "ate_published_cm": ate_cm(read_tum_trajectory(out / "trajectory_live.txt"), seq)}
    return res


def verdict(name: str, live: dict, exact: dict | None) -> dict:
    """Each target met or not (absent: not measured)."""
    t = TARGETS
    checks = {"pose_fraction": live["pose_fraction"] >= t["pose_fraction"],
              "latency_p50": live["latency_p50_ms"] is not None and live["latency_p50_ms"] <= t["latency_p50_ms"],
              "latency_p95": live["latency_p95_ms"] is not None and live["latency_p95_ms"] <= t["latency_p95_ms"]}
    if live.get("queues"):  # a short recording streams for fewer status periods than a growth needs
        checks["queues_bounded"] = all(q["growth"] <= 1.0 for q in live["queues"].values())
    ate = live["ate_published_cm"]
    if name == "synthetic":
        checks["ate"] = ate is not None and ate <= t["synthetic_ate_cm"]
    elif exact is not None and exact.get("ate_saved_cm"):  # real sensors and the noisy synthetic room
        checks["ate"] = ate is not None and ate <= t["real_ate_ratio"] * exact["ate_saved_cm"]
    if exact is not None and exact.get("mesh") and live.get("mesh"):
        checks["mesh"] = all(live["mesh"][k] <= t["mesh_ratio"] * exact["mesh"][k]
                             for k in ("accuracy_cm", "completion_cm"))
    return checks


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", default="synthetic,synthetic_noisy,fr2desk,7scenes")
    ap.add_argument("--frames", type=int, default=300, help="synthetic scene length")
    ap.add_argument("--seed", type=int, default=11, help="synthetic scene seed (11 is held out)")
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--params", type=Path, default=ROOT / "launch_scripts" / "params.yaml")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_live")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per run")
    ap.add_argument("--reference", default="synthetic,synthetic_noisy,fr2desk,7scenes",
                    help="sequences that also get the exact-schedule nis-slam run ('' = none)")
    ap.add_argument("--no-cli", action="store_true", help="skip nis-slam run --live on the synthetic scene")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a slam.* parameter of every node (a lab result), e.g. live.map_check=0")
    args = ap.parse_args()
    from nis_slam_ros.bag import convert_sequence

    args.out.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    results = {}
    for name in [s for s in args.sequences.split(",") if s]:
        out = args.out / name
        out.mkdir(parents=True, exist_ok=True)
        folder, synthetic = prepare(name, args, args.out / "scenes")
        seq = open_sequence(folder)
        bag = out / "bag"
        if not (bag / "metadata.yaml").is_file():
            convert_sequence(folder, bag, depth_encoding="16UC1", progress=False)
        params = anchored_params(args.params, seq, synthetic, out, args.set)
        live = run_nodes(args, bag, params, out / "run", seq)
        slam = config_from_params_file(params, "tracking_node")[1]
        exact = live_cli = None
        if name in args.reference.split(","):
            slam.schedule = "exact"
            save_config(slam, out / "exact_config.yaml")
            exact = run_cli(args, folder, out / "exact_config.yaml", out / "exact", False, seq)
        if synthetic and not args.no_cli:
            slam.schedule = "live"
            save_config(slam, out / "live_config.yaml")
            live_cli = run_cli(args, folder, out / "live_config.yaml", out / "cli_live", True, seq)
        checks = verdict(name, live, exact)
        results[name] = {"frames": len(seq), "nodes": live, "exact": exact, "cli_live": live_cli, "checks": checks,
                         "ok": bool(live["launcher_exit"] == 0 and all(checks.values()))}
        print(json.dumps({"sequence": name} | results[name]), flush=True)
    print(f"\n{'sequence':10s} {'poses':>6s} {'p50 ms':>7s} {'p95 ms':>7s} {'ATE live':>9s} {'ATE exact':>9s} "
          f"{'final s':>8s}  ok")
    for name, r in results.items():
        n, e = r["nodes"], r["exact"] or {}
        print(f"{name:10s} {n['pose_fraction']:6.2f} {n['latency_p50_ms'] or -1:7.1f} {n['latency_p95_ms'] or -1:7.1f} "
              f"{n['ate_published_cm'] or -1:9.3f} {e.get('ate_saved_cm') or -1:9.3f} {n['final_map_s'] or -1:8.1f}  "
              f"{r['ok']}")
    figures = {"benchmark": "bench_live", "rate": args.rate, "params": str(args.params.relative_to(ROOT))
               if args.params.is_relative_to(ROOT) else str(args.params),
               "machine": bench_nodes.machine(load0), "code": bench_nodes.code_version(), "sequences": results}
    print(json.dumps(figures))
    shipped = args.params.resolve() == (ROOT / "launch_scripts" / "params.yaml").resolve()
    record_result("live", figures, ap, args, lab=([] if shipped else ["params other than launch_scripts/params.yaml"])
                  + ([] if args.rate == 1.0 else [f"played at {args.rate:g}x"]))
    return 0 if all(r["ok"] for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
