"""The ROS 2 node system on a bag at its recorded rate (#6): frames in vs poses out, end-to-end
latency, per-node CPU and memory, and its ATE next to ``nis-slam run`` on the same data.

    .venv/bin/python benchmarks/bench_nodes.py [--frames 80] [--width 160 --height 120] [--rate 1.0]
                                               [--params launch_scripts/demo_params.yaml] [--out out/bench_nodes]
                                               [--slam-seeds 0,1,2]

Prepares the scene, bag and anchored params exactly as ``make demo`` does (the functions of
``scripts/demo.py``; default params the demo's CPU-light ``launch_scripts/demo_params.yaml``),
then

1. runs ``nis-slam-launch`` on the bag at ``--rate`` (segmentation, tracking and mapping nodes,
   the player). This process is a separate DDS participant: it subscribes to the colour image
   topic and ``/nis_slam/pose`` (names and QoS from the tracking node's params) and notes when
   each message arrived (the middleware's receive time). Latency of a pose = its arrival minus
   the arrival of the image with the same header stamp. Every ~0.5 s it samples the launcher's
   child processes (psutil, told apart by their command lines): CPU seconds and RSS, with the
   kernel's peak RSS (VmHWM);
2. runs ``nis-slam run`` on the scene with the tracking node's SlamConfig written out as
   ``--config``, the same first pose and map box (the CLI anchors synthetic scenes as the demo
   params do) and, when the nodes segment, the same ONNX segmenter;
3. evaluates both saved trajectories against ground truth (``nis_slam_core.eval.ate``: ATE RMSE
   after rigid alignment) and both meshes (``demo.evaluate``).

The bag carries the scene's depth as 32FC1 metres by default, so both runs see the same input
(``--depth-encoding 16UC1``: millimetres, as most drivers send it; the scene's PNGs hold 0.2 mm
steps, so millimetres alone cost the nodes accuracy the offline run does not lose).

Steps 1-3 run once per ``--slam-seeds`` seed (``slam.seed`` in the params; default 0,1,2): the
two runs part by small numerical differences (float32 message round trips, thread timing)
and from then on sample other rays and pixels, which moves the ATE as much as the seed does,
so one pair says little.
``ate_within_10pct``: the nodes' mean ATE over the seeds is at most 1.1 times the offline
mean. Latency, CPU, memory and meshes are the first seed's runs.

CPU is % of one core, for the node system's processes over the streaming window (first image
in to last pose out), for ``nis-slam run`` over its whole life; peak RSS covers each process's
whole life. Every process started is stopped on exit, Ctrl-C or a
timeout (SIGINT, then SIGTERM, then SIGKILL). Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nis_slam_core.config import save_config  # noqa: E402
from nis_slam_core.datasets import open_sequence  # noqa: E402
from nis_slam_core.eval.ate import Trajectory, evaluate_ate  # noqa: E402
from nis_slam_ros import dds  # noqa: E402
from nis_slam_ros.bag import bag_info  # noqa: E402
from nis_slam_ros.node_config import config_from_params_file, qos_profile  # noqa: E402
from results_file import machine as results_machine, record_result, small_image  # noqa: E402

_spec = importlib.util.spec_from_file_location("demo", ROOT / "scripts" / "demo.py")
demo = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(demo)

SAMPLE_PERIOD_S = 0.5
STOP_GRACE_S = (40.0, 5.0)  # SIGINT -> SIGTERM, SIGTERM -> SIGKILL (the launcher's own shutdown takes <= 25 s)
NODES = ("segmentation_node", "tracking_node", "mapping_node")


def process_name(cmdline: list[str]) -> str | None:
    """Which part of the benchmark a process is, by its command line."""
    text = " ".join(cmdline)
    for name in NODES:
        if f"nis_slam_ros.{name}" in text:
            return name
    if "nis_slam_ros.bag_cli" in text and " play " in text:
        return "player"
    if "nis_slam_ros.launch" in text:
        return "launcher"
    if "nis-slam run" in text or "nis_slam_core.cli run" in text:
        return "offline"
    return None


def peak_rss_bytes(pid: int) -> int:
    """The kernel's peak resident set (VmHWM) of a process; 0 when unreadable."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


