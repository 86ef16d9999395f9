"""The node system over real DDS: segmentation, tracking and mapping nodes, the bag player
and a subscriber, each its own OS process, on a tiny synthetic scene (80x60 pixels).

* ``test_launcher_runs_the_system_on_a_bag``: ``nis-slam-launch`` starts the three nodes and
  plays the bag; a separate probe process (this file run as a script: ``python
  test_nodes.py probe ...``) receives a pose for every frame and a non-empty semantic mesh;
  ATE of the received poses against ground truth; the launcher's saved files.
* ``test_mapping_node_killed_and_resumed``: the mapping node is SIGKILLed mid-run; the
  tracking node keeps publishing poses against its last map; a new mapping node resumes from
  the checkpoint and the run finishes with a pose for every frame.
* ``test_launcher_killed_leaves_no_orphans``: a SIGKILLed launcher takes its nodes with it.
* ``nis_slam.launch.py`` (for ``ros2 launch``) builds the same processes (stub ``launch``
  modules: there is no ROS launch install here).

Plus the pure parts: params files onto the typed configs, and the mapping node's pickle-free
checkpoint (save, resume, refuse a foreign or broken file).

Every process runs on a ROS domain id and topic prefix unique to the test; every wait has a
deadline and every child is killed in ``finally``. The test process never initialises rclpy.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
if str(REPO) not in sys.path:  # when run as the probe script
    sys.path.insert(0, str(REPO))

from nis_slam_ros import dds  # noqa: E402
from nis_slam_ros.node_config import write_params_file  # noqa: E402

WIDTH, HEIGHT = 80, 60
N_FRAMES = 16
SCENE_SEED = 1
N_CLASSES = 3
ATE_BOUND_CM = 2.5  # the camera moves 17 cm (5.2 cm rms about its mean); offline Slam: 0.9 cm


# --------------------------------------------------------------------------- shared helpers


def domain_id(k: int) -> int:
    """A ROS domain id for test ``k`` of this run (spread over 1..232 by pid)."""
    return 1 + (os.getpid() * 11 + 37 * k) % dds.MAX_DOMAIN_ID


def env_for(domain: int) -> dict[str, str]:
    env = dds.dds_environ(domain_id=domain)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env["PYTHONUNBUFFERED"] = "1"
    return env


def tiny_segmenter(folder: Path) -> tuple[Path, Path]:
    """A real ONNX model (1x1 convolution: per-pixel logits [1, 3, H, W] from the normalised
    RGB, dynamic size) and its label map: 3 colour-like classes. Returns (model, label map)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from nis_slam_core.segmentation import label_map_from_names, save_label_map

    folder.mkdir(parents=True, exist_ok=True)
    weight = np.array([[2.0, -1.0, -1.0], [-1.0, 2.0, -1.0], [-1.0, -1.0, 2.0]], np.float32).reshape(3, 3, 1, 1)
    graph = helper.make_graph(
        [helper.make_node("Conv", ["pixel_values", "w", "b"], ["logits"])], "tiny_segmenter",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, [1, 3, "h", "w"])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, N_CLASSES, "h", "w"])],
        initializer=[numpy_helper.from_array(weight, "w"), numpy_helper.from_array(np.zeros(3, np.float32), "b")])
    model = folder / "tiny.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(model))
    labels = folder / "tiny.labels.yaml"
    save_label_map(label_map_from_names(["reddish", "greenish", "bluish"]), labels)
    return model, labels


def tiny_slam() -> dict:
    """A CPU-light SlamConfig (that still tracks the tiny scene to ~1 cm)."""
    return {
        "seed": 0, "threads": 1,
        "encoding": {"log2_hashmap_size": 12, "n_levels": 8},
        "render": {"far": 8.0, "n_uniform": 16, "n_surface": 8},
        "tracking": {"iterations": 10, "rays": 256},
        "mapping": {"iterations": 10, "first_frame_iterations": 60, "rays": 512, "rays_per_keyframe": 512,
                    "keyframe_every": 4, "mesh_voxel_size": 0.1},
        "semantic": {"n_classes": N_CLASSES},
    }


def write_params(path: Path, prefix: str, *, segmentation: tuple[Path, Path] | None, queue: int,
                 mapping: dict | None = None, slam: dict | None = None, tracking: dict | None = None) -> Path:
    """A ROS 2 params file for the three nodes: our topics and services under ``prefix``,
    reliable camera topics with room for the whole bag, one torch thread."""
    topics = {name: {"name": f"{prefix}/{name}"} for name in (
        "segmentation", "pose", "path", "keyframe", "map_update", "keyframe_poses", "semantic_mesh",
        "semantic_mesh_marker", "status")}
    for name in ("color", "depth", "camera_info"):
        topics[name] = {"reliability": "reliable", "depth": 50}
    services = {name: f"{prefix}/{name}" for name in ("save_map", "load_map", "save_trajectory", "reset",
                                                      "checkpoint")}
    slam_cfg = tiny_slam()
    for section, values in (slam or {}).items():
        slam_cfg[section] = slam_cfg.get(section, {}) | values if isinstance(values, dict) else values
    common = {"threads": 1, "status_period": 0.5, "log_period": 5.0, "topics": topics, "services": services,
              "slam": slam_cfg}
    sections = {
        "/**": common,
        "tracking_node": {"use_segmentation": segmentation is not None, "frame_queue_size": queue, "path_period": 0.5}
        | (tracking or {}),
        "mapping_node": {"mesh_period": 1.0, "checkpoint_every": 1} | (mapping or {}),
    }
    if segmentation is not None:
        sections["segmentation_node"] = {"model": str(segmentation[0]), "label_map": str(segmentation[1]),
                                         "queue_size": queue}
        sections["mapping_node"]["label_map"] = str(segmentation[1])
    write_params_file(path, sections)
    return path


