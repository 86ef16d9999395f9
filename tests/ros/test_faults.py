"""Faults around the node system, with real processes over real DDS: the save services write
only inside their output root, the launcher restarts killed nodes (the mapping node resuming
from its checkpoint, the tracking node re-joining the map), saves what the living nodes hold on
SIGINT, runs on a private ROS domain by default and reports a second camera stream.

Service calls come from a separate driver process (this file run as a script:
``python test_faults.py call --prefix P --calls JSON``), which prints one JSON line per call.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
for path in (REPO, HERE):  # the driver runs outside pytest
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

import test_nodes as helpers  # noqa: E402

N_FRAMES = 60  # at --rate 0.03: 67 s of playback, time to kill nodes mid-run (on a loaded machine)


@pytest.fixture(scope="module")
def long_bag(tmp_path_factory):
    """(sequence, bag folder, frame stamps ns) of a 60-frame synthetic scene."""
    from nis_slam_core.datasets import open_sequence
    from nis_slam_core.synthetic import generate_scene
    from nis_slam_ros import bag

    root = tmp_path_factory.mktemp("scene")
    generate_scene(root / "scene", seed=helpers.SCENE_SEED, n_frames=N_FRAMES, width=helpers.WIDTH,
                   height=helpers.HEIGHT, texture_size=64)
    seq = open_sequence(root / "scene")
    bag.convert_sequence(root / "scene", root / "bag", progress=False)
    return seq, root / "bag", [bag.timestamp_to_ns(t) for t in seq.timestamps]


def _calls(kids: helpers.Children, name: str, prefix: str, calls: list[dict], timeout: float = 120) -> list[dict]:
    proc = kids.start(name, [sys.executable, str(Path(__file__).resolve()), "call", "--prefix", prefix,
                             "--calls", json.dumps(calls)])
    try:
        assert proc.wait(timeout=timeout) == 0, kids.logs()
    except subprocess.TimeoutExpired:
        pytest.fail(f"service driver still running after {timeout} s\n{kids.logs()}")
    return [json.loads(line) for line in kids.log(name).splitlines() if line.startswith("{")]


def test_save_services_write_only_inside_the_output_root(tmp_path, long_bag):
    """Relative paths resolve inside output_root; '..', absolute paths outside it and symbolic
    links out are refused with a message; no chains of new folders; no overwrite unless
    asked; before the first pose / map nothing is written (a good trajectory.txt survives)."""
    _, bag_dir, _ = long_bag
    prefix = f"/nis_test_{os.getpid()}_save"
    root, outside = tmp_path / "root", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    (root / "link").symlink_to(outside)
    (root / "keep").mkdir()
    (root / "keep" / "trajectory.txt").write_text("a good trajectory\n")
    params = helpers.write_params(tmp_path / "params.yaml", prefix, segmentation=None, queue=N_FRAMES + 4,
                                  mapping={"output_root": str(root)}, tracking={"output_root": str(root)})
    with helpers.Children(tmp_path, helpers.env_for(helpers.domain_id(21))) as kids:
        kids.start("tracking", helpers.node_cmd("tracking_node", params))
        kids.start("mapping", helpers.node_cmd("mapping_node", params))
        empty = _calls(kids, "driver_empty", prefix, [
            {"service": "save_trajectory", "path": "keep", "overwrite": True},
            {"service": "save_map", "path": "empty"}])
        kids.start("player", helpers.player_cmd(bag_dir, 2.0))
        results = _calls(kids, "driver", prefix, [
            {"service": "save_map", "path": "run1", "retry_s": 90},  # until the first map exists
            {"service": "save_trajectory", "path": "run1"},
            {"service": "save_map", "path": "run1"},
            {"service": "save_map", "path": "run1", "overwrite": True},
            {"service": "save_trajectory", "path": "../escape"},
            {"service": "save_map", "path": str(outside)},
            {"service": "save_trajectory", "path": "link"},
            {"service": "save_trajectory", "path": "new/deeper/still"},
            {"service": "save_trajectory", "path": str(root / "absolute_inside")},
            {"service": "save_trajectory", "path": "keep"}], timeout=180)
    assert [r["success"] for r in empty] == [False, False], empty
    assert "no poses yet; nothing written" in empty[0]["message"] and "no map yet" in empty[1]["message"]
    assert not (root / "empty").exists()
    ok = [r["success"] for r in results]
    assert ok == [True, True, False, True, False, False, False, False, True, False], results
    assert "map.npz, mapper_state.npz, keyframes.txt, mesh.ply, semantic_mesh.ply exist(s)" in results[2]["message"]
    for r in results[4:7]:
        assert "outside the output root" in r["message"], r
    assert "does not exist (only the last folder" in results[7]["message"]
    assert "trajectory.txt exist(s)" in results[9]["message"]
    assert sorted(p.name for p in (root / "run1").iterdir()) == [
        "keyframes.txt", "map.npz", "mapper_state.npz", "mesh.ply", "semantic_mesh.ply", "trajectory.txt"]
    assert (root / "absolute_inside" / "trajectory.txt").is_file()
    assert (root / "keep" / "trajectory.txt").read_text() == "a good trajectory\n"
    assert not list(outside.iterdir()) and not (tmp_path / "escape").exists() and not (root / "new").exists()


def _launcher_children(pid: int) -> dict[str, int]:
    """{module name: pid} of the launcher's living children (a dead one not yet reaped skipped)."""
    import psutil

    found = {}
    for child in psutil.Process(pid).children():
        try:
            cmdline = child.cmdline()
        except psutil.Error:  # a zombie or gone
            continue
        found[next((a.split(".")[-1] for a in cmdline if a.startswith("nis_slam_ros.")), "?")] = child.pid
    return found


