"""``nis-slam-launch``: run the whole node system on a bag and collect its results.

    nis-slam-launch --bag BAG --out DIR [--params FILE] [--rate R]
                    [--domain-id N | --shared-domain] [--max-restarts K]
                    [--resume] [--timeout S] [--drain-timeout S] [--viewer [--viewer-port P]]

Starts segmentation_node (when the tracking node's ``use_segmentation`` is on),
tracking_node and mapping_node as separate processes (``python -m nis_slam_ros.<node>``,
environment :func:`nis_slam_ros.dds.dds_environ`, logs in ``DIR/logs/``), waits until each
publishes its status, plays the bag's camera topics (``nis-slam-bag play``, waiting for the
subscribers), waits for the nodes to work off their queues, then calls the save services so
``DIR`` receives ``trajectory.txt`` (TUM), ``keyframes.txt``, ``mesh.ply``,
``semantic_mesh.ply`` and ``map.npz``, and stops every process (SIGINT, then SIGTERM and
SIGKILL after deadlines). Prints one JSON summary line on stdout (also ``DIR/summary.json``).
Should the launcher itself be killed (even SIGKILL), its children get SIGTERM from the kernel
(:func:`nis_slam_ros.node_runtime.exit_with_parent`) and stop too. ``--viewer`` also runs
``nis-slam-view`` (:mod:`nis_slam_ros.viewer`) for the run; its URL is logged and in the summary.

Faults. The launcher supervises the nodes: one that dies after start-up is started again (at
most ``--max-restarts`` times each): the mapping node resumes from its last checkpoint, the
tracking node re-joins the mapping node's map and, once it is up, the bag is played again from
the frame after the last pose published (the frames the dead node had queued and those sent
while none ran would be lost otherwise); ``trajectory.txt`` then holds the dead process's
published poses followed by the new one's. On SIGINT / SIGTERM, or when a node cannot be
restarted, the living nodes' results are saved into ``DIR`` before everything stops (a second
signal skips the saves still pending). ``summary.json`` says what happened: ``faults`` (which
node exited how, when), ``restarts``, ``replays``, ``interrupted``, the save messages, and
``tracking_health`` (poses, lost frames, camera messages whose stamps went backwards, the
number of publishers seen on the colour topic: a second one means two streams are mixed).

Domain. Unless ``--domain-id N`` or ``--shared-domain`` (the environment's ROS_DOMAIN_ID) is
given, the system runs on a private ROS domain: one no other nis-slam-launch on this machine
holds (a lock file under the temporary folder), never the environment's, so a player or a
second system elsewhere cannot mix its messages into this run.

The params file is a standard ROS 2 params file (``launch_scripts/params.yaml``); the
launcher adds one of its own after it (``DIR/launch_overrides.yaml``) that points the mapping
node's checkpoints to ``DIR/checkpoints`` unless the file sets ``checkpoint_dir`` (without
``--resume`` that folder is emptied first) and both nodes' ``output_root`` (where their save
services may write) to ``DIR`` unless the file sets it. Exit status: 0 when everything
worked; 3 when it did after a node had to be restarted (the results are complete from the
restart on); 1 when a node failed for good, a result could not be saved or tracking was
unhealthy; 2 for bad arguments; 130 when interrupted (what the living nodes held is saved).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from nis_slam_core.config import ConfigError
from nis_slam_core.fileio import atomic_write_text

from . import dds
from .node_config import (
    NODE_CONFIGS,
    SegmentationNodeConfig,
    TrackingNodeConfig,
    load_node_config,
    read_params_file,
    write_params_file,
)
from .node_runtime import EXIT_STOPPED_LATE, PARENT_PID_ENV, SHUTDOWN_DEADLINE_S

log = logging.getLogger("nis_slam_launch")

REPO = Path(__file__).resolve().parents[1]
SIGINT_GRACE_S = SHUTDOWN_DEADLINE_S + 5.0  # a node bounds its own shutdown by SHUTDOWN_DEADLINE_S
SIGTERM_GRACE_S = 5.0
JOIN_POSE = "join_pose:="  # the tracking node parameter a restart sets (ROS argument -p)
VIEWER = "viewer"  # the --viewer process's name (logs/viewer.log, summary exit_codes)
LOST_FRACTION_UNHEALTHY = 0.05  # tracking is unhealthy when more of its frames were lost
POSED_FRACTION_HEALTHY = 0.5  # ... or when fewer of the camera frames got a pose
EXIT_RECOVERED = 3


def domain_id_arg(text: str) -> int:
    """argparse type: a ROS domain id 0..dds.MAX_DOMAIN_ID."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 0 <= value <= dds.MAX_DOMAIN_ID:
        raise argparse.ArgumentTypeError(f"ROS domain ids are 0..{dds.MAX_DOMAIN_ID}, got {value}")
    return value