class Children:
    """Child processes with logs in ``folder``; all killed (SIGINT, then SIGKILL) on exit."""

    def __init__(self, folder: Path, env: dict[str, str]):
        self.folder, self.env = folder, env
        self.procs: dict[str, subprocess.Popen] = {}

    def __enter__(self) -> "Children":
        return self

    def start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        with (self.folder / f"{name}.log").open("w") as log:
            proc = subprocess.Popen(cmd, cwd=REPO, env=self.env, stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT)
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text()

    def logs(self) -> str:
        return "\n".join(f"--- {n} (exit {p.poll()}) ---\n{self.log(n)[-4000:]}" for n, p in self.procs.items())

    def stop(self, name: str, timeout: float = 30.0) -> int | None:
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        return proc.returncode

    def __exit__(self, *exc) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 10
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)


def node_cmd(name: str, params: Path) -> list[str]:
    return [sys.executable, "-m", f"nis_slam_ros.{name}", "--ros-args", "--params-file", str(params)]


def player_cmd(bag: Path, rate: float, *extra: str) -> list[str]:
    from nis_slam_ros.bag import CAMERA_INFO_TOPIC, COLOR_TOPIC, DEPTH_TOPIC

    return [sys.executable, "-m", "nis_slam_ros.bag_cli", "play", str(bag), "--rate", str(rate), "--topics",
            COLOR_TOPIC, DEPTH_TOPIC, CAMERA_INFO_TOPIC, "--wait-for-subscribers", "1", "--wait-timeout", "60",
            "--delay", "2", *extra]


def probe_cmd(prefix: str, events: Path, timeout: float) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), "probe", "--prefix", prefix, "--events", str(events),
            "--timeout", str(timeout)]