class Sampler:
    """Samples a root process and its descendants every SAMPLE_PERIOD_S: (time ns, CPU s, RSS)
    per named process, and remembers every descendant so none outlives the benchmark."""

    def __init__(self, root: subprocess.Popen):
        self.root = psutil.Process(root.pid)
        self.samples: dict[str, list[tuple[int, float, int]]] = {}
        self.peak: dict[str, int] = {}
        self.seen: dict[int, psutil.Process] = {}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while not self.stop.is_set():
            self.sample()
            self.stop.wait(SAMPLE_PERIOD_S)

    def sample(self) -> None:
        try:
            procs = [self.root] + self.root.children(recursive=True)
        except psutil.NoSuchProcess:
            procs = [p for p in self.seen.values() if p.is_running()]
        for p in procs:
            try:
                with p.oneshot():
                    name = process_name(p.cmdline())
                    cpu, rss = p.cpu_times(), p.memory_info().rss
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                continue
            self.seen.setdefault(p.pid, p)
            if name is None:
                continue
            self.samples.setdefault(name, []).append((time.time_ns(), cpu.user + cpu.system, rss))
            self.peak[name] = max(self.peak.get(name, 0), rss, peak_rss_bytes(p.pid))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)

    def report(self, window: tuple[int, int] | None) -> dict[str, dict]:
        """Per process: CPU % of one core over ``window`` (ns; None: its whole sampled life),
        CPU seconds in all, peak RSS (MiB)."""
        out = {}
        for name, rows in self.samples.items():
            t = np.array([r[0] for r in rows], np.int64)
            cpu = np.array([r[1] for r in rows])
            lo, hi = 0, len(rows) - 1
            if window is not None:  # the samples just outside the window bracket it
                lo = max(int(np.searchsorted(t, window[0], side="right")) - 1, 0)
                hi = min(int(np.searchsorted(t, window[1], side="left")), len(rows) - 1)
            span = (t[hi] - t[lo]) / 1e9
            out[name] = {"cpu_percent": round(100.0 * (cpu[hi] - cpu[lo]) / span, 1) if span > 0 else None,
                         "cpu_s": round(float(cpu[-1]), 1), "rss_mib": round(self.peak[name] / 2**20, 1)}
        return out


