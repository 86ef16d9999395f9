"""Fault drill of the node system: the mapping node and the tracking node SIGKILLed once each
mid-run under ``nis-slam-launch``, next to an undisturbed run on the same bag.

    .venv/bin/python benchmarks/bench_fault_drill.py [--frames 300] [--width 80 --height 60]
                                                     [--rate 0.25] [--out out/bench_fault_drill]

Scene, bag and anchored params as ``make demo`` makes them (``scripts/demo.py``, no
segmentation node). Run 1 is undisturbed. In run 2 the mapping node is killed once a third of
the frames are mapped and the tracking node once two thirds are (progress from the mapping
node's checkpoint log lines, "K keyframes", times ``mapping.keyframe_every``: on a loaded
machine the system runs far behind the bag), or at that fraction of the playback time if that
comes first (so the tracking node dies while frames still arrive); the launcher
restarts both (the mapping node resuming from its checkpoint, the tracking node re-joining
the map, the bag replayed from its last pose). Reported per run: exit code, restarts, poses in
``trajectory.txt`` / frames (coverage), ATE, mesh accuracy / completion (``demo.evaluate``);
for the drill whether ``trajectory.txt`` holds every frame once, in order (every frame after
the restart got a pose), and whether its mesh accuracy and completion are
within 10 % of the undisturbed run's. Prints a table, then one JSON line, also appended to
``results/fault_drill.jsonl``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from results_file import record_result, small_image  # noqa: E402
_spec = importlib.util.spec_from_file_location("demo", ROOT / "scripts" / "demo.py")
demo = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(demo)

CHECKPOINT = re.compile(r"checkpoint: map v\d+, (\d+) keyframes")


def node_pid(launcher: subprocess.Popen, name: str) -> int | None:
    for child in psutil.Process(launcher.pid).children():
        try:
            if f"nis_slam_ros.{name}" in child.cmdline():
                return child.pid
        except psutil.Error:
            continue
    return None


def keyframes_mapped(log: Path) -> int:
    """The most keyframes a checkpoint line of the mapping node's log names (0: none yet)."""
    if not log.is_file():
        return 0
    return max((int(k) for k in CHECKPOINT.findall(log.read_text())), default=0)


def run_system(args, bag_dir: Path, params: Path, run: Path, domain: int,
               kills: list[tuple[float, int, str]]) -> dict:
    """nis-slam-launch on the bag; ``kills``: (fraction, keyframes, node): the node is SIGKILLed
    once that many keyframes are mapped or that fraction of the playback time has passed,
    whichever comes first (a slow machine maps far behind the bag; a fast one maps the last
    keyframes after the bag has ended)."""
    cmd, env = demo.launch_command(bag_dir, run, params, args.rate, domain)
    log = run.parent / f"{run.name}.launch.err"
    run.parent.mkdir(parents=True, exist_ok=True)
    playback = args.frames / 30.0 / args.rate
    mapping_log = run / "logs" / "mapping_node.log"
    t0 = time.monotonic()
    with open(log, "w") as err:
        proc = subprocess.Popen(cmd + ["--drain-timeout", "600"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                stderr=err, text=True)
    killed = []
    try:
        while "started player" not in log.read_text():
            if proc.poll() is not None:
                raise RuntimeError(f"the launcher exited {proc.returncode} before playing; see {log}")
            time.sleep(0.2)
        started = time.monotonic()
        for fraction, keyframes, name in kills:
            while keyframes_mapped(mapping_log) < keyframes and time.monotonic() - started < fraction * playback:
                if proc.poll() is not None:
                    raise RuntimeError(f"the launcher exited {proc.returncode} before {name} was killed; see {log}")
                time.sleep(0.2)
            pid = node_pid(proc, name)
            if pid is None:
                raise RuntimeError(f"{name} is not running at {keyframes} keyframes; see {log}")
            os.kill(pid, signal.SIGKILL)
            mapped = keyframes_mapped(mapping_log)
            killed.append({"node": name, "keyframes": mapped, "at_s": round(time.monotonic() - started, 1)})
            print(f"[drill] killed {name} at {mapped} keyframes, {killed[-1]['at_s']} s after the player "
                  "started", flush=True)
        stdout, _ = proc.communicate(timeout=playback + 1200)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=60)
    summary = json.loads(stdout.strip().splitlines()[-1])
    metrics = demo.evaluate(run, Path(args.out).resolve() / "scene")
    return {"exit": proc.returncode, "wall_s": round(time.monotonic() - t0, 1), "killed": killed,
            "restarts": summary.get("restarts"), "faults": summary.get("faults"),
            "trajectory_sources": summary.get("trajectory_sources"), "tracking_health": summary.get("tracking_health"),
            "poses": metrics["poses"], "frames": metrics["frames"], "ate_rmse_cm": metrics["ate"]["ate_rmse_cm"],
            "mesh": {k: metrics["mesh"][k] for k in ("accuracy_cm", "completion_cm", "completion_ratio_percent")}
            if "mesh" in metrics else None}


