"""``nis-slam-launch``: run the whole node system on a bag and collect its results.

    nis-slam-launch --bag BAG --out DIR [--params FILE] [--rate R] [--domain-id N]
                    [--resume] [--timeout S] [--drain-timeout S]

Starts segmentation_node (when the tracking node's ``use_segmentation`` is on),
tracking_node and mapping_node as separate processes (``python -m nis_slam_ros.<node>``,
environment :func:`nis_slam_ros.dds.dds_environ`, logs in ``DIR/logs/``), waits until each
publishes its status, plays the bag's camera topics (``nis-slam-bag play``, waiting for the
subscribers), waits for the nodes to work off their queues, then calls the save services so
``DIR`` receives ``trajectory.txt`` (TUM), ``keyframes.txt``, ``mesh.ply``,
``semantic_mesh.ply`` and ``map.npz``, and stops every process (SIGINT, then SIGTERM and
SIGKILL after deadlines). Prints one JSON summary line on stdout (also ``DIR/summary.json``).
Should the launcher itself be killed (even SIGKILL), its children get SIGTERM from the kernel
(:func:`nis_slam_ros.node_runtime.exit_with_parent`) and stop too.

The params file is a standard ROS 2 params file (``launch_scripts/params.yaml``); the
launcher adds one of its own after it (``DIR/launch_overrides.yaml``) that points the mapping
node's checkpoints to ``DIR/checkpoints`` unless the file sets ``checkpoint_dir`` (without
``--resume`` that folder is emptied first). Exit status: 0 when everything worked, 1 when a
node failed or a result could not be saved, 2 for bad arguments, 130 when interrupted.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from nis_slam_core.config import ConfigError

from . import dds
from .node_config import (
    NODE_CONFIGS,
    SegmentationNodeConfig,
    TrackingNodeConfig,
    load_node_config,
    read_params_file,
    write_params_file,
)
from .node_runtime import PARENT_PID_ENV

log = logging.getLogger("nis_slam_launch")

REPO = Path(__file__).resolve().parents[1]
SIGINT_GRACE_S = 20.0  # a mapping step in progress finishes first
SIGTERM_GRACE_S = 5.0


def default_params() -> Path:
    """launch_scripts/params.yaml of the source checkout, else the installed package's copy."""
    path = REPO / "launch_scripts" / "params.yaml"
    if path.is_file():
        return path
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("nis_slam_ros")) / "launch" / "params.yaml"
    except (ImportError, LookupError):
        return path
@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path
    expected_exit: bool = False  # the player ends by itself