def test_launcher_restarts_killed_nodes_and_saves_the_whole_run(tmp_path, long_bag):
    """SIGKILL the mapping node, then the tracking node, mid-run: the launcher restarts both
    (mapping resumes from its checkpoint, tracking re-joins the map, the bag is played again
    from the frame after the last pose), every frame after the tracking node's restart gets a
    pose, trajectory.txt holds every frame once, summary.json / the exit code (3: recovered)
    say what happened. --bag is relative to the launcher's folder."""
    seq, bag_dir, stamps = long_bag
    prefix = f"/nis_test_{os.getpid()}_kill"
    domain = helpers.domain_id(22)
    params = helpers.write_params(tmp_path / "params.yaml", prefix, segmentation=None, queue=N_FRAMES + 4,
                                  slam={"mapping": {"keyframe_every": 4}}, tracking={"map_wait_timeout": 3.0})
    out, events = tmp_path / "run", tmp_path / "events.jsonl"
    cwd = bag_dir.parent
    with helpers.Children(tmp_path, helpers.env_for(domain)) as kids:
        kids.start("probe", helpers.probe_cmd(prefix, events, 280))
        helpers.wait_for("probe ready", lambda: any(e["type"] == "ready" for e in helpers.read_events(events)),
                         60, kids)
        with (tmp_path / "launcher.log").open("w") as log:
            launcher = subprocess.Popen([
                sys.executable, "-m", "nis_slam_ros.launch", "--bag", bag_dir.name, "--out", str(out),
                "--params", str(params), "--rate", "0.03", "--domain-id", str(domain), "--drain-timeout", "120",
                "--startup-timeout", "90"], cwd=cwd, env=kids.env, stdout=log, stderr=subprocess.STDOUT)
        kids.procs["launcher"] = launcher
        mapping_log = out / "logs" / "mapping_node.log"
        helpers.wait_for("a mapping checkpoint", lambda: mapping_log.is_file() and "checkpoint: map v"
                         in mapping_log.read_text(), 150, kids)
        os.kill(_launcher_children(launcher.pid)["mapping_node"], signal.SIGKILL)
        helpers.wait_for("mapping node resumed", lambda: "resumed from" in mapping_log.read_text(), 120, kids)
        n_poses = len(helpers.poses_by_stamp(helpers.read_events(events)))
        assert n_poses < N_FRAMES - 15, f"too late to kill the tracking node: {n_poses} poses (machine loaded?)"
        tracking = _launcher_children(launcher.pid)["tracking_node"]
        os.kill(tracking, signal.SIGKILL)
        killed_at = time.time()
        helpers.wait_for("tracking node restarted", lambda: _launcher_children(launcher.pid).get(
            "tracking_node", tracking) != tracking, 60, kids)
        try:
            rc = launcher.wait(timeout=240)
        except subprocess.TimeoutExpired:
            pytest.fail(f"launcher still running\n{kids.logs()}")
        kids.procs.pop("launcher")
        launch_log = (tmp_path / "launcher.log").read_text()
        kids.stop("probe")
    got = helpers.read_events(events)
    summary = json.loads((out / "summary.json").read_text())
    assert rc == 3, launch_log[-4000:]
    assert summary["ok"] is True and summary["restarts"] == {"mapping_node": 1, "tracking_node": 1}, summary
    assert [(f["node"], f["exit"]) for f in summary["faults"]] == [("mapping_node", -9), ("tracking_node", -9)]
    assert summary["tracking_health"]["healthy"] is True, summary["tracking_health"]
    assert len(summary["replays"]) == 1  # the bag again from the frame after the last pose published
    # the restarted tracking node gave a pose to every frame it received after it re-joined
    restarted_at = min(e["t"] for e in got if e["type"] == "status" and e.get("node") == "tracking_node"
                       and e["t"] > killed_at)
    later_colors = sorted({e["stamp"] for e in got if e["type"] == "color" and e["t"] > restarted_at + 1.0})
    later_poses = {e["stamp"] for e in got if e["type"] == "pose" and e["t"] > restarted_at}
    assert later_colors and set(later_colors) <= later_poses, (later_colors, sorted(later_poses))
    from nis_slam_core.eval.ate import read_tum_trajectory
    from nis_slam_core.model import load_checkpoint

    # the saved trajectory covers the whole run: the killed tracking node's published poses
    # before its restart, the new one's after
    traj = read_tum_trajectory(out / "trajectory.txt")
    posed = set(helpers.poses_by_stamp(got))
    assert {round(s / 1e3) for s in posed} <= set(np.round(traj.timestamps * 1e6).astype(int))
    assert summary["trajectory_sources"]["published_earlier"] > 0 and summary["trajectory_sources"]["tracking_node"] > 0
    assert np.allclose(traj.timestamps, np.array(stamps) / 1e9, atol=1e-6)  # every frame once, in order
    # the restarted node joined the running map (its poses continue the run's), no new map at initial_pose
    assert helpers.ate_cm(dict(zip(stamps, traj.poses)), seq) < helpers.ATE_BOUND_CM
    assert "joining the running map" in (out / "logs" / "tracking_node.log").read_text()
    model, meta = load_checkpoint(out / "map.npz")
    assert len(meta["extra"]["frame_indices"]) >= 3 and (out / "mesh.ply").is_file()