def every_frame_posed(run: Path, stamps: np.ndarray) -> bool:
    """trajectory.txt holds every frame of the sequence once, in order. The launcher writes the
    dead tracking node's published poses, then the restarted node's own (``trajectory_sources``),
    so this says no frame after the restart lacks a pose, also when the node was killed after
    the last frame had its pose (no own poses then)."""
    from nis_slam_core.eval.ate import read_tum_trajectory

    traj = np.round(read_tum_trajectory(run / "trajectory.txt").timestamps, 6)
    return bool(np.array_equal(traj, np.round(stamps, 6)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/bench_fault_drill")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--width", type=int, default=80)
    parser.add_argument("--height", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rate", type=float, default=0.25)
    parser.add_argument("--params", default=str(ROOT / "launch_scripts" / "demo_params.yaml"))
    args = parser.parse_args()
    args.no_segmentation = True
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    scene_dir = demo.scene(out, args)
    bag_dir = demo.bag(out, scene_dir, depth_encoding="32FC1")
    params = demo.params(out, args, scene_dir)
    domain = 1 + os.getpid() % 200
    plain = run_system(args, bag_dir, params, out / "undisturbed", domain, [])
    from nis_slam_ros.node_config import config_from_params_file

    every = config_from_params_file(params, "mapping_node")[1].mapping.keyframe_every
    third = max(1, args.frames // every // 3)
    drill = run_system(args, bag_dir, params, out / "drill", domain, [(1 / 3, third, "mapping_node"),
                                                                      (2 / 3, 2 * third, "tracking_node")])
    from nis_slam_core.datasets import open_sequence

    stamps = np.asarray(open_sequence(scene_dir).timestamps)
    drill["every_frame_after_restart_posed"] = every_frame_posed(out / "drill", stamps)
    drill["tracking_killed_after_last_pose"] = (drill["trajectory_sources"] or {}).get("tracking_node", 0) == 0
    within = None
    if plain["mesh"] and drill["mesh"]:
        within = all(drill["mesh"][k] <= 1.1 * plain["mesh"][k] for k in ("accuracy_cm", "completion_cm"))
    result = {"frames": args.frames, "size": f"{args.width}x{args.height}", "rate": args.rate,
              "undisturbed": plain, "drill": drill, "mesh_within_10pct": within,
              "load_avg_start": [round(v, 2) for v in load], "load_avg_end": [round(v, 2) for v in os.getloadavg()],
              "cpus": os.cpu_count()}
    for name, r in (("undisturbed", plain), ("drill", drill)):
        m = r["mesh"] or {}
        print(f"{name:12s} exit {r['exit']} restarts {r['restarts']} poses {r['poses']}/{r['frames']} "
              f"ATE {r['ate_rmse_cm']:.2f} cm accuracy {m.get('accuracy_cm', float('nan')):.2f} cm "
              f"completion {m.get('completion_cm', float('nan')):.2f} cm wall {r['wall_s']} s")
    parsed = argparse.Namespace(**{k: v for k, v in vars(args).items() if k != "no_segmentation"})
    record_result("fault_drill", result, parser, parsed,
                  lab=["demo params (launch_scripts/demo_params.yaml)", *small_image(args.width, args.height)])
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