@dataclass
class Monitor:
    """Latest status JSON per node, with the (monotonic) time it arrived."""

    status: dict[str, tuple[float, dict]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def put(self, data: dict) -> None:
        with self.lock:
            self.status[str(data.get("node"))] = (time.monotonic(), data)

    def latest(self, node: str, since: float = -1.0) -> dict | None:
        """The node's newest status if it arrived after ``since``."""
        with self.lock:
            got = self.status.get(node)
        return got[1] if got is not None and got[0] > since else None


class Launcher:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.out = Path(args.out).resolve()
        self.logs = self.out / "logs"
        self.children: list[Child] = []
        self.stop = threading.Event()
        self.monitor = Monitor()
        self.env = dds.dds_environ(domain_id=args.domain_id)
        self.env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), self.env.get("PYTHONPATH", "")) if p)
        self.env["PYTHONUNBUFFERED"] = "1"
        self.env[PARENT_PID_ENV] = str(os.getpid())  # children stop if this process dies (even SIGKILL)
        self.rclpy = None
        self.node = None

    # ------------------------------------------------------------------ set-up
    def prepare(self) -> list[Path]:
        """Validate the params for every node, write the overrides; the params files to pass."""
        params = Path(self.args.params).resolve()
        configs = {name: load_node_config(cls, read_params_file(params, name))
                   for name, cls in NODE_CONFIGS.items()}
        self.tracking_cfg: TrackingNodeConfig = configs["tracking_node"][0]
        self.use_segmentation = self.tracking_cfg.use_segmentation
        self.live = configs["tracking_node"][1].schedule == "live"
        mapping_values = read_params_file(params, "mapping_node")
        overrides: dict[str, dict] = {}
        if "checkpoint_dir" not in mapping_values:
            ckpt = self.out / "checkpoints"
            if ckpt.exists() and not self.args.resume:
                shutil.rmtree(ckpt)
            overrides["mapping_node"] = {"checkpoint_dir": str(ckpt)}
        if self.use_segmentation:
            from .segmentation_node import model_files

            seg_cfg: SegmentationNodeConfig = configs["segmentation_node"][0]
            model, _ = model_files(seg_cfg)
            if not model.is_file():
                raise ConfigError(f"segmentation model {model} not found: set segmentation_node's 'model' or "
                                  "tracking_node's 'use_segmentation: false'")
        self.logs.mkdir(parents=True, exist_ok=True)
        files = [params]
        if overrides:
            path = self.out / "launch_overrides.yaml"
            write_params_file(path, overrides)
            files.append(path)
        return files

    def start_ros(self) -> None:
        dds.apply_dds_environment(domain_id=self.args.domain_id)
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import String

        from .node_config import qos_profile

        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        self.rclpy = rclpy
        self.node = rclpy.create_node("nis_slam_launch")
        topic = self.tracking_cfg.topics.status

        def on_status(msg: String) -> None:
            try:
                data = json.loads(msg.data)
            except ValueError:
                return
            if isinstance(data, dict):
                self.monitor.put(data)

        self.node.create_subscription(String, topic.name, on_status, qos_profile(topic))
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.spinner = threading.Thread(target=self._spin, daemon=True)
        self.spinner.start()

    def _spin(self) -> None:
        while self.rclpy.ok() and not self.stop.is_set():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except Exception:  # noqa: BLE001 - shutting down
                return

    def spawn(self, name: str, cmd: list[str], expected_exit: bool = False) -> Child:
        path = self.logs / f"{name}.log"
        f = path.open("w")
        proc = subprocess.Popen(cmd, cwd=REPO, env=self.env, stdin=subprocess.DEVNULL, stdout=f,
                                stderr=subprocess.STDOUT, start_new_session=True)
        f.close()
        child = Child(name, proc, path, expected_exit)
        self.children.append(child)
        log.info("started %s (pid %d), log %s", name, proc.pid, path)
        return child

    def start_nodes(self, params: list[Path]) -> list[str]:
        names = (["segmentation_node"] if self.use_segmentation else []) + ["tracking_node", "mapping_node"]
        ros_args = ["--ros-args"] + [a for p in params for a in ("--params-file", str(p))]
        for name in names:
            self.spawn(name, [sys.executable, "-m", f"nis_slam_ros.{name}", *ros_args])
        return names

    # ------------------------------------------------------------------ waiting
    def failed_nodes(self) -> list[str]:
        return [f"{c.name} (exit {c.proc.returncode})" for c in self.children
                if not c.expected_exit and c.proc.poll() is not None]

    def wait_until(self, what: str, done, timeout: float) -> bool:
        """Poll ``done()`` until true; False on timeout, a failed node or a stop request."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.stop.is_set():
                raise KeyboardInterrupt
            failed = self.failed_nodes()
            if failed:
                log.error("%s: node(s) exited early: %s", what, ", ".join(failed))
                return False
            if done():
                return True
            time.sleep(0.2)
        log.error("%s: not done after %.0f s", what, timeout)
        return False

    def drained(self, since: float) -> bool:
        """Every node idle in a status sent after ``since``, the mapping node has handled the
        tracking node's last keyframe, and (exact schedule) the tracking node applied the
        newest poses. On the live schedule the mapping node's bundle adjustment may still run:
        its save_map service finishes it."""
        trk, mp = self.monitor.latest("tracking_node", since), self.monitor.latest("mapping_node", since)
        seg = self.monitor.latest("segmentation_node", since) if self.use_segmentation else {"idle": True}
        if not (trk and mp and seg):
            return False
        caught_up = self.live or trk.get("keyframe_poses_version", -1) >= mp.get("map_version", -1)
        return bool(seg.get("idle") and trk.get("idle") and mp.get("idle")
                    and mp.get("last_index", -1) >= trk.get("last_keyframe_index", -1) and caught_up)

    def wait_drained(self) -> bool:
        """Two successive drained observations, each on statuses newer than the previous one."""
        period = self.tracking_cfg.status_period
        since = time.monotonic() + period  # statuses sent after the playback ended
        for _ in range(2):
            if not self.wait_until("draining", lambda: self.drained(since), self.args.drain_timeout):
                return False
            since = time.monotonic() + 0.1
        return True

    def call(self, service: str, srv_type, request, timeout: float):
        client = self.node.create_client(srv_type, service)
        try:
            if not client.wait_for_service(timeout_sec=min(timeout, 30.0)):
                return None, f"service {service} not available"
            future = client.call_async(request)
            deadline = time.monotonic() + timeout
            while not future.done() and time.monotonic() < deadline:
                time.sleep(0.05)
            if not future.done():
                return None, f"service {service}: no answer within {timeout:.0f} s"
            result = future.result()
            return result, result.message
        finally:
            self.node.destroy_client(client)

    # ------------------------------------------------------------------ shutdown
    def shutdown_children(self) -> dict[str, int | None]:
        alive = [c for c in self.children if c.proc.poll() is None]
        for c in alive:
            c.proc.send_signal(signal.SIGINT)
        for sig, grace in ((signal.SIGTERM, SIGINT_GRACE_S), (signal.SIGKILL, SIGTERM_GRACE_S)):
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(c.proc.poll() is None for c in alive):
                time.sleep(0.1)
            for c in alive:
                if c.proc.poll() is None:
                    log.warning("%s did not stop: sending %s", c.name, sig.name)
                    c.proc.send_signal(sig)
        for c in alive:
            try:
                c.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                log.error("%s (pid %d) is still running", c.name, c.proc.pid)
        return {c.name: c.proc.returncode for c in self.children}

    def close_ros(self) -> None:
        self.stop.set()
        if self.node is not None and self.rclpy.ok():
            self.spinner.join(2.0)
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
            self.rclpy.try_shutdown()

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        from nis_slam_msgs.srv import SaveMap

        summary: dict = {"out": str(self.out)}
        ok = True
        t0 = time.monotonic()
        try:
            params = self.prepare()
            self.start_ros()
            names = self.start_nodes(params)
            if not self.wait_until("start-up", lambda: all((self.monitor.latest(n) or {}).get("connected")
                                                           for n in names), self.args.startup_timeout):
                return self._finish(summary, False)
            log.info("all nodes up after %.1f s; playing %s at rate %g", time.monotonic() - t0, self.args.bag,
                     self.args.rate)
            t = self.tracking_cfg.topics
            player = self.spawn("player", [sys.executable, "-m", "nis_slam_ros.bag_cli", "play", str(self.args.bag),
                                           "--rate", str(self.args.rate), "--topics", t.color.name, t.depth.name,
                                           t.camera_info.name, "--wait-for-subscribers", "1", "--wait-timeout", "60",
                                           "--delay", str(self.args.player_delay)],
                                expected_exit=True)
            played = self.wait_until("playback", lambda: player.proc.poll() is not None,
                                     self.args.timeout or float("inf"))
            if not played or player.proc.returncode != 0:
                log.error("playback failed (exit %s); see %s", player.proc.returncode, player.log_path)
                return self._finish(summary, False)
            summary["played"] = _last_json(player.log_path)
            log.info("bag played; waiting for the nodes to finish their queues")
            if not self.wait_drained():
                if self.failed_nodes():
                    return self._finish(summary, False)
                log.warning("saving what there is")
            for service, what in ((self.tracking_cfg.services.save_trajectory, "trajectory"),
                                  (self.tracking_cfg.services.save_map, "map")):
                result, message = self.call(service, SaveMap, SaveMap.Request(path=str(self.out)),
                                            self.args.save_timeout)
                saved = result is not None and result.success
                ok &= saved
                (log.info if saved else log.error)("save %s: %s", what, message)
                summary[f"save_{what}"] = message
        except KeyboardInterrupt:
            log.warning("interrupted: stopping the nodes")
            summary["interrupted"] = True
            self._finish(summary, False)
            return 130
        except (ConfigError, OSError) as exc:
            log.error("%s", exc)
            self._finish(summary, False)
            return 2
        return self._finish(summary, ok)

    def _finish(self, summary: dict, ok: bool) -> int:
        for name in NODE_CONFIGS:
            status = self.monitor.latest(name)
            if status:
                summary[name] = status
        exits = self.shutdown_children()
        self.close_ros()
        summary["exit_codes"] = exits
        failed = [n for n, code in exits.items() if code != 0]
        summary["ok"] = ok and not failed
        if failed:
            log.error("node(s) failed: %s (logs in %s)", failed, self.logs)
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2))
        print(json.dumps(summary), flush=True)
        return 0 if summary["ok"] else 1


def _last_json(path: Path) -> dict | None:
    for line in reversed(path.read_text().splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                return None
    return None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nis-slam-launch", description=__doc__.splitlines()[0])
    p.add_argument("--bag", required=True, help="rosbag2 folder with the camera topics")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--params", default=str(default_params()),
                   help="ROS 2 params file (default: launch_scripts/params.yaml)")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the environment's)")
    p.add_argument("--resume", action="store_true", help="keep DIR/checkpoints: the mapping node resumes from it")
    p.add_argument("--player-delay", type=float, default=2.0,
                   help="seconds between the player seeing its first subscribers and the first frame: the "
                        "other subscribers (segmentation node) match meanwhile (default 2)")
    p.add_argument("--startup-timeout", type=float, default=120.0, help="seconds for the nodes to come up")
    p.add_argument("--timeout", type=float, default=0.0, help="seconds for the playback (0: no limit)")
    p.add_argument("--drain-timeout", type=float, default=600.0,
                   help="seconds for the nodes to work off their queues after the bag ended")
    p.add_argument("--save-timeout", type=float, default=300.0, help="seconds for each save service")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s",
                        stream=sys.stderr)
    if not Path(args.bag).is_dir():
        log.error("bag folder not found: %s", args.bag)
        return 2
    if not args.rate > 0:
        log.error("--rate must be > 0")
        return 2
    launcher = Launcher(args)

    def on_signal(signum, frame) -> None:
        threading.Thread(target=launcher.stop.set, daemon=True).start()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return launcher.run()


if __name__ == "__main__":
    sys.exit(main())