def stop_process(proc: subprocess.Popen, others: list[psutil.Process] = ()) -> None:
    """SIGINT ``proc``, escalate after the graces, then end any remembered descendant left."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        for sig, grace in zip((signal.SIGTERM, signal.SIGKILL), STOP_GRACE_S):
            try:
                proc.wait(timeout=grace)
                break
            except subprocess.TimeoutExpired:
                proc.send_signal(sig)
        proc.wait()
    left = [p for p in others if p.pid != proc.pid and p.is_running()]
    for p in left:
        print(f"[bench] process {p.pid} outlived its parent: SIGTERM", file=sys.stderr)
        try:
            p.terminate()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(left, timeout=STOP_GRACE_S[1])
    for p in alive:
        p.kill()
    psutil.wait_procs(alive, timeout=STOP_GRACE_S[1])


def cdr_header_stamp_ns(data: bytes) -> int:
    """The header stamp of a serialised message that starts with std_msgs/Header (Image)."""
    sec, nsec = struct.unpack_from("<iI" if data[1] == 1 else ">iI", data, 4)
    return sec * 1_000_000_000 + nsec


def rate_hz(t: np.ndarray) -> float | None:
    """Messages per second between the first and the last of sorted arrival times (ns)."""
    return round((len(t) - 1) / ((t[-1] - t[0]) / 1e9), 2) if len(t) > 1 and t[-1] > t[0] else None


class Probe:
    """A DDS participant of its own: when each colour image and pose arrived (ns, system clock)."""

    def __init__(self, domain_id: int, params: Path):
        dds.apply_dds_environment(domain_id=domain_id)
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import Image

        topics = config_from_params_file(params, "tracking_node")[0].topics
        self.rclpy = rclpy
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("nis_slam_bench_probe")
        self.images: dict[int, int] = {}  # stamp -> first arrival
        self.poses: list[tuple[int, int, object]] = []  # (stamp, arrival, PoseStamped)
        self.lock = threading.Lock()
        color_qos, pose_qos = qos_profile(topics.color), qos_profile(topics.pose)
        color_qos.depth = pose_qos.depth = max(color_qos.depth, pose_qos.depth, 100)  # the probe itself drops nothing
        self.node.create_subscription(Image, topics.color.name, self._on_image, color_qos, raw=True)
        self.node.create_subscription(PoseStamped, topics.pose.name, self._on_pose, pose_qos)
        self.topics = (topics.color.name, topics.pose.name)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    @staticmethod
    def _arrival(info) -> int:
        return int(info.get("received_timestamp") or 0) or time.time_ns()

    def _on_image(self, data: bytes, info) -> None:
        with self.lock:
            self.images.setdefault(cdr_header_stamp_ns(data), self._arrival(info))

    def _on_pose(self, msg, info) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with self.lock:
            self.poses.append((stamp, self._arrival(info), msg))

    def _spin(self) -> None:
        while not self.stop.is_set() and self.rclpy.ok():
            self.executor.spin_once(timeout_sec=0.1)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.rclpy.try_shutdown()

    def report(self) -> dict:
        """Frames in, poses out, rates, latency per pose (ms), the streaming window (ns) and
        the received poses as a trajectory."""
        from nis_slam_ros.conversions import pose_stamped_to_matrix

        with self.lock:
            images, poses = dict(self.images), list(self.poses)
        image_t = np.array(sorted(images.values()), np.int64)
        pose_t = np.array([p[1] for p in poses], np.int64)
        lat = np.array([(t - images[s]) / 1e6 for s, t, _ in poses if s in images])
        out = {"frames_in": len(images), "poses_out": len(poses),
               "poses_without_image": int(sum(s not in images for s, _, _ in poses)),
               "frame_rate_in_hz": rate_hz(image_t), "pose_rate_hz": rate_hz(np.sort(pose_t))}
        for key, q in (("median", 50), ("p95", 95), ("max", 100)):
            out[f"latency_ms_{key}"] = round(float(np.percentile(lat, q)), 1) if len(lat) else None
        window = (int(image_t[0]), int(pose_t.max())) if len(image_t) and len(pose_t) else None
        out["first_pose_s"] = round((pose_t.min() - image_t[0]) / 1e9, 2) if window else None
        trajectory = Trajectory(np.array([s / 1e9 for s, _, _ in poses]),
                                np.stack([pose_stamped_to_matrix(m) for _, _, m in poses])) if poses else None
        return {"figures": out, "window": window, "trajectory": trajectory}


def wait_or_timeout(proc: subprocess.Popen, timeout: float, what: str) -> bool:
    try:
        proc.wait(timeout=timeout)
        return True
    except subprocess.TimeoutExpired:
        print(f"[bench] {what}: no end after {timeout:.0f} s: stopping it", file=sys.stderr)
        return False


def run_nodes(args, bag_dir: Path, params_file: Path, run: Path, duration: float) -> dict:
    """The node system on the bag, probed and sampled; its figures."""
    domain = 1 + os.getpid() % 200
    cmd, env = demo.launch_command(bag_dir, run, params_file, args.rate, domain)
    cmd += ["--timeout", f"{duration / args.rate + 120:.0f}", "--drain-timeout", f"{args.timeout:.0f}"]
    run.mkdir(parents=True, exist_ok=True)
    print(f"[bench] node system, rate {args.rate:g} (logs in {run / 'logs'}):\n  {' '.join(cmd)}", flush=True)
    probe = Probe(domain, params_file)  # matched before the nodes are up: it sees the first frame
    try:
        t0 = time.perf_counter()
        with open(run / "launch.out", "w") as out, open(run / "launch.err", "w") as err:
            proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=err)
        sampler = Sampler(proc)
        try:
            finished = wait_or_timeout(proc, args.timeout, "the node system")
        finally:
            sampler.close()
            sampler.sample()
            stop_process(proc, list(sampler.seen.values()))
    finally:
        probe.close()
    wall = time.perf_counter() - t0
    got = probe.report()
    summary_path = run / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    if not finished or proc.returncode != 0:
        raise RuntimeError(f"the node system failed (exit {proc.returncode}); see {run / 'launch.err'} "
                           f"and {run / 'logs'}")
    return {"figures": got["figures"], "processes": sampler.report(got["window"]), "wall_s": round(wall, 1),
            "online": got["trajectory"], "summary": summary, "topics": probe.topics}


def run_offline(args, scene_dir: Path, params_file: Path, out: Path) -> dict:
    """``nis-slam run`` with the nodes' SlamConfig (and segmenter) on the scene, sampled."""
    from nis_slam_ros.segmentation_node import model_files

    tracking, slam = config_from_params_file(params_file, "tracking_node")
    if config_from_params_file(params_file, "mapping_node")[1] != slam:
        raise RuntimeError(f"{params_file}: tracking and mapping nodes run different slam configs; "
                           "nis-slam run has one")
    out.mkdir(parents=True, exist_ok=True)
    config = out / "slam_config.yaml"
    save_config(slam, config)  # every field: configs/synthetic.yaml underneath changes nothing
    cmd = [str(Path(sys.executable).with_name("nis-slam")), "run", str(scene_dir), "--out", str(out / "run"),
           "--overwrite", "--config", str(config)]
    if tracking.use_segmentation:
        model, label_map = model_files(config_from_params_file(params_file, "segmentation_node")[0])
        cmd += ["--segmenter", str(model), "--semantic-eval-frames", "0"]
        cmd += ["--classes", str(label_map)] if label_map else []
    print(f"[bench] offline:\n  {' '.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    with open(out / "run.out", "w") as so, open(out / "run.err", "w") as se:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=so, stderr=se)
    sampler = Sampler(proc)
    try:
        finished = wait_or_timeout(proc, args.timeout, "nis-slam run")
    finally:
        sampler.close()
        sampler.sample()
        stop_process(proc, list(sampler.seen.values()))
    if not finished or proc.returncode != 0:
        raise RuntimeError(f"nis-slam run failed (exit {proc.returncode}); see {out / 'run.err'}")
    return {"processes": sampler.report(None), "wall_s": round(time.perf_counter() - t0, 1)}


def code_version() -> dict:
    """The checked-out commit and whether the code the runs import had uncommitted changes."""
    git = ["git", "-C", str(ROOT)]
    commit = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(git + ["status", "--porcelain", "--", "nis_slam_core", "nis_slam_ros"],
                           capture_output=True, text=True).stdout.strip()
    return {"commit": commit or None, "uncommitted_changes": bool(dirty)}


def machine(load_start: tuple[float, ...]) -> dict:
    m = results_machine()
    return {"cores": m["cores"], "cpu": m["cpu"], "cpu_id": m["cpu_id"],
            "load_avg_start": [round(v, 2) for v in load_start], "load_avg_end": m["load_average"]}


def mesh_figures(metrics: dict) -> dict | None:
    m = metrics.get("mesh")
    return None if m is None else {k: round(m[k], 2) for k in ("accuracy_cm", "completion_cm",
                                                               "completion_ratio_percent")}


def table(result: dict) -> str:
    rows = [f"{'process':18s} {'CPU % (1 core)':>14s} {'CPU s':>8s} {'peak RSS MiB':>13s}"]
    for name, p in result["processes"].items():
        cpu = "-" if p["cpu_percent"] is None else f"{p['cpu_percent']:.1f}"
        rows.append(f"{name:18s} {cpu:>14s} {p['cpu_s']:>8.1f} {p['rss_mib']:>13.1f}")
    r = result
    rows += [f"frames in {r['frames_in']} (player published {r['frames_published']}), poses out {r['poses_out']}; "
             f"frame rate in {r['frame_rate_in_hz']} Hz, poses {r['pose_rate_hz']} Hz "
             f"(bag {r['bag_duration_s']:.2f} s at rate {r['rate']:g})",
             f"latency image -> pose: median {r['latency_ms_median']} ms, p95 {r['latency_ms_p95']} ms, "
             f"max {r['latency_ms_max']} ms; first pose {r['first_pose_s']} s after the first image",
             f"per step (node's own timing): tracking {r['tracking_step_ms_mean']} ms, mapping "
             f"{r['mapping_step_ms_mean']} ms per keyframe, segmentation {r['segmentation_ms_mean']} ms",
             "ATE RMSE per slam seed: " + ", ".join(
                 f"{s['seed']}: nodes {s['ate_nodes_cm']:.2f} / offline {s['ate_offline_cm']:.2f} cm" for s in r["seeds"]),
             f"ATE RMSE mean: nodes {r['ate_nodes_cm']:.2f} cm (published poses {r['ate_nodes_online_cm']:.2f} cm), "
             f"nis-slam run {r['ate_offline_cm']:.2f} cm; ratio {r['ate_ratio']:.3f} "
             f"({'at most' if r['ate_within_10pct'] else 'MORE than'} 10 % above offline)",
             f"wall: nodes {r['wall_s_nodes']} s, offline {r['wall_s_offline']} s; "
             f"load average {r['machine']['load_avg_start']} -> {r['machine']['load_avg_end']} "
             f"on {r['machine']['cores']} cores"]
    return "\n".join(rows)


def seed_list(text: str) -> list[int]:
    """--slam-seeds: distinct integers, comma-separated."""
    try:
        seeds = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of integers: {text!r}") from None
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"repeated seeds: {text!r}")
    return seeds