def read_events(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:  # a line being written
            pass
    return out


def latest_status(events: list[dict], node: str) -> dict:
    found = [e for e in events if e["type"] == "status" and e.get("node") == node]
    return found[-1] if found else {}


def wait_for(what: str, done, timeout: float, kids: Children, poll: float = 0.3):
    """Poll ``done()`` until it returns something truthy (returned); fail on timeout or when
    a child exited unexpectedly."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        result = done()
        if result:
            return result
        dead = {n: p.returncode for n, p in kids.procs.items() if p.poll() not in (None, 0)}
        if dead:
            pytest.fail(f"{what}: process(es) exited {dead}\n{kids.logs()}")
        time.sleep(poll)
    pytest.fail(f"{what}: not done after {timeout} s\n{kids.logs()}")


def poses_by_stamp(events: list[dict]) -> dict[int, np.ndarray]:
    return {e["stamp"]: np.array(e["pose"]).reshape(4, 4) for e in events if e["type"] == "pose"}


def ate_cm(poses: dict[int, np.ndarray], scene) -> float:
    from nis_slam_core.eval.ate import Trajectory, evaluate_ate

    stamps = sorted(poses)
    est = Trajectory(np.array(stamps) / 1e9, np.stack([poses[s] for s in stamps]))
    gt = Trajectory(np.asarray(scene.timestamps), np.stack(scene.poses_gt))
    return evaluate_ate(est, gt).rmse_cm


def launch_probed(tmp_path: Path, prefix: str, bag_dir: Path, params: Path, out: Path, rate: float,
                  domain: int) -> list[dict]:
    """``nis-slam-launch`` on the bag at ``rate`` with a probe process listening on ``prefix``'s
    topics; the probe's events once the launcher exited 0 (the test fails with the logs
    otherwise)."""
    events = tmp_path / "events.jsonl"
    with Children(tmp_path, env_for(domain)) as kids:
        kids.start("probe", probe_cmd(prefix, events, 170))
        wait_for("probe ready", lambda: any(e["type"] == "ready" for e in read_events(events)), 60, kids)
        launcher = kids.start("launcher", [
            sys.executable, "-m", "nis_slam_ros.launch", "--bag", str(bag_dir), "--out", str(out),
            "--params", str(params), "--rate", str(rate), "--domain-id", str(domain),
            "--drain-timeout", "120", "--startup-timeout", "60"])
        try:
            rc = launcher.wait(timeout=170)
        except subprocess.TimeoutExpired:
            pytest.fail(f"launcher still running after 170 s\n{kids.logs()}")
        got = read_events(events)
        assert rc == 0, kids.logs() + "\n" + "\n".join((out / "logs" / f).read_text()[-3000:]
                                                     for f in os.listdir(out / "logs"))
        assert kids.stop("probe") == 0, kids.log("probe")
    return got


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def scene_bag(tmp_path_factory):
    """(sequence, bag folder, frame stamps ns) of a tiny synthetic scene."""
    from nis_slam_core.datasets import open_sequence
    from nis_slam_core.synthetic import generate_scene
    from nis_slam_ros import bag

    root = tmp_path_factory.mktemp("scene")
    generate_scene(root / "scene", seed=SCENE_SEED, n_frames=N_FRAMES, width=WIDTH, height=HEIGHT, texture_size=64)
    seq = open_sequence(root / "scene")
    bag.convert_sequence(root / "scene", root / "bag", progress=False)
    stamps = [bag.timestamp_to_ns(t) for t in seq.timestamps]
    return seq, root / "bag", stamps


@pytest.fixture(scope="module")
def segmenter(tmp_path_factory):
    return tiny_segmenter(tmp_path_factory.mktemp("onnx"))


# --------------------------------------------------------------------------- tests


def test_launcher_runs_the_system_on_a_bag(tmp_path, scene_bag, segmenter):
    seq, bag_dir, stamps = scene_bag
    prefix = f"/nis_test_{os.getpid()}_a"
    params = write_params(tmp_path / "params.yaml", prefix, segmentation=segmenter, queue=N_FRAMES + 4,
                          tracking={"map_wait_timeout": 60.0})  # never gives up on a slow (loaded) mapper
    out = tmp_path / "run"
    t0 = time.monotonic()
    got = launch_probed(tmp_path, prefix, bag_dir, params, out, rate=1.0, domain=domain_id(1))
    wall = time.monotonic() - t0

    # every frame got exactly one pose, stamped like its image, in the "map" frame
    poses = poses_by_stamp(got)
    pose_events = [e for e in got if e["type"] == "pose"]
    assert sorted(poses) == stamps and len(pose_events) == N_FRAMES
    assert {e["frame_id"] for e in pose_events} == {"map"}
    err = ate_cm(poses, seq)
    assert err < ATE_BOUND_CM, err
    # a non-empty semantic mesh with the label map's classes reached the subscriber
    meshes = [e for e in got if e["type"] == "mesh"]
    assert meshes and meshes[-1]["faces"] > 100, meshes
    assert meshes[-1]["class_names"] == ["reddish", "greenish", "bluish"]
    assert set(meshes[-1]["labels"]) <= {0, 1, 2}
    paths = [e for e in got if e["type"] == "path"]
    assert paths and paths[-1]["stamps"] == stamps and paths[-1]["frame_id"] == "map"
    markers = [e for e in got if e["type"] == "marker"]
    assert markers and markers[-1]["marker_type"] == 11 and markers[-1]["frame_id"] == "map"  # TRIANGLE_LIST
    assert markers[-1]["points"] == markers[-1]["colors"] > 300 and markers[-1]["points"] % 3 == 0

    summary = json.loads((out / "summary.json").read_text())
    assert summary["ok"] is True and set(summary["exit_codes"].values()) == {0}
    trk, seg, mp = summary["tracking_node"], summary["segmentation_node"], summary["mapping_node"]
    assert trk["events"]["poses"] == N_FRAMES and trk["drops"] == {}, trk
    # max_keyframes_ahead 0: every frame was tracked against a map holding its keyframe
    assert "tracked_ahead_of_map" not in trk["events"] and "map_wait_timeout" not in trk["events"], trk
    assert seg["events"]["published"] == N_FRAMES and seg["drops"] == {}, seg
    assert mp["keyframes"] == trk["events"]["keyframes_sent"] >= 2
    assert mp["events"]["semantic_frames"] == trk["events"]["semantic_frames_sent"] > 0
    # the saved results: full trajectory (TUM), meshes, a loadable map checkpoint
    from nis_slam_core.eval.ate import read_tum_trajectory
    from nis_slam_core.mesh import read_ply
    from nis_slam_core.model import load_checkpoint

    traj = read_tum_trajectory(out / "trajectory.txt")
    np.testing.assert_allclose(traj.timestamps, np.array(stamps) / 1e9, atol=1e-6)
    refined = ate_cm(dict(zip(stamps, traj.poses)), seq)
    assert refined < ATE_BOUND_CM, refined
    mesh, semantic = read_ply(out / "mesh.ply"), read_ply(out / "semantic_mesh.ply")
    assert mesh.num_faces > 100 and semantic.num_faces == mesh.num_faces
    model, meta = load_checkpoint(out / "map.npz")
    assert meta["version"] == mp["map_version"] and meta["extra"]["classes"] == ["reddish", "greenish", "bluish"]

    latencies = [e["t"] - c["t"] for c in got if c["type"] == "color" for e in pose_events if e["stamp"] == c["stamp"]]
    print(json.dumps({"frames_in": N_FRAMES, "poses_out": len(pose_events), "ate_cm": round(err, 3),
                      "ate_refined_cm": round(refined, 3),
                      "latency_median_s": round(float(np.median(latencies)), 3) if latencies else None,
                      "tracking_latency_ms": trk["latency"], "tracking_step_ms": trk["tracking_step"],
                      "segmentation_ms": seg["latency"], "mapping_step_ms": mp["mapping_step"],
                      "keyframes": mp["keyframes"], "mesh_faces": meshes[-1]["faces"], "wall_s": round(wall, 1)}))


def test_launcher_live_schedule_tracks_without_waiting_for_mapping(tmp_path, scene_bag, segmenter):
    """slam.schedule live: every frame is tracked or counted as overtaken (never queued
    behind mapping), the segmentation node segments only keyframes and fusion views, their
    semantics join the keyframes at the mapping node, and the saved map is finished."""
    seq, bag_dir, stamps = scene_bag
    prefix = f"/nis_test_{os.getpid()}_l"
    params = write_params(tmp_path / "params.yaml", prefix, segmentation=segmenter, queue=N_FRAMES + 4, slam={
        "schedule": "live", "live": {"keyframe_translation": 0.01, "min_keyframe_interval": 0.0, "fusion_stride": 3,
                                     "first_map_iterations": 40, "iterations_per_version": 5, "idle_iterations": 30,
                                     "finish_iterations": 10, "semantic_wait": 5.0}})
    out = tmp_path / "run"
    got = launch_probed(tmp_path, prefix, bag_dir, params, out, rate=0.25, domain=domain_id(6))

    summary = json.loads((out / "summary.json").read_text())
    trk, seg, mp = summary["tracking_node"], summary["segmentation_node"], summary["mapping_node"]
    assert summary["ok"] is True and trk["schedule"] == "live"
    poses = poses_by_stamp(got)
    skipped = trk["drops"].get("skipped_stale", 0)
    assert set(poses) <= set(stamps) and len(poses) + skipped == N_FRAMES == trk["sync"]["matched"], trk
    assert len(poses) >= N_FRAMES // 2, trk  # 7.5 Hz of 80x60 frames: tracking keeps pace
    assert set(trk["drops"]) <= {"skipped_stale"}, trk
    states = {k[6:]: v for k, v in trk["events"].items() if k.startswith("state_")}
    assert sum(states.values()) == len(poses) and states.get("lost", 0) == 0, states
    # segmentation ran on what the mapper uses, not on every camera frame
    keyframes = trk["events"]["keyframes_sent"] + trk["events"].get("deferred_keyframes_sent", 0)
    assert seg["events"]["received"] == keyframes + trk["events"].get("semantic_frames_sent", 0), (seg, trk)
    assert mp["events"]["semantics_joined"] >= 1 and mp["keyframes"] == keyframes, mp
    # the saved map holds every keyframe; the trajectory every published pose
    from nis_slam_core.eval.ate import read_tum_trajectory
    from nis_slam_core.model import load_checkpoint

    traj = read_tum_trajectory(out / "trajectory.txt")
    np.testing.assert_allclose(traj.timestamps, np.array(sorted(poses)) / 1e9, atol=1e-6)
    assert ate_cm(dict(zip(sorted(poses), traj.poses)), seq) < ATE_BOUND_CM
    assert ate_cm(poses, seq) < ATE_BOUND_CM  # as published
    _, meta = load_checkpoint(out / "map.npz")
    assert len(meta["extra"]["frame_indices"]) == mp["keyframes"]


def test_mapping_node_killed_and_resumed(tmp_path, scene_bag):
    seq, bag_dir, stamps = scene_bag
    prefix = f"/nis_test_{os.getpid()}_b"
    ckpt = tmp_path / "checkpoints"
    params = write_params(tmp_path / "params.yaml", prefix, segmentation=None, queue=N_FRAMES + 4,
                          mapping={"checkpoint_dir": str(ckpt)}, slam={"mapping": {"keyframe_every": 2}},
                          tracking={"map_wait_timeout": 3.0})
    events = tmp_path / "events.jsonl"
    with Children(tmp_path, env_for(domain_id(2))) as kids:
        kids.start("probe", probe_cmd(prefix, events, 170))
        kids.start("tracking", node_cmd("tracking_node", params))
        kids.start("mapping", node_cmd("mapping_node", params))
        wait_for("nodes connected", lambda: all(latest_status(read_events(events), n).get("connected")
                                                for n in ("tracking_node", "mapping_node")), 60, kids)
        # the first half of the bag, then the mapper is killed, then the second half: tracking
        # must go on against the last map it has while the mapper is down
        half = (stamps[N_FRAMES // 2] - stamps[0]) / 1e9 - 0.005  # seconds: frames 0 .. N/2-1
        kids.start("player", player_cmd(bag_dir, 1.0, "--duration", str(half)))
        # kill the mapper once it checkpointed a few keyframes
        def checkpointed():
            s = latest_status(read_events(events), "mapping_node")
            return s if s.get("checkpoint_version", -1) >= 3 else None

        before = wait_for("checkpoints", checkpointed, 120, kids)
        killed = kids.procs.pop("mapping")  # no longer a child that must stay alive
        killed.kill()
        assert killed.wait(timeout=10) == -signal.SIGKILL
        killed_at = time.time()
        wait_for("first half tracked", lambda: len(poses_by_stamp(read_events(events))) >= N_FRAMES // 2, 60, kids)
        poses_at_kill = len(poses_by_stamp(read_events(events)))
        # the third quarter while the mapper is down, the last once it resumed (its keyframes
        # reach the new mapper whatever the machine's speed)
        three_quarters = (stamps[3 * N_FRAMES // 4] - stamps[0]) / 1e9 - 0.005
        kids.start("player2", player_cmd(bag_dir, 1.0, "--start-offset", str(half),
                                         "--duration", str(three_quarters - half)))
        wait_for("poses while the mapper is down",
                 lambda: len(poses_by_stamp(read_events(events))) >= poses_at_kill + 2, 60, kids)
        restarted_at = time.time()
        kids.start("mapping2", node_cmd("mapping_node", params))
        def resumed_status():
            s = latest_status([e for e in read_events(events) if e["t"] > restarted_at], "mapping_node")
            return s if s.get("resumed_from") is not None else None

        resumed = wait_for("resumed mapper", resumed_status, 60, kids)
        kids.start("player3", player_cmd(bag_dir, 1.0, "--start-offset", str(three_quarters)))
        wait_for("every frame tracked", lambda: len(poses_by_stamp(read_events(events))) == N_FRAMES, 120, kids)
        def mapped_more():
            s = latest_status(read_events(events), "mapping_node")
            return s if s.get("idle") and s.get("keyframes", 0) > resumed["keyframes"] else None

        final = wait_for("mapping after the resume", mapped_more, 60, kids)
        wait_for("tracking on the resumed map", lambda: latest_status(read_events(events), "tracking_node").get(
            "map_version", -1) >= final["map_version"], 30, kids)
        assert kids.stop("mapping2") == 0 and kids.stop("tracking") == 0, kids.logs()
        assert kids.stop("probe") == 0

    got = read_events(events)
    poses = poses_by_stamp(got)
    assert sorted(poses) == stamps
    during = [e for e in got if e["type"] == "pose" and killed_at < e["t"] < restarted_at]
    assert len(during) >= 2
    # the new mapper continued the checkpointed map: same keyframes, newer versions
    assert resumed["resumed_from"] >= before["checkpoint_version"] >= 3
    assert resumed["keyframes"] >= before["keyframes"] - 1
    assert resumed["map_version"] > before["map_version"]
    trk = latest_status(got, "tracking_node")
    assert trk["drops"] == {} and trk["events"]["poses"] == N_FRAMES
    # while the mapper was down tracking stopped waiting for its map (after map_wait_timeout)
    assert trk["events"]["map_wait_timeout"] >= 1 and trk["events"]["tracked_ahead_of_map"] >= 2, trk
    err = ate_cm(poses, seq)
    assert err < ATE_BOUND_CM, err
    print(json.dumps({"poses_while_mapper_down": len(during), "resumed_from_version": resumed["resumed_from"],
                      "keyframes_at_kill": before["keyframes"], "keyframes_final": final["keyframes"],
                      "ate_cm": round(err, 3)}))


def test_launcher_fails_clearly(tmp_path, scene_bag):
    """Bad params: exit 2 before anything starts. A node that cannot start: the launcher stops
    the others and exits 1, naming the node."""
    _, bag_dir, _ = scene_bag
    env = env_for(domain_id(4))
    launch = [sys.executable, "-m", "nis_slam_ros.launch", "--bag", str(bag_dir), "--domain-id", str(domain_id(4))]
    write_params_file(tmp_path / "typo.yaml", {"/**": {"slam": {"tracking": {"iterationz": 3}}}})
    result = subprocess.run(launch + ["--out", str(tmp_path / "a"), "--params", str(tmp_path / "typo.yaml")],
                            cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "unknown config key 'tracking.iterationz'" in result.stderr, result.stderr
    params = write_params(tmp_path / "p.yaml", f"/nis_test_{os.getpid()}_f", segmentation=None, queue=4,
                          mapping={"label_map": str(tmp_path / "missing.labels.yaml")})
    result = subprocess.run(launch + ["--out", str(tmp_path / "b"), "--params", str(params)],
                            cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 1, result.stderr
    assert "node(s) exited early: mapping_node (exit 2)" in result.stderr, result.stderr
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["ok"] is False and summary["exit_codes"] == {"tracking_node": 0, "mapping_node": 2}
    assert "label map file not found" in (tmp_path / "b" / "logs" / "mapping_node.log").read_text()


def test_launcher_killed_leaves_no_orphans(tmp_path, scene_bag):
    """SIGKILL the launcher mid-run: the kernel stops the nodes and the player it started
    (PR_SET_PDEATHSIG via NIS_SLAM_PARENT_PID), so nothing keeps running."""
    import psutil

    _, bag_dir, _ = scene_bag
    params = write_params(tmp_path / "params.yaml", f"/nis_test_{os.getpid()}_k", segmentation=None, queue=4)
    with Children(tmp_path, env_for(domain_id(5))) as kids:
        launcher = kids.start("launcher", [
            sys.executable, "-m", "nis_slam_ros.launch", "--bag", str(bag_dir), "--out", str(tmp_path / "run"),
            "--params", str(params), "--rate", "0.1", "--domain-id", str(domain_id(5))])
        wait_for("player started", lambda: "started player" in kids.log("launcher"), 90, kids)
        children = psutil.Process(launcher.pid).children()
        names = sorted(" ".join(c.cmdline()[2:3]) for c in children)
        assert names == ["nis_slam_ros.bag_cli", "nis_slam_ros.mapping_node", "nis_slam_ros.tracking_node"], names
        launcher.kill()
        assert launcher.wait(timeout=10) == -signal.SIGKILL
        gone, alive = psutil.wait_procs(children, timeout=30)
        for orphan in alive:  # do not leave them running when the test fails
            orphan.kill()
        assert not alive, [(p.pid, p.cmdline()) for p in alive]


def test_params_files_map_onto_the_typed_configs(tmp_path):
    from nis_slam_core.config import ConfigError
    from nis_slam_ros.node_config import (
        NODE_CONFIGS,
        config_from_params_file,
        initial_pose,
        map_bounds,
        read_params_file,
        unknown_keys,
    )

    for name in NODE_CONFIGS:  # the shipped files are valid for every node
        for shipped in ("params.yaml", "demo_params.yaml"):
            config_from_params_file(REPO / "launch_scripts" / shipped, name)
    demo = REPO / "launch_scripts" / "demo_params.yaml"
    trk, slam = config_from_params_file(demo, "tracking_node")
    assert (trk.frame_queue_size, trk.threads, trk.topics.color.reliability) == (600, 1, "reliable")
    assert (slam.tracking.iterations, slam.encoding.log2_hashmap_size, slam.optim.lr) == (15, 14, 0.01)
    shipped = REPO / "launch_scripts" / "params.yaml"  # background nodes yield the CPU to tracking
    assert [config_from_params_file(shipped, n)[0].nice for n in ("tracking_node", "segmentation_node",
                                                                  "mapping_node")] == [0, 5, 10]
    path = write_params(tmp_path / "p.yaml", "/x", segmentation=None, queue=7,
                        tracking={"initial_pose": "1 2 3 0 0 0 1"}, mapping={"map_bounds": "-1 -2 -3 1 2 3"})
    values = read_params_file(path, "tracking_node")
    assert values["slam.tracking.iterations"] == 10 and values["frame_queue_size"] == 7
    trk, slam = config_from_params_file(path, "tracking_node")
    assert trk.topics.pose.name == "/x/pose" and trk.topics.pose.depth == 100 and slam.threads == 1
    np.testing.assert_array_equal(initial_pose(trk)[:3, 3], [1, 2, 3])
    mp, _ = config_from_params_file(path, "mapping_node")
    np.testing.assert_array_equal(map_bounds(mp), [[-1, -2, -3], [1, 2, 3]])
    assert unknown_keys(values | {"frame_queue_sise": 3}) == ["frame_queue_sise"]
    bad = {"slam": {"tracking": {"iterationz": 3}}, "frame_queue_size": "many", "topics": {"pose": {"depth": 0}},
           "initial_pose": "0 0 0 0 0 0 0", "sync_slop": -1.0, "nice": 20}
    for key, value in bad.items():
        write_params_file(tmp_path / "bad.yaml", {"tracking_node": {key: value}})
        with pytest.raises(ConfigError):
            config_from_params_file(tmp_path / "bad.yaml", "tracking_node")
    write_params_file(tmp_path / "bad.yaml", {"mapping_node": {"map_bounds": "0 0 0 1 1"}})
    with pytest.raises(ConfigError, match="map_bounds"):
        config_from_params_file(tmp_path / "bad.yaml", "mapping_node")


@pytest.mark.parametrize("policy", ["thin", "oldest"])
def test_full_frame_queue_drops_evenly(policy):
    """The tracking node's full frame queue: "thin" drops every other frame (what is tracked
    stays evenly spaced), "oldest" the oldest; each drop counted under its reason."""
    import logging
    from collections import deque

    from nis_slam_ros.node_config import TrackingNodeConfig
    from nis_slam_ros.node_runtime import DropCounter
    from nis_slam_ros.sync import SyncedFrame
    from nis_slam_ros.tracking_node import TrackingNode

    front = types.SimpleNamespace(behind=True, have_map=True, keyframe_sent=True, unmapped=deque([5]))
    node = types.SimpleNamespace(cfg=TrackingNodeConfig(queue_overflow=policy), front=front,
                                 counter=DropCounter(logging.getLogger("test")),
                                 frames=deque((0.0, SyncedFrame(stamp, {}, {})) for stamp in range(10)))
    TrackingNode._overflow(node)
    left = [f.stamp_ns for _, f in node.frames]
    assert left == ([1, 3, 5, 7, 9] if policy == "thin" else list(range(1, 10)))
    assert node.counter.snapshot()["drops"] == {"waiting_for_map": 10 - len(left)}


def test_mapper_state_round_trip(tmp_path, scene_bag):
    """The mapping node's checkpoint restores the map, Adam moments, ray database and poses;
    a broken file or another map layout is refused with a clear error."""
    import torch

    from nis_slam_core.config import config_from_dict
    from nis_slam_core.mapping import KeyframeInput, Mapper
    from nis_slam_core.mapper_state import load_mapper_state, save_mapper_state

    seq, _, stamps = scene_bag
    cfg = config_from_dict(tiny_slam() | {"mapping": tiny_slam()["mapping"] | {"first_frame_iterations": 5,
                                                                               "iterations": 3},
                                          "loss": {"sdf_distance": "normal"}})  # + distance factors
    mapper = Mapper(cfg, seq.intrinsics, N_CLASSES)
    sem = np.full((15, 20, N_CLASSES), 1.0 / N_CLASSES, np.float32)
    for i in (0, 3, 6):
        f = seq[i]
        mapper.add_keyframe(KeyframeInput(i, f.color, f.depth, f.pose_gt, sem if i else None, sem if i == 6 else None))
        mapper.optimize()
    path = tmp_path / "state.npz"
    save_mapper_state(path, mapper, dict(zip(range(16), stamps)))
    restored, restored_stamps = load_mapper_state(path, cfg)
    assert restored.frame_indices == [0, 3, 6] and restored_stamps == {0: stamps[0], 3: stamps[3], 6: stamps[6]}
    assert restored.version == mapper.version
    np.testing.assert_array_equal(restored.snapshot().data, mapper.snapshot().data)
    np.testing.assert_allclose(restored.keyframe_poses(), mapper.keyframe_poses(), atol=1e-12)
    np.testing.assert_array_equal(restored.mesh_bounds(), mapper.mesh_bounds())
    for name in ("u", "v", "color", "depth", "scale"):
        for a, b in zip(getattr(restored.db, name), getattr(mapper.db, name)):
            assert torch.equal(a, b)
    assert [s is None for s in restored.db.sem] == [True, False, False]
    assert [f is None for f in restored.db.fused] == [True, True, False]
    for p, q in zip(restored.optimizer.param_groups[0]["params"], mapper.optimizer.param_groups[0]["params"]):
        a, b = restored.optimizer.state[p], mapper.optimizer.state[q]
        assert float(a["step"]) == float(b["step"]) and torch.equal(a["exp_avg_sq"], b["exp_avg_sq"])
    restored.optimize()  # it goes on mapping
    assert restored.version == mapper.version + 1
    assert all(torch.isfinite(t).all() for t in restored.model.parameters())

    other = config_from_dict(tiny_slam() | {"encoding": {"log2_hashmap_size": 11, "n_levels": 8}})
    with pytest.raises(ValueError, match="layout"):
        load_mapper_state(path, other)
    (tmp_path / "broken.npz").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ValueError, match="not a mapper state file"):
        load_mapper_state(tmp_path / "broken.npz", cfg)


def test_ros2_launch_file_builds_the_node_system(tmp_path):
    """nis_slam.launch.py with stand-ins for launch / launch_ros: three nodes with the params
    file and the project's DDS environment, and the player when a bag is given."""
    recorded: dict[str, list] = {"nodes": [], "processes": [], "arguments": []}

    class Action:
        def __init__(self, *args, **kwargs):
            self.args, self.kwargs = args, kwargs

    class Node(Action):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            recorded["nodes"].append(kwargs)

    class ExecuteProcess(Action):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            recorded["processes"].append(kwargs)

    class DeclareLaunchArgument(Action):
        def __init__(self, name, **kwargs):
            super().__init__(name, **kwargs)
            recorded["arguments"].append(name)

    class OpaqueFunction(Action):
        def __init__(self, function):
            super().__init__(function=function)
            self.function = function

    class Context:
        launch_configurations = {"params_file": str(tmp_path / "p.yaml"), "bag": "/data/bag", "rate": "0.5",
                                 "use_segmentation": "false"}

    class LaunchDescription(list):
        pass

    stubs = {
        "launch": types.SimpleNamespace(LaunchDescription=LaunchDescription),
        "launch.actions": types.SimpleNamespace(DeclareLaunchArgument=DeclareLaunchArgument,
                                                ExecuteProcess=ExecuteProcess, OpaqueFunction=OpaqueFunction),
        "launch_ros.actions": types.SimpleNamespace(Node=Node),
    }
    (tmp_path / "p.yaml").write_text("{}\n")
    saved = {k: sys.modules.get(k) for k in [*stubs, "launch_ros"]}
    sys.modules.update(stubs)
    sys.modules["launch_ros"] = types.SimpleNamespace(actions=stubs["launch_ros.actions"])
    try:
        import importlib.util

        spec = importlib.util.spec_from_file_location("nis_slam_launch_file", REPO / "launch_scripts" /
                                                      "nis_slam.launch.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        description = module.generate_launch_description()
        opaque = [a for a in description if isinstance(a, OpaqueFunction)]
        assert len(opaque) == 1
        actions = opaque[0].function(Context())
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    assert {"params_file", "bag", "rate", "use_segmentation"} <= set(recorded["arguments"])
    assert [n["executable"] for n in recorded["nodes"]] == ["tracking_node", "mapping_node"]
    tracking, mapping = recorded["nodes"]
    assert tracking["parameters"] == [str(tmp_path / "p.yaml"), {"use_segmentation": False}]
    assert mapping["parameters"] == [str(tmp_path / "p.yaml")]
    for node in recorded["nodes"]:
        assert node["package"] == "nis_slam_ros" and node["name"] == node["executable"]
        assert node["additional_env"]["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp"
        assert node["additional_env"]["FASTDDS_DEFAULT_PROFILES_FILE"] == str(dds.PROFILE_PATH)
    (player,) = recorded["processes"]
    assert player["cmd"][:6] == [sys.executable, "-m", "nis_slam_ros.bag_cli", "play", "/data/bag", "--rate"]
    assert player["cmd"][6] == "0.5" and player["additional_env"]["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp"
    assert len(actions) == 3


# --------------------------------------------------------------------------- probe process


def run_probe(argv: list[str], node_name: str, subscribe) -> int:
    """A probe process: ``subscribe(node, emit, args)`` creates its subscriptions on a node of
    its own; every event ``emit(kind, **fields)`` is one JSON line (with its wall time) in
    --events, until SIGINT or --timeout seconds. Arguments: --events, --timeout, --prefix.

    Each time another of its subscriptions matches a publisher, the probe emits ``matched``
    with the topics matched so far: a volatile topic's messages published before the match
    never reach it (see :func:`wait_matched`)."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--prefix", default="")
    parser.add_argument("--events", required=True)
    parser.add_argument("--timeout", type=float, required=True)
    args = parser.parse_args(argv)
    dds.apply_dds_environment()
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    stop = []
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    node = rclpy.create_node(node_name)
    out = open(args.events, "a", buffering=1)

    def emit(kind: str, **fields) -> None:
        out.write(json.dumps({"type": kind, "t": time.time()} | fields) + "\n")

    deadline = time.monotonic() + args.timeout
    try:
        subscribe(node, emit, args)
        matched: set[str] = set()
        while not stop and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
            now = {s.topic_name for s in node.subscriptions if s.get_publisher_count() > 0}
            if not now <= matched:
                matched |= now
                emit("matched", topics=sorted(matched))
    finally:
        out.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def wait_matched(events: Path, topics: set[str], timeout: float, kids: Children) -> None:
    """Wait until the probe writing ``events`` has matched a publisher on every one of
    ``topics`` (start the publishing nodes first, their input after)."""
    wait_for(f"probe matched {sorted(topics)}", lambda: any(
        e["type"] == "matched" and topics <= set(e["topics"]) for e in read_events(events)), timeout, kids)


def _probe(argv: list[str]) -> int:
    """Subscribe to the node system's outputs (poses, meshes, statuses) and the colour topic;
    append each as one JSON line to --events until SIGINT or --timeout."""
    return run_probe(argv, "nis_slam_test_probe", _subscribe)


def _subscribe(node, emit, args) -> None:
    """The probe's subscriptions; ``emit(kind, **fields)`` writes one event."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import String
    from visualization_msgs.msg import Marker

    from nis_slam_msgs.msg import SemanticMesh
    from nis_slam_ros import conversions as cv
    from nis_slam_ros.bag import COLOR_TOPIC

    def on_pose(msg: PoseStamped) -> None:
        emit("pose", stamp=cv.stamp_to_ns(msg.header.stamp), frame_id=msg.header.frame_id,
             pose=cv.pose_stamped_to_matrix(msg).reshape(-1).tolist())

    def on_mesh(msg: SemanticMesh) -> None:
        mesh = cv.msg_to_semantic_mesh(msg)
        emit("mesh", vertices=mesh.num_vertices, faces=mesh.num_faces, map_version=msg.map_version,
             labels=sorted(set(mesh.labels.tolist())), class_names=list(msg.class_names))

    def on_path(msg: PathMsg) -> None:
        emit("path", poses=len(msg.poses), frame_id=msg.header.frame_id,
             stamps=[cv.stamp_to_ns(p.header.stamp) for p in msg.poses])

    def on_marker(msg: Marker) -> None:
        emit("marker", points=len(msg.points), colors=len(msg.colors), marker_type=msg.type,
             frame_id=msg.header.frame_id)

    def on_status(msg: String) -> None:
        emit("status", **json.loads(msg.data))

    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(PoseStamped, f"{args.prefix}/pose", on_pose, reliable)
    node.create_subscription(SemanticMesh, f"{args.prefix}/semantic_mesh", on_mesh, latched)
    node.create_subscription(Marker, f"{args.prefix}/semantic_mesh_marker", on_marker, latched)
    node.create_subscription(PathMsg, f"{args.prefix}/path", on_path, latched)
    node.create_subscription(String, f"{args.prefix}/status", on_status, reliable)
    node.create_subscription(Image, COLOR_TOPIC, lambda m: emit("color", stamp=cv.stamp_to_ns(m.header.stamp)),
                             QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT))
    emit("ready")


if __name__ == "__main__":
    if sys.argv[1:2] == ["probe"]:
        sys.exit(_probe(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} probe --prefix P --events FILE --timeout S")