def _launch(tmp_path: Path, name: str, bag_dir: Path, params: Path, domain: int) -> Path:
    """``nis-slam-launch`` on the bag at 1x into ``tmp_path / name`` (exit 0 or the test fails)."""
    out = tmp_path / name
    run = subprocess.run([sys.executable, "-m", "nis_slam_ros.launch", "--bag", str(bag_dir), "--out", str(out),
                          "--params", str(params), "--rate", "1.0", "--domain-id", str(domain), "--drain-timeout",
                          "120", "--startup-timeout", "90"], cwd=helpers.REPO, env=helpers.env_for(domain),
                         capture_output=True, text=True, timeout=400)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:] + "".join(
        p.read_text()[-2000:] for p in (out / "logs").glob("*.log"))
    return out


def test_a_saved_map_is_loaded_and_tracking_localises_in_it(tmp_path, long_bag):
    """Run 1 saves its map (mapper_state.npz beside map.npz); run 2 starts from it (mapping
    parameter load_map) with the camera where run 1 began (join_pose): tracking joins the
    loaded map instead of starting one, its poses are as good, mapping goes on from the loaded
    keyframes. The load_map service: refused outside the output root or where nothing was
    saved; a good folder replaces the map (what save_map writes next holds its keyframes)."""
    from nis_slam_core.eval.ate import read_tum_trajectory
    from nis_slam_core.model import load_checkpoint

    seq, bag_dir, stamps = long_bag
    prefix = f"/nis_test_{os.getpid()}_load"
    first = _launch(tmp_path, "first", bag_dir, helpers.write_params(
        tmp_path / "first.yaml", prefix, segmentation=None, queue=N_FRAMES + 4), helpers.domain_id(32))
    assert (first / "mapper_state.npz").is_file()
    saved = load_checkpoint(first / "map.npz")[1]["extra"]["frame_indices"]
    second = _launch(tmp_path, "second", bag_dir, helpers.write_params(
        tmp_path / "second.yaml", prefix, segmentation=None, queue=N_FRAMES + 4, mapping={"load_map": str(first)},
        tracking={"join_pose": "0 0 0 0 0 0 1"}), helpers.domain_id(33))
    assert "map loaded from" in (second / "logs" / "mapping_node.log").read_text()
    assert "joining the running map" in (second / "logs" / "tracking_node.log").read_text()
    traj = read_tum_trajectory(second / "trajectory.txt")
    assert len(traj.timestamps) == N_FRAMES
    assert helpers.ate_cm(dict(zip(stamps, traj.poses)), seq) < helpers.ATE_BOUND_CM
    grown = load_checkpoint(second / "map.npz")[1]["extra"]["frame_indices"]
    assert grown[:len(saved)] == saved and len(grown) > len(saved) and grown[len(saved)] > saved[-1]

    params = helpers.write_params(tmp_path / "service.yaml", prefix, segmentation=None, queue=4,
                                  mapping={"output_root": str(tmp_path)})
    (tmp_path / "logs_only").mkdir()
    with helpers.Children(tmp_path, helpers.env_for(helpers.domain_id(34))) as kids:
        kids.start("mapping", helpers.node_cmd("mapping_node", params))
        results = _calls(kids, "driver", prefix, [
            {"service": "load_map", "path": "../.."},
            {"service": "load_map", "path": "nothing_here"},
            {"service": "load_map", "path": "logs_only"},
            {"service": "load_map", "path": "first"},
            {"service": "save_map", "path": "copy"}])
    assert [r["success"] for r in results] == [False, False, False, True, True], results
    assert "outside the output root" in results[0]["message"] and "does not exist" in results[1]["message"]
    assert "no mapper_state.npz" in results[2]["message"] and "map loaded from" in results[3]["message"]
    assert load_checkpoint(tmp_path / "copy" / "map.npz")[1]["extra"]["frame_indices"] == saved