def seeded_params(params_file: Path, run_dir: Path, seed: int) -> Path:
    """run_dir/params.yaml: ``params_file`` with ``slam.seed`` = seed for every node."""
    data = yaml.safe_load(params_file.read_text())
    data.setdefault("/**", {}).setdefault("ros__parameters", {}).setdefault("slam", {})
    for section in data.values():  # node sections may override the common slam.* keys
        slam = (section or {}).get("ros__parameters", {}).get("slam")
        if isinstance(slam, dict):
            slam["seed"] = seed
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "params.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def on_sigterm(signum, frame) -> None:
    raise KeyboardInterrupt


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/bench_nodes")
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    parser.add_argument("--rate", type=float, default=1.0, help="bag playback speed factor (default 1)")
    parser.add_argument("--params", default=str(ROOT / "launch_scripts" / "demo_params.yaml"),
                        help="ROS 2 params file (default: the demo's launch_scripts/demo_params.yaml)")
    parser.add_argument("--slam-seeds", type=seed_list, default=[0, 1, 2],
                        help="comma-separated slam.seed values, one nodes + offline pair each (default 0,1,2)")
    parser.add_argument("--depth-encoding", choices=("32FC1", "16UC1"), default="32FC1",
                        help="depth in the bag: 32FC1 (default) carries the scene's depth as nis-slam run reads "
                             "it; 16UC1 rounds it to millimetres, as most drivers send it")
    parser.add_argument("--no-segmentation", action="store_true", help="no segmentation node, no segmenter offline")
    parser.add_argument("--timeout", type=float, default=1800.0,
                        help="seconds each of the two runs may take before it is stopped (default 1800)")
    args = parser.parse_args()
    if args.frames < 3 or args.width < 16 or args.height < 16:
        parser.error("need --frames >= 3 and an image of at least 16x16")
    if not args.rate > 0 or not args.timeout > 0:
        parser.error("--rate and --timeout must be > 0")
    if not Path(args.params).is_file():
        parser.error(f"params file not found: {args.params}")
    signal.signal(signal.SIGTERM, on_sigterm)
    load_start, code = os.getloadavg(), code_version()
    t0 = time.perf_counter()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    scene_dir = demo.scene(out, args)
    bag_dir = demo.bag(out, scene_dir, args.depth_encoding)
    base_params = demo.params(out, args, scene_dir)
    duration = bag_info(bag_dir)["duration_s"]
    seq = open_sequence(scene_dir)
    gt = Trajectory(np.asarray(seq.timestamps, np.float64), np.stack(seq.poses_gt))
    runs = []
    for seed in args.slam_seeds:
        run_dir = out / f"seed{seed}"
        params_file = seeded_params(base_params, run_dir, seed)
        try:
            nodes = run_nodes(args, bag_dir, params_file, run_dir / "nodes", duration)
            offline = run_offline(args, scene_dir, params_file, run_dir / "offline")
        except RuntimeError as exc:
            print(f"[bench] {exc}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            print("[bench] interrupted; every process stopped", file=sys.stderr)
            return 130
        m_nodes = demo.evaluate(run_dir / "nodes", scene_dir)
        m_off = demo.evaluate(run_dir / "offline" / "run", scene_dir)
        online = evaluate_ate(nodes["online"], gt).as_report()["ate_rmse_cm"] if nodes["online"] is not None else None
        runs.append({"seed": seed, "nodes": nodes, "offline": offline, "m_nodes": m_nodes, "m_off": m_off,
                     "ate_nodes_cm": round(m_nodes["ate"]["ate_rmse_cm"], 3),
                     "ate_nodes_online_cm": None if online is None else round(online, 3),
                     "ate_offline_cm": round(m_off["ate"]["ate_rmse_cm"], 3)})
        print(f"[bench] seed {seed}: ATE nodes {runs[-1]['ate_nodes_cm']:.3f} cm, "
              f"offline {runs[-1]['ate_offline_cm']:.3f} cm", flush=True)
    first = runs[0]
    nodes, offline, m_nodes = first["nodes"], first["offline"], first["m_nodes"]

    def mean(key: str) -> float | None:
        values = [r[key] for r in runs]
        return None if None in values else round(float(np.mean(values)), 3)

    ate_n, ate_o = mean("ate_nodes_cm"), mean("ate_offline_cm")
    ratio = ate_n / ate_o if ate_o > 0 else float("inf")
    summary = nodes["summary"]
    played = (summary.get("played") or {}).get("published", {})
    steps = {f"{name}_ms_mean": (summary.get(node) or {}).get(key, {}).get("mean_ms")
             for name, node, key in (("tracking_step", "tracking_node", "tracking_step"),
                                     ("mapping_step", "mapping_node", "mapping_step"),
                                     ("segmentation", "segmentation_node", "latency"))}
    result = {**nodes["figures"], "frames": len(seq), "frames_published": played.get(nodes["topics"][0]),
              "poses_saved": m_nodes["poses"], **steps, "rate": args.rate, "bag_duration_s": round(duration, 3),
              "processes": nodes["processes"] | offline["processes"],
              "seeds": [{k: r[k] for k in ("seed", "ate_nodes_cm", "ate_nodes_online_cm", "ate_offline_cm")}
                        for r in runs],
              "ate_nodes_cm": ate_n, "ate_nodes_online_cm": mean("ate_nodes_online_cm"),
              "ate_offline_cm": ate_o, "ate_ratio": round(ratio, 3),
              "ate_within_10pct": bool(ratio <= 1.10),
              "mesh_nodes": mesh_figures(m_nodes), "mesh_offline": mesh_figures(first["m_off"]),
              "drops": {n: (summary.get(n) or {}).get("drops") for n in NODES},
              "size": f"{args.width}x{args.height}", "params": args.params, "depth_encoding": args.depth_encoding,
              "wall_s_nodes": nodes["wall_s"], "wall_s_offline": offline["wall_s"],
              "wall_s": round(time.perf_counter() - t0, 1), "machine": machine(load_start),
              "code": code, "out": str(out)}
    (out / "result.json").write_text(json.dumps(result, indent=2))
    print(table(result))
    print(json.dumps(result), flush=True)
    demo_params = Path(args.params).resolve() == (ROOT / "launch_scripts" / "demo_params.yaml").resolve()
    record_result("nodes", result, parser, args,
                  lab=(["demo params (CPU-light mapping, deep queues)"] if demo_params else []) + small_image(args.width, args.height))
    return 0


if __name__ == "__main__":
    sys.exit(main())