def reserve_private_domain(avoid: int | None, lock_dir: Path | None = None) -> tuple[int, IO]:
    """A ROS domain id no other nis-slam-launch of this machine holds and not ``avoid`` (the
    environment's): (id, the open lock file, held until it is closed or the process ends).
    Raises OSError when every id is taken."""
    folder = lock_dir or Path(tempfile.gettempdir()) / "nis_slam_domains"
    folder.mkdir(parents=True, exist_ok=True)
    first = os.getpid() % dds.MAX_DOMAIN_ID
    for k in range(dds.MAX_DOMAIN_ID):
        domain = 1 + (first + k) % dds.MAX_DOMAIN_ID
        if domain == avoid:
            continue
        fh = open(folder / f"{domain}.lock", "a")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.close()
            continue
        return domain, fh
    raise OSError(f"no free ROS domain id: all are held by other launchers ({folder})")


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
    cmd: list[str]
    expected_exit: bool = False  # the player ends by itself


@dataclass
class Monitor:
    """Latest status JSON per node, with the (monotonic) time it arrived."""

    status: dict[str, tuple[float, dict]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def put(self, data: dict) -> None:
        with self.lock:
            self.status[str(data.get("node"))] = (time.monotonic(), data)

    def forget(self, node: str) -> None:
        """Drop the node's status (its process died: a new one will report)."""
        with self.lock:
            self.status.pop(node, None)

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
        self.stop = threading.Event()  # SIGINT / SIGTERM: save, then stop
        self.closing = threading.Event()  # the ROS side shuts down: the spinner ends
        self.abort = threading.Event()  # a second signal: skip the saves still pending
        self.monitor = Monitor()
        self.domain_lock: IO | None = None
        env_domain = os.environ.get("ROS_DOMAIN_ID", "0")
        env_domain = int(env_domain) if env_domain.isdigit() else 0
        if args.shared_domain:
            args.domain_id = env_domain
        elif args.domain_id is None:
            args.domain_id, self.domain_lock = reserve_private_domain(env_domain)
        self.started_up = False
        self.restarts: dict[str, int] = {}
        self.faults: list[dict] = []
        self.retired: dict[str, list[dict]] = {}  # last statuses of node processes that died
        self.mapping_restarted = False
        self.max_publishers = 0
        self.published_poses: dict[int, np.ndarray] = {}  # stamp ns -> camera-to-world, as published
        self.player: Child | None = None
        self.player_cmd: list[str] = []
        self.replay_pending = False  # a tracking node restarted: play the bag again from its last pose
        self.replays: list[dict] = []
        self.bag_start_ns = 0
        self.poses_lock = threading.Lock()
        self.t0 = time.monotonic()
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
        from .bag import bag_info

        try:
            self.bag_start_ns = bag_info(self.args.bag)["start_ns"]
        except Exception as exc:  # noqa: BLE001 - rosbags raises its own error types
            raise ConfigError(f"{self.args.bag}: not a readable bag ({type(exc).__name__}: {exc})") from None
        self.use_segmentation = self.tracking_cfg.use_segmentation
        self.live = configs["tracking_node"][1].schedule == "live"
        mapping_values = read_params_file(params, "mapping_node")
        overrides: dict[str, dict] = {}
        if "checkpoint_dir" not in mapping_values:
            ckpt = self.out / "checkpoints"
            if ckpt.exists() and not self.args.resume:
                shutil.rmtree(ckpt)
            overrides["mapping_node"] = {"checkpoint_dir": str(ckpt)}
        for name in ("tracking_node", "mapping_node"):
            if not read_params_file(params, name).get("output_root"):  # "" (the shipped default): OUT
                overrides.setdefault(name, {})["output_root"] = str(self.out)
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
        from geometry_msgs.msg import PoseStamped

        from .conversions import pose_stamped_to_matrix, stamp_to_ns

        def on_pose(msg: PoseStamped) -> None:
            with self.poses_lock:
                self.published_poses[stamp_to_ns(msg.header.stamp)] = pose_stamped_to_matrix(msg)

        pose_topic = self.tracking_cfg.topics.pose
        self.node.create_subscription(PoseStamped, pose_topic.name, on_pose, qos_profile(pose_topic))
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.spinner = threading.Thread(target=self._spin, daemon=True)
        self.spinner.start()

    def _spin(self) -> None:
        while self.rclpy.ok() and not self.closing.is_set():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except Exception:  # noqa: BLE001 - shutting down
                return

    def spawn(self, name: str, cmd: list[str], expected_exit: bool = False, append: bool = False) -> Child:
        path = self.logs / f"{name}.log"
        f = path.open("a" if append else "w")
        proc = subprocess.Popen(cmd, cwd=REPO, env=self.env, stdin=subprocess.DEVNULL, stdout=f,
                                stderr=subprocess.STDOUT, start_new_session=True)
        f.close()
        child = Child(name, proc, path, cmd, expected_exit)
        self.children.append(child)
        log.info("started %s (pid %d), log %s", name, proc.pid, path)
        return child

    def start_nodes(self, params: list[Path]) -> list[str]:
        names = (["segmentation_node"] if self.use_segmentation else []) + ["tracking_node", "mapping_node"]
        ros_args = ["--ros-args"] + [a for p in params for a in ("--params-file", str(p))]
        for name in names:
            self.spawn(name, [sys.executable, "-m", f"nis_slam_ros.{name}", *ros_args])
        return names

    def start_viewer(self) -> str | None:
        """``nis-slam-view`` on the run's topics (a helper, not a node: never restarted, its
        exit is no fault); its URL once it printed it (None when it did not within 30 s)."""
        viewer = self.spawn(VIEWER, [sys.executable, "-m", "nis_slam_ros.viewer", "--params", str(self.args.params),
                                       "--port", str(self.args.viewer_port)], expected_exit=True)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and viewer.proc.poll() is None:
            url = (_last_json(viewer.log_path) or {}).get("viewer")
            if url:
                log.info("viewer at %s", url)
                return url
            time.sleep(0.2)
        log.warning("the viewer did not start (see %s): the run goes on without it", viewer.log_path)
        return None

    # ------------------------------------------------------------------ waiting
    def failed_nodes(self) -> list[str]:
        return [f"{c.name} (exit {c.proc.returncode})" for c in self.children
                if not c.expected_exit and c.proc.poll() is not None]

    def alive(self, name: str) -> bool:
        return any(c.name == name and c.proc.poll() is None for c in self.children)

    def supervise(self, what: str) -> bool:
        """Restart every node that died after start-up (at most ``--max-restarts`` times
        each); False when one died during start-up or may not be restarted again."""
        for child in [c for c in self.children if not c.expected_exit and c.proc.poll() is not None]:
            code = child.proc.returncode
            self.faults.append({"node": child.name, "exit": code, "t_s": round(time.monotonic() - self.t0, 1),
                                "during": what})
            if not self.started_up or self.restarts.get(child.name, 0) >= self.args.max_restarts:
                log.error("%s: node(s) exited early: %s (exit %s)%s", what, child.name, code,
                          "" if not self.started_up else f", restarted {self.restarts.get(child.name, 0)} times already")
                return False
            self.restarts[child.name] = self.restarts.get(child.name, 0) + 1
            self.retired.setdefault(child.name, []).append(self.monitor.latest(child.name) or {})
            self.monitor.forget(child.name)
            self.children.remove(child)
            log.warning("%s exited (%s) during %s: restarting it (restart %d of at most %d)%s", child.name, code, what,
                        self.restarts[child.name], self.args.max_restarts,
                        "; it resumes from its checkpoint" if child.name == "mapping_node" else "")
            self.mapping_restarted |= child.name == "mapping_node"
            cmd = child.cmd
            if child.name == "tracking_node":
                cmd = self._join_at_last_pose(cmd)
                if self.player is not None:
                    self._stop_player()  # the new node gets the replay alone, never two streams
                    self.replay_pending = True
            self.spawn(child.name, cmd, append=True)
        return True

    def _join_at_last_pose(self, cmd: list[str]) -> list[str]:
        """A restarted tracking node's command: its first frame (the one after the last pose
        published, which the replay starts with) is tracked from that pose."""
        from nis_slam_core.geometry import pose_to_tum

        if cmd[-1].startswith(JOIN_POSE):  # restarted before: the pose then was appended last
            cmd = cmd[:-2]
        with self.poses_lock:
            last = max(self.published_poses, default=None)
            pose = None if last is None else self.published_poses[last]
        if pose is None:
            return cmd
        return [*cmd, "-p", JOIN_POSE + " ".join(f"{v:.9g}" for v in pose_to_tum(pose))]

    def _stop_player(self) -> None:
        proc = self.player.proc
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=SIGTERM_GRACE_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=SIGTERM_GRACE_S)

    def _replay(self) -> None:
        """Once a restarted tracking node is up, play the bag again from the frame after the
        last pose published (the frames it had queued and those sent while it was down are
        lost otherwise); the player was stopped when the node died."""
        if not (self.replay_pending and (self.monitor.latest("tracking_node") or {}).get("connected")):
            return
        self.replay_pending = False
        self._stop_player()
        self.children.remove(self.player)
        with self.poses_lock:
            last = max(self.published_poses, default=None)
        offset = 0.0 if last is None else max(0.0, (last + 1 - self.bag_start_ns) / 1e9)
        self.replays.append({"from_s": round(offset, 6), "t_s": round(time.monotonic() - self.t0, 1)})
        log.warning("replaying the bag from %.3f s (after the last pose published) for the restarted tracking node",
                    offset)
        self.player = self.spawn("player", self.player_cmd + ["--start-offset", f"{offset:.9f}"], expected_exit=True,
                                 append=True)

    def wait_until(self, what: str, done, timeout: float) -> bool:
        """Poll ``done()`` until true, restarting dead nodes meanwhile (:meth:`supervise`);
        False on timeout or a node that cannot be restarted; KeyboardInterrupt on a stop request."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.stop.is_set():
                raise KeyboardInterrupt
            if not self.supervise(what):
                return False
            self._replay()
            self._count_publishers()
            if done():
                return True
            time.sleep(0.2)
        log.error("%s: not done after %.0f s", what, timeout)
        return False

    def _count_publishers(self) -> None:
        """Track the most publishers seen on the colour topic (more than our player: mixed streams)."""
        if self.node is not None:
            n = self.node.count_publishers(self.tracking_cfg.topics.color.name)
            if n > self.max_publishers:
                if n > 1:
                    log.error("%d publishers on %s: another stream is mixed into this run's input", n,
                              self.tracking_cfg.topics.color.name)
                self.max_publishers = n

    def drained(self, since: float) -> bool:
        """Every node idle in a status sent after ``since``, the mapping node has handled the
        tracking node's last keyframe, and (exact schedule) the tracking node applied the
        newest poses. On the live schedule the mapping node's bundle adjustment may still run:
        its save_map service finishes it."""
        trk, mp = self.monitor.latest("tracking_node", since), self.monitor.latest("mapping_node", since)
        seg = self.monitor.latest("segmentation_node", since) if self.use_segmentation else {"idle": True}
        if not (trk and mp and seg) or self.replay_pending or (self.player and self.player.proc.poll() is None):
            return False
        caught_up = self.live or trk.get("keyframe_poses_version", -1) >= mp.get("map_version", -1)
        # keyframes sent while a restarted mapping node was down never reach it: idle is all
        mapped = self.mapping_restarted or mp.get("last_index", -1) >= trk.get("last_keyframe_index", -1)
        return bool(seg.get("idle") and trk.get("idle") and mp.get("idle") and mapped and caught_up)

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
            while not future.done() and time.monotonic() < deadline and not self.abort.is_set():
                time.sleep(0.05)
            if not future.done():
                return None, f"service {service}: no answer within {timeout:.0f} s" if not self.abort.is_set() \
                    else f"service {service}: skipped (second stop signal)"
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

    def save(self, summary: dict) -> bool:
        """Ask the living tracking / mapping node to save into the output folder (replacing
        what a previous save there wrote); the messages go into ``summary``. True if both saved."""
        from nis_slam_msgs.srv import SaveMap

        ok = True
        for node, service, what in (("tracking_node", self.tracking_cfg.services.save_trajectory, "trajectory"),
                                    ("mapping_node", self.tracking_cfg.services.save_map, "map")):
            if self.node is None or not self.alive(node):
                saved, message = False, f"{node} is not running: nothing saved"
            elif self.abort.is_set():
                saved, message = False, "skipped (second stop signal)"
            else:
                result, message = self.call(service, SaveMap, SaveMap.Request(path="", overwrite=True),
                                            self.args.save_timeout)
                saved = result is not None and result.success
            if what == "trajectory" and self.restarts.get("tracking_node"):
                saved, message = self._complete_trajectory(saved, message, summary)
            ok &= saved
            (log.info if saved else log.error)("save %s: %s", what, message)
            summary[f"save_{what}"] = message
        return ok

    def _complete_trajectory(self, saved: bool, message: str, summary: dict) -> tuple[bool, str]:
        """After a tracking node restart its trajectory starts where it re-joined: the frames
        of the earlier processes get the poses they published (unrefined by later bundle
        adjustment) in trajectory.txt, the new process's own (refined) poses win."""
        from nis_slam_core.eval.ate import Trajectory, read_tum_trajectory, write_tum_trajectory
        from nis_slam_core.fileio import atomic_path

        path = self.out / "trajectory.txt"
        own = read_tum_trajectory(path) if saved else Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
        own_us = {round(t * 1e6) for t in own.timestamps}  # TUM files hold microseconds
        with self.poses_lock:
            earlier = {k: v for k, v in self.published_poses.items() if round(k / 1e3) not in own_us}
        if not earlier:
            return saved, message
        stamps = np.concatenate([np.array(sorted(earlier), np.float64) / 1e9, own.timestamps])
        poses = np.concatenate([np.stack([earlier[k] for k in sorted(earlier)]), own.poses])
        order = np.argsort(stamps, kind="stable")
        with atomic_path(path) as tmp:
            write_tum_trajectory(tmp, Trajectory(stamps[order], poses[order]))
        summary["trajectory_sources"] = {"tracking_node": len(own.timestamps), "published_earlier": len(earlier)}
        return True, (f"{message}; completed with {len(earlier)} poses published by the tracking node before its "
                      f"restart: {len(stamps)} poses in {path}")

    def tracking_health(self) -> dict:
        """Poses, lost frames and input-stream problems over every tracking node process."""
        statuses = self.retired.get("tracking_node", []) + [self.monitor.latest("tracking_node") or {}]
        events = [s.get("events", {}) for s in statuses]
        poses = sum(e.get("poses", 0) for e in events)
        lost = sum(e.get("lost", 0) for e in events)
        synced = sum(e.get("frames_synced", 0) for e in events)
        backwards = sum(sum((s.get("sync") or {}).get("backwards", {}).values()) for s in statuses)
        problems = []
        if poses == 0:
            problems.append("no poses")
        if lost > LOST_FRACTION_UNHEALTHY * max(poses, 1):
            problems.append(f"{lost} of {poses} frames lost (tracking diverged?)")
        if poses < POSED_FRACTION_HEALTHY * synced:
            problems.append(f"only {poses} of {synced} camera frames got a pose (tracking slower than the input: "
                            "see the skipped_stale / queue_overflow drops)")
        if backwards:
            problems.append(f"{backwards} camera messages stamped at or before their predecessor (a second "
                            "publisher, or a bag played twice?)")
        if self.max_publishers > 1:
            problems.append(f"{self.max_publishers} publishers on {self.tracking_cfg.topics.color.name}")
        return {"poses": poses, "frames": synced, "lost": lost, "stamps_backwards": backwards, "camera_publishers": self.max_publishers,
                "healthy": not problems, "problems": problems}

    def close_ros(self) -> None:
        self.closing.set()
        if self.node is not None and self.rclpy.ok():
            self.spinner.join(2.0)
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
            self.rclpy.try_shutdown()

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        summary: dict = {"out": str(self.out), "domain_id": self.args.domain_id}
        ok = True
        try:
            params = self.prepare()
            self.start_ros()
            names = self.start_nodes(params)
            if self.args.viewer:
                summary["viewer"] = self.start_viewer()
            if not self.wait_until("start-up", lambda: all((self.monitor.latest(n) or {}).get("connected")
                                                           for n in names), self.args.startup_timeout):
                return self._finish(summary, False)
            self.started_up = True
            log.info("all nodes up after %.1f s on ROS domain %s; playing %s at rate %g", time.monotonic() - self.t0,
                     self.args.domain_id, self.args.bag, self.args.rate)
            t = self.tracking_cfg.topics
            self.player_cmd = [sys.executable, "-m", "nis_slam_ros.bag_cli", "play", str(self.args.bag),
                               "--rate", str(self.args.rate), "--topics", t.color.name, t.depth.name,
                               t.camera_info.name, "--wait-for-subscribers", "1", "--wait-timeout", "60",
                               "--delay", str(self.args.player_delay)]
            self.player = self.spawn("player", self.player_cmd, expected_exit=True)
            played = self.wait_until("playback", lambda: self.player.proc.poll() is not None and not self.replay_pending,
                                     self.args.timeout or float("inf"))
            player = self.player
            if not played or player.proc.returncode != 0:
                if played:
                    log.error("playback failed (exit %s); see %s", player.proc.returncode, player.log_path)
                summary["played"] = _last_json(player.log_path)
                log.warning("saving what the living nodes hold")
                self.save(summary)
                return self._finish(summary, False)
            summary["played"] = _last_json(player.log_path)
            log.info("bag played; waiting for the nodes to finish their queues")
            if not self.wait_drained():
                log.warning("saving what there is")
                ok = False if self.failed_nodes() else ok
            ok &= self.save(summary)
        except KeyboardInterrupt:
            log.warning("interrupted: saving what the living nodes hold, then stopping them")
            summary["interrupted"] = True
            if self.node is not None:
                self.save(summary)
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
        if self.started_up:
            summary["tracking_health"] = health = self.tracking_health()
            if not health["healthy"]:
                log.error("tracking unhealthy: %s", "; ".join(health["problems"]))
                ok = False
        exits = self.shutdown_children()
        self.close_ros()
        summary["exit_codes"] = exits
        summary["faults"], summary["restarts"], summary["replays"] = self.faults, self.restarts, self.replays
        late = [n for n, code in exits.items() if code == EXIT_STOPPED_LATE]
        failed = [n for n, code in exits.items() if code not in (0, EXIT_STOPPED_LATE) and n != VIEWER]
        if exits.get(VIEWER) not in (None, 0):  # an onlooker: the run's results do not depend on it
            log.warning("the viewer exited with %s (see %s)", exits[VIEWER], self.logs / f"{VIEWER}.log")
        summary["stopped_late"] = late
        summary["ok"] = ok and not failed
        if late:  # its outputs were saved before; what held it is in its log
            log.warning("node(s) ran into their shutdown deadline: %s (thread stacks in %s)", late, self.logs)
        if failed:
            log.error("node(s) failed: %s (logs in %s)", failed, self.logs)
        self.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out / "summary.json", json.dumps(summary, indent=2))
        print(json.dumps(summary), flush=True)
        if self.domain_lock is not None:
            self.domain_lock.close()
        return (EXIT_RECOVERED if self.restarts else 0) if summary["ok"] else 1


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
    domain = p.add_mutually_exclusive_group()
    domain.add_argument("--domain-id", type=domain_id_arg, default=None,
                        help="ROS_DOMAIN_ID 0..232 (default: a private one, see --shared-domain)")
    domain.add_argument("--shared-domain", action="store_true",
                        help="run on the environment's ROS_DOMAIN_ID (other tools see the nodes, and may interfere)")
    p.add_argument("--max-restarts", type=int, default=2, help="times each node is restarted after a crash (default 2)")
    p.add_argument("--resume", action="store_true", help="keep DIR/checkpoints: the mapping node resumes from it")
    p.add_argument("--player-delay", type=float, default=2.0,
                   help="seconds between the player seeing its first subscribers and the first frame: the "
                        "other subscribers (segmentation node) match meanwhile (default 2)")
    p.add_argument("--startup-timeout", type=float, default=120.0, help="seconds for the nodes to come up")
    p.add_argument("--timeout", type=float, default=0.0, help="seconds for the playback (0: no limit)")
    p.add_argument("--drain-timeout", type=float, default=600.0,
                   help="seconds for the nodes to work off their queues after the bag ended")
    p.add_argument("--save-timeout", type=float, default=300.0, help="seconds for each save service")
    p.add_argument("--viewer", action="store_true",
                   help="also run nis-slam-view: the camera, trajectory, mesh and status in a web viewer")
    p.add_argument("--viewer-port", type=int, default=9090, help="its web port (PORT + 1: its data stream)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s",
                        stream=sys.stderr)
    args.bag = Path(args.bag).resolve()  # the player runs in another working directory
    if not args.bag.is_dir():
        log.error("bag folder not found: %s", args.bag)
        return 2
    if not args.rate > 0:
        log.error("--rate must be > 0")
        return 2
    if args.max_restarts < 0:
        log.error("--max-restarts must be >= 0")
        return 2
    if not 1 <= args.viewer_port <= 65534:
        log.error("--viewer-port must be in 1..65534")
        return 2
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        log.error("--out %s: is a file, expected a folder", out)
        return 2
    try:
        launcher = Launcher(args)
    except OSError as exc:
        log.error("%s", exc)
        return 2

    def on_signal(signum, frame) -> None:  # first: save and stop; second: skip pending saves
        event = launcher.abort if launcher.stop.is_set() else launcher.stop
        threading.Thread(target=event.set, daemon=True).start()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return launcher.run()


if __name__ == "__main__":
    sys.exit(main())