def test_sigint_saves_what_the_nodes_hold_on_a_private_domain(tmp_path, long_bag):
    """SIGINT to the launcher mid-run: trajectory, map and meshes are saved, exit 130,
    summary.json says interrupted. Without --domain-id it runs on a private domain, so a
    second player on the environment's domain does not reach its nodes."""
    _, bag_dir, _ = long_bag
    prefix = f"/nis_test_{os.getpid()}_int"
    env_domain = helpers.domain_id(23)
    params = helpers.write_params(tmp_path / "params.yaml", prefix, segmentation=None, queue=N_FRAMES + 4)
    out = tmp_path / "run"
    with helpers.Children(tmp_path, helpers.env_for(env_domain)) as kids:
        kids.start("intruder", [sys.executable, "-m", "nis_slam_ros.bag_cli", "play", str(bag_dir), "--loop",
                                "--rate", "0.5"])
        launcher = kids.start("launcher", [
            sys.executable, "-m", "nis_slam_ros.launch", "--bag", str(bag_dir), "--out", str(out), "--params",
            str(params), "--rate", "0.1", "--startup-timeout", "90"])
        mapping_log = out / "logs" / "mapping_node.log"
        helpers.wait_for("a mapping checkpoint", lambda: mapping_log.is_file() and "checkpoint: map v"
                         in mapping_log.read_text(), 150, kids)
        launcher.send_signal(signal.SIGINT)
        try:
            rc = launcher.wait(timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail(f"launcher still running\n{kids.logs()}")
        log = kids.log("launcher")
    summary = json.loads((out / "summary.json").read_text())
    assert rc == 130, log[-4000:]
    assert summary["interrupted"] is True and summary["domain_id"] != env_domain
    assert summary["save_trajectory"].startswith("wrote ") and " written to " in summary["save_map"], summary
    for name in ("trajectory.txt", "map.npz", "mesh.ply", "semantic_mesh.ply", "keyframes.txt"):
        assert (out / name).is_file(), name
    health = summary["tracking_health"]
    assert health["camera_publishers"] == 1 and health["stamps_backwards"] == 0, health


def test_a_node_that_may_not_restart_still_leaves_the_others_results(tmp_path, long_bag):
    """--max-restarts 0 and the mapping node killed mid-run: the living tracking node's
    trajectory is saved, the map cannot be, exit 1 and summary.json name the fault."""
    _, bag_dir, _ = long_bag
    prefix = f"/nis_test_{os.getpid()}_norestart"
    params = helpers.write_params(tmp_path / "params.yaml", prefix, segmentation=None, queue=N_FRAMES + 4,
                                  tracking={"map_wait_timeout": 3.0})
    out = tmp_path / "run"
    with helpers.Children(tmp_path, helpers.env_for(helpers.domain_id(25))) as kids:
        launcher = kids.start("launcher", [
            sys.executable, "-m", "nis_slam_ros.launch", "--bag", str(bag_dir), "--out", str(out), "--params",
            str(params), "--rate", "0.1", "--max-restarts", "0", "--startup-timeout", "90"])
        mapping_log = out / "logs" / "mapping_node.log"
        helpers.wait_for("a mapping checkpoint", lambda: mapping_log.is_file() and "checkpoint: map v"
                         in mapping_log.read_text(), 150, kids)
        os.kill(_launcher_children(launcher.pid)["mapping_node"], signal.SIGKILL)
        try:
            rc = launcher.wait(timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail(f"launcher still running\n{kids.logs()}")
        log = kids.log("launcher")
    summary = json.loads((out / "summary.json").read_text())
    assert rc == 1 and summary["ok"] is False, log[-4000:]
    assert [(f["node"], f["exit"]) for f in summary["faults"]] == [("mapping_node", -9)] and summary["restarts"] == {}
    assert summary["save_trajectory"].startswith("wrote ") and (out / "trajectory.txt").is_file()
    assert summary["save_map"] == "mapping_node is not running: nothing saved" and not (out / "map.npz").exists()


def test_a_second_camera_stream_makes_the_run_unhealthy(tmp_path, long_bag):
    """--shared-domain with a second player of the same bag on that domain: the mixed
    stamps and the second publisher are reported, ok is false, exit 1."""
    _, bag_dir, _ = long_bag
    prefix = f"/nis_test_{os.getpid()}_mix"
    domain = helpers.domain_id(24)
    params = helpers.write_params(tmp_path / "params.yaml", prefix, segmentation=None, queue=2 * N_FRAMES)
    out = tmp_path / "run"
    with helpers.Children(tmp_path, helpers.env_for(domain)) as kids:
        kids.start("intruder", helpers.player_cmd(bag_dir, 0.5, "--loop", "--wait-timeout", "200"))
        launcher = kids.start("launcher", [
            sys.executable, "-m", "nis_slam_ros.launch", "--bag", str(bag_dir), "--out", str(out), "--params",
            str(params), "--rate", "0.5", "--shared-domain", "--startup-timeout", "90", "--drain-timeout", "20"])
        try:
            rc = launcher.wait(timeout=240)
        except subprocess.TimeoutExpired:
            pytest.fail(f"launcher still running\n{kids.logs()}")
    summary = json.loads((out / "summary.json").read_text())
    health = summary["tracking_health"]
    assert rc == 1 and summary["ok"] is False, kids.logs()
    assert summary["domain_id"] == domain
    assert health["healthy"] is False and health["camera_publishers"] == 2 and health["stamps_backwards"] > 0, health


def test_launcher_argument_errors_exit_2(tmp_path, long_bag):
    _, bag_dir, _ = long_bag
    for extra, message in ((["--domain-id", "999"], "ROS domain ids are 0..232"),
                           (["--domain-id", "7", "--shared-domain"], "not allowed with argument")):
        result = subprocess.run([sys.executable, "-m", "nis_slam_ros.launch", "--bag", str(bag_dir), "--out",
                                 str(tmp_path / "o"), *extra], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr, result.stderr
    (tmp_path / "file").write_text("x")
    result = subprocess.run([sys.executable, "-m", "nis_slam_ros.launch", "--bag", str(bag_dir), "--out",
                             str(tmp_path / "file")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "is a file, expected a folder" in result.stderr, result.stderr


def test_private_domains_are_exclusive(tmp_path):
    from nis_slam_ros.launch import reserve_private_domain

    first, lock = reserve_private_domain(avoid=None, lock_dir=tmp_path)
    second, lock2 = reserve_private_domain(avoid=first + 1, lock_dir=tmp_path)
    assert second not in (first, first + 1)
    lock.close()
    again, lock3 = reserve_private_domain(avoid=None, lock_dir=tmp_path)
    assert again == first  # released with its lock file
    lock2.close()
    lock3.close()


# --------------------------------------------------------------------------- the driver


def _call(argv: list[str]) -> int:
    """Call the save / load services named in --calls in order; one JSON line per answer."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--prefix", required=True)
    parser.add_argument("--calls", required=True)
    args = parser.parse_args(argv)
    from nis_slam_ros import dds

    dds.apply_dds_environment()
    import rclpy
    from nis_slam_msgs.srv import LoadMap, SaveMap

    rclpy.init()
    node = rclpy.create_node("nis_test_service_driver")
    try:
        for call in json.loads(args.calls):
            loads = call["service"] == "load_map"
            client = node.create_client(LoadMap if loads else SaveMap, f"{args.prefix}/{call['service']}")
            if not client.wait_for_service(timeout_sec=60):
                print(json.dumps({"success": False, "message": "service not available"}), flush=True)
                return 1
            deadline = time.monotonic() + call.get("retry_s", 0)
            while True:
                future = client.call_async(LoadMap.Request(path=call["path"]) if loads else SaveMap.Request(
                    path=call["path"], overwrite=call.get("overwrite", False)))
                rclpy.spin_until_future_complete(node, future, timeout_sec=60)
                result = future.result()
                if result is None or result.success or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            print(json.dumps({"success": bool(result and result.success),
                              "message": result.message if result else "no answer"}), flush=True)
            node.destroy_client(client)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["call"]:
        sys.exit(_call(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} call --prefix P --calls JSON")
