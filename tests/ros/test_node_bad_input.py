"""Bad input to the running nodes over real DDS: every case is a clear log line and a counted
drop, and the nodes stay alive and keep answering.

The three nodes run as separate processes; a driver process (this file run as a script:
``python test_node_bad_input.py drive ...``) publishes real messages on their topics in
phases, waits on the nodes' status messages after each and prints one JSON report:

1. frames before any camera info (bounded sync queue) and more frames while the first map
   is being built (bounded frame queue);
2. every valid encoding (rgb8/bgr8/rgba8/bgra8/mono8 colour, 16UC1 mm / 32FC1 m depth):
   tracked, nothing dropped;
3. unsupported encodings, truncated data, mismatched sizes, uncalibrated / wrong-size camera
   info, duplicate and out-of-order stamps;
4. a burst at 5x the frame rate;
5. malformed map updates and keyframe poses (tracking node), malformed, stale and foreign
   keyframes (mapping node);
6. the services still answer.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
for path in (REPO, HERE):  # the driver script runs outside pytest
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

import test_nodes as helpers  # noqa: E402

FPS = 30.0
N_SCENE_FRAMES = 16


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from nis_slam_core.synthetic import generate_scene

    root = tmp_path_factory.mktemp("scene") / "scene"
    generate_scene(root, seed=helpers.SCENE_SEED, n_frames=N_SCENE_FRAMES, width=helpers.WIDTH,
                   height=helpers.HEIGHT, texture_size=64)
    return root


def _set_segmentation_input(params: Path, height: int, width: int) -> None:
    import yaml

    data = yaml.safe_load(params.read_text())
    data["segmentation_node"]["ros__parameters"] |= {"input_height": height, "input_width": width}
    params.write_text(yaml.safe_dump(data))


def test_bad_input_is_counted_and_the_nodes_keep_answering(tmp_path, scene):
    prefix = f"/nis_test_{os.getpid()}_bad"
    segmenter = helpers.tiny_segmenter(tmp_path / "onnx")
    params = helpers.write_params(
        tmp_path / "params.yaml", prefix, segmentation=None, queue=3,
        slam={"tracking": {"iterations": 3}, "mapping": {"first_frame_iterations": 20, "iterations": 3}},
        tracking={"sync_queue_size": 4, "output_root": str(tmp_path)}, mapping={"output_root": str(tmp_path)})
    seg_params = helpers.write_params(tmp_path / "seg_params.yaml", prefix, segmentation=segmenter, queue=1)
    _set_segmentation_input(seg_params, 480, 640)  # slow enough for the burst to overflow its queue
    report_path = tmp_path / "report.json"
    with helpers.Children(tmp_path, helpers.env_for(helpers.domain_id(3))) as kids:
        kids.start("segmentation", helpers.node_cmd("segmentation_node", seg_params))
        kids.start("tracking", helpers.node_cmd("tracking_node", params))
        kids.start("mapping", helpers.node_cmd("mapping_node", params))
        driver = kids.start("driver", [sys.executable, str(Path(__file__).resolve()), "drive", "--prefix", prefix,
                                       "--scene", str(scene), "--report", str(report_path), "--timeout", "150"])
        try:
            rc = driver.wait(timeout=170)
        except subprocess.TimeoutExpired:
            pytest.fail(f"driver still running after 170 s\n{kids.logs()}")
        assert rc == 0 and report_path.is_file(), kids.logs()
        alive = {name: kids.procs[name].poll() is None for name in ("segmentation", "tracking", "mapping")}
        exits = {name: kids.stop(name) for name in ("segmentation", "tracking", "mapping")}
        logs = {name: kids.log(name) for name in ("segmentation", "tracking", "mapping")}
    report = json.loads(report_path.read_text())
    assert alive == dict.fromkeys(alive, True), kids.logs()
    assert exits == dict.fromkeys(exits, 0), kids.logs()
    phases = report["phases"]

    # 1. no camera info yet: the sync's bounded queues overflow (counted); once info arrives
    # the queued frames are tracked; while the first map is built the frame queue overflows
    assert phases["no_camera_info"]["tracking_node"].get("sync_missing_camera_info", 0) >= 2
    assert phases["waiting_for_map"]["tracking_node"].get("waiting_for_map", 0) >= 1
    assert report["first_map_poses"] >= 2
    # 2. every valid encoding is tracked: a pose each, nothing dropped
    assert phases["valid_encodings"]["poses"] == len(report["valid_encodings"]) == 5
    assert phases["valid_encodings"]["tracking_node"] == {}
    # 3. each bad frame is a counted drop by reason
    bad = phases["bad_frames"]["tracking_node"]
    assert bad.get("bad_color", 0) >= 2 and bad.get("bad_depth", 0) >= 1, bad
    assert bad.get("size_mismatch", 0) >= 2 and bad.get("bad_camera_info", 0) >= 1, bad
    assert bad.get("sync_duplicate_stamp", 0) >= 2 and bad.get("sync_out_of_order", 0) >= 2, bad
    assert phases["bad_frames"]["segmentation_node"].get("bad_image", 0) >= 2
    # 4. the burst overflows the bounded queues of both image consumers (tracking's counts the
    # drops by why its queue was full: tracking itself, or the exact schedule waiting for the map
    # of its last keyframe; which one holds a burst depends on the machine's speed)
    burst = phases["burst"]["tracking_node"]
    assert burst.get("queue_overflow", 0) + burst.get("waiting_for_map", 0) >= 1, burst
    assert phases["burst"]["segmentation_node"].get("queue_overflow", 0) >= 1
    assert phases["burst"]["poses"] >= 1
    # 5. malformed maps, poses and keyframes
    maps = phases["bad_maps"]["tracking_node"]
    assert maps.get("bad_map_update", 0) >= 2 and maps.get("bad_keyframe_poses", 0) >= 1, maps
    kfs = phases["bad_keyframes"]["mapping_node"]
    assert kfs.get("bad_keyframe", 0) >= 3 and kfs.get("stale_keyframe", 0) >= 1, kfs
    assert kfs.get("camera_changed", 0) >= 1 and kfs.get("no_semantics", 0) >= 1, kfs
    # 6. still answering, never an internal error
    assert report["services"]["save_trajectory"]["success"] is True
    assert report["services"]["save_map"]["success"] is True
    assert Path(report["services"]["out"], "trajectory.txt").is_file()
    # the reset: a new map from the next frames, with versions above the old map's
    reset = report["reset"]
    assert reset["success"] is True and reset["poses"] == 3
    assert reset["mapping"]["keyframes"] >= 1 and reset["mapping"]["events"]["resets"] == 1
    assert reset["tracking"]["events"]["resets"] == 1
    assert reset["mapping"]["map_version"] > reset["version_before"] + 1
    # nobody subscribed to the meshes: none was built
    assert "meshes" not in report["final"]["mapping_node"]["events"]
    assert set(report["final"]) == {"segmentation_node", "tracking_node", "mapping_node"}
    for node, status in report["final"].items():
        assert "internal_error" not in status["drops"], (node, status)
    # clear log lines naming the reason and the running count
    assert "dropped (bad_color, 1 so far)" in logs["tracking"]
    assert "dropped (size_mismatch, 1 so far)" in logs["tracking"]
    assert "dropped (bad_image, 1 so far)" in logs["segmentation"]
    assert "dropped (bad_keyframe, 1 so far)" in logs["mapping"]
    print(json.dumps({p: {n: d for n, d in v.items() if d} for p, v in phases.items()}))


# --------------------------------------------------------------------------- driver process


def _drive(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--prefix", required=True)
    parser.add_argument("--scene", required=True)
    parser.add_argument("--report", required=True)
    parser.add_argument("--timeout", type=float, required=True)
    args = parser.parse_args(argv)
    from nis_slam_ros import dds

    dds.apply_dds_environment()
    import rclpy

    rclpy.init()
    node = rclpy.create_node("nis_slam_bad_input_driver")
    try:
        report = Driver(node, args).run()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    Path(args.report).write_text(json.dumps(report, indent=1))
    return 0


class Driver:
    NODES = ("segmentation_node", "tracking_node", "mapping_node")

    def __init__(self, node, args):
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import String

        from nis_slam_core.datasets import open_sequence
        from nis_slam_msgs.msg import Keyframe, KeyframePoses, MapUpdate
        from nis_slam_ros import bag

        self.node, self.args, self.p = node, args, args.prefix
        self.deadline = time.monotonic() + args.timeout
        self.seq = open_sequence(args.scene)
        self.frames = [self.seq[i] for i in range(len(self.seq))]
        reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.color = node.create_publisher(Image, bag.COLOR_TOPIC, reliable)
        self.depth = node.create_publisher(Image, bag.DEPTH_TOPIC, reliable)
        self.info = node.create_publisher(CameraInfo, bag.CAMERA_INFO_TOPIC, reliable)
        self.map_pub = node.create_publisher(MapUpdate, f"{self.p}/map_update", latched)
        self.poses_pub = node.create_publisher(KeyframePoses, f"{self.p}/keyframe_poses", latched)
        self.kf_pub = node.create_publisher(Keyframe, f"{self.p}/keyframe", latched)
        self.status: dict[str, dict] = {}
        self.poses = 0
        node.create_subscription(String, f"{self.p}/status", self._on_status, reliable)
        node.create_subscription(PoseStamped, f"{self.p}/pose", self._on_pose, reliable)
        self.stamp = 1_000_000_000
        self.sent = dict.fromkeys((p.topic_name for p in (self.color, self.depth, self.info)), 0)

    def _on_status(self, msg) -> None:
        data = json.loads(msg.data)
        self.status[data["node"]] = data

    def _on_pose(self, msg) -> None:
        self.poses += 1

    # -------------------------------------------------------------- helpers
    def spin(self, seconds: float) -> None:
        import rclpy

        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(self.node, timeout_sec=0.02)

    def wait(self, what: str, cond, timeout: float = 60.0) -> None:
        import rclpy

        end = min(time.monotonic() + timeout, self.deadline)
        while not cond():
            if time.monotonic() > end:
                raise TimeoutError(f"{what}: not reached; statuses {json.dumps(self.status)[:3000]}")
            rclpy.spin_once(self.node, timeout_sec=0.05)

    def drops(self) -> dict[str, dict[str, int]]:
        return {n: dict(self.status.get(n, {}).get("drops", {})) for n in self.NODES}

    def received_all(self) -> bool:
        """Whether the nodes' latest statuses count every camera message sent so far: a node
        can report idle while messages still wait in its DDS reader (a busy executor)."""
        sync = self.status.get("tracking_node", {}).get("sync", {}).get("received", {})
        seg = self.status.get("segmentation_node", {}).get("events", {}).get("received", 0)
        return seg >= self.sent[self.color.topic_name] and all(sync.get(t, 0) >= n for t, n in self.sent.items())

    def settle(self) -> None:
        """Wait until every node reports idle, with every camera message sent taken, in a
        status sent after this call."""
        seen = {n: self.status.get(n, {}).get("uptime_s", 0.0) for n in self.NODES}
        self.wait("settle", lambda: all(self.status.get(n, {}).get("uptime_s", 0.0) > seen[n] + 0.2
                                        and self.status[n].get("idle") for n in self.NODES)
                  and self.received_all(), 90)

    def phase(self, name: str, action) -> dict:
        """Drops by node and reason, and poses, caused by ``action`` (nodes idle before and after)."""
        before, poses = self.drops(), self.poses
        action()
        self.spin(0.3)
        self.settle()
        after = self.drops()
        delta = {n: {r: after[n][r] - before[n].get(r, 0) for r in after[n] if after[n][r] != before[n].get(r, 0)}
                 for n in self.NODES}
        return delta | {"poses": self.poses - poses}

    def next_stamp(self) -> int:
        self.stamp += int(1e9 / FPS)
        return self.stamp

    def send(self, i: int, stamp: int | None = None, *, color=None, depth=None, info=True, color_enc="rgb8",
             depth_enc="16UC1") -> int:
        """Colour, depth and camera info of scene frame ``i`` at ``stamp`` (or overrides)."""
        from nis_slam_ros import conversions as cv

        stamp = self.next_stamp() if stamp is None else stamp
        frame = self.frames[i % len(self.frames)]
        self.color.publish(color if color is not None else cv.rgb_to_image(frame.color, stamp, "cam", color_enc))
        self.depth.publish(depth if depth is not None else cv.depth_to_image(frame.depth, stamp, "cam", depth_enc))
        self.sent[self.color.topic_name] += 1
        self.sent[self.depth.topic_name] += 1
        if info is not None:
            self.info.publish(cv.intrinsics_to_camera_info(self.seq.intrinsics, stamp, "cam") if info is True else info)
            self.sent[self.info.topic_name] += 1
        return stamp

    # -------------------------------------------------------------- phases
    def run(self) -> dict:
        from nis_slam_ros import conversions as cv

        self.wait("nodes up", lambda: all(n in self.status for n in self.NODES)
                  and self.color.get_subscription_count() >= 2 and self.depth.get_subscription_count() >= 1
                  and self.info.get_subscription_count() >= 1 and self.map_pub.get_subscription_count() >= 1
                  and self.kf_pub.get_subscription_count() >= 1, 90)
        self.settle()
        phases = {}

        def no_camera_info():
            for i in range(6):
                self.send(i, info=None)
                self.spin(1 / FPS)

        phases["no_camera_info"] = self.phase("no_camera_info", no_camera_info)

        def waiting_for_map():
            self.send(6)  # info arrives: the queued sets match, the first becomes the first keyframe
            for i in range(7, 13):
                self.spin(1 / FPS)
                self.send(i)

        phases["waiting_for_map"] = self.phase("waiting_for_map", waiting_for_map)
        self.wait("first map", lambda: self.status["tracking_node"].get("map_version", -1) >= 1, 90)
        self.settle()
        report = {"first_map_poses": self.poses}

        valid = [("bgr8", "16UC1"), ("rgba8", "32FC1"), ("bgra8", "16UC1"), ("mono8", "32FC1"), ("rgb8", "32FC1")]

        def valid_encodings():
            for k, (color_enc, depth_enc) in enumerate(valid):
                self.send(12 + k % 4, color_enc=color_enc, depth_enc=depth_enc)
                self.spin(0.8)  # keep the 3-frame queue from overflowing

        phases["valid_encodings"] = self.phase("valid_encodings", valid_encodings)
        report["valid_encodings"] = valid

        def bad_frames():
            frame = self.frames[14]
            s = self.next_stamp()
            yuv = cv.rgb_to_image(frame.color, s, "cam")
            yuv.encoding, yuv.step = "yuv422", yuv.width * 2
            yuv.data = yuv.data[: yuv.step * yuv.height]
            self.send(14, s, color=yuv)
            self.spin(0.2)  # one at a time through the segmentation node's 1-image queue
            s = self.next_stamp()
            short = cv.rgb_to_image(frame.color, s, "cam")
            short.data = short.data[:-7]
            self.send(14, s, color=short)
            self.spin(0.2)
            s = self.next_stamp()
            d8 = cv.depth_to_image(frame.depth, s, "cam", "16UC1")
            d8.encoding, d8.step = "8UC1", d8.width
            d8.data = d8.data[: d8.step * d8.height]
            self.send(14, s, depth=d8)
            self.spin(0.2)
            s = self.next_stamp()
            self.send(14, s, depth=cv.depth_to_image(frame.depth[::2, ::2].copy(), s, "cam", "16UC1"))
            self.spin(0.2)
            s = self.next_stamp()
            big = cv.intrinsics_to_camera_info(self.seq.intrinsics.resized(160, 120), s, "cam")
            self.send(14, s, info=big)
            self.spin(0.2)
            s = self.next_stamp()
            uncalibrated = cv.intrinsics_to_camera_info(self.seq.intrinsics, s, "cam")
            uncalibrated.k = [0.0] * 9
            self.send(14, s, info=uncalibrated)
            self.spin(0.5)
            s = self.next_stamp()
            self.send(14, s)
            self.spin(0.1)
            self.send(14, s)  # duplicate stamp on every topic
            self.send(14, s - 10_000_000)  # 10 ms back: out of order
            self.spin(0.3)

        phases["bad_frames"] = self.phase("bad_frames", bad_frames)

        def burst():
            for i in range(25):
                self.send(i)
                self.spin(1 / (5 * FPS))

        phases["burst"] = self.phase("burst", burst)

        def bad_maps():
            from nis_slam_msgs.msg import KeyframePoses

            layout = cv.MapUpdateMsg(version=1000, names=["x"], offsets=[0], counts=[4], shape_dims=[4],
                                     shape_ranks=[1], data=[0.0, 1.0, 2.0, 3.0], bounds=[0.0, 0, 0, 1, 1, 1])
            self.map_pub.publish(layout)  # converts, but is not this map's layout
            self.spin(1.0)
            nan = cv.MapUpdateMsg(version=1001, names=["x"], offsets=[0], counts=[1], shape_dims=[1],
                                  shape_ranks=[1], data=[float("nan")], bounds=[0.0, 0, 0, 1, 1, 1])
            self.map_pub.publish(nan)
            self.spin(1.0)
            poses = KeyframePoses(map_version=1002, frame_indices=[0])
            poses.poses = [cv.Pose()]  # zero quaternion
            poses.poses[0].orientation.w = 0.0
            self.poses_pub.publish(poses)
            self.spin(0.5)

        phases["bad_maps"] = self.phase("bad_maps", bad_maps)

        def bad_keyframes():
            frame = self.frames[5]
            cam = self.seq.intrinsics

            def keyframe(index, **changes):
                data = cv.KeyframeData(index=index, stamp_ns=self.next_stamp(), color=frame.color,
                                       depth=frame.depth.astype(np.float32), pose=np.eye(4), intrinsics=cam)
                for k, v in changes.items():
                    setattr(data, k, v)
                return cv.keyframe_to_msg(data)

            nan_pose = keyframe(100_000)
            nan_pose.pose.position.x = float("nan")
            self.kf_pub.publish(nan_pose)
            self.kf_pub.publish(keyframe(100_001, depth=np.zeros_like(frame.depth, np.float32)))
            mismatched = keyframe(100_002)
            mismatched.depth = cv.depth_to_image(frame.depth[::2, ::2].copy())
            self.kf_pub.publish(mismatched)
            self.kf_pub.publish(keyframe(0))  # already mapped
            from nis_slam_core.geometry import Intrinsics

            other = Intrinsics(cam.fx * 1.5, cam.fy * 1.5, cam.cx, cam.cy, cam.width, cam.height)
            self.kf_pub.publish(keyframe(100_003, intrinsics=other))
            self.kf_pub.publish(keyframe(100_004, is_keyframe=False))
            self.spin(1.0)

        phases["bad_keyframes"] = self.phase("bad_keyframes", bad_keyframes)
        report["services"] = self.services()
        report["reset"] = self.reset()
        self.settle()  # fresh statuses from every node after everything above
        report["final"] = {n: self.status[n] for n in self.NODES}
        report["phases"] = phases
        return report

    def reset(self) -> dict:
        """Reset the map; the next frames start a new one (the tracking node follows)."""
        from nis_slam_msgs.srv import Reset

        before = self.status["mapping_node"]["map_version"]
        client = self.node.create_client(Reset, f"{self.p}/reset")
        self.wait("reset service", lambda: client.service_is_ready(), 30)
        future = client.call_async(Reset.Request())
        self.wait("reset answer", future.done, 60)
        poses = self.poses
        for i in range(3):
            self.send(i)
            self.spin(0.3)
        self.wait("new map", lambda: self.status["mapping_node"]["keyframes"] >= 1
                  and self.status["mapping_node"]["map_version"] > before + 1
                  and self.status["tracking_node"]["map_version"] == self.status["mapping_node"]["map_version"], 90)
        self.settle()
        return {"success": future.result().success, "message": future.result().message,
                "version_before": before, "mapping": self.status["mapping_node"],
                "tracking": self.status["tracking_node"], "poses": self.poses - poses}

    def services(self) -> dict:
        from nis_slam_msgs.srv import SaveMap

        out = Path(self.args.report).parent / "saved"
        results = {"out": str(out)}
        for name in ("save_trajectory", "save_map"):
            client = self.node.create_client(SaveMap, f"{self.p}/{name}")
            self.wait(f"{name} service", lambda: client.service_is_ready(), 30)
            future = client.call_async(SaveMap.Request(path=str(out)))
            self.wait(f"{name} answer", future.done, 60)
            results[name] = {"success": future.result().success, "message": future.result().message}
        return results


if __name__ == "__main__":
    if sys.argv[1:2] == ["drive"]:
        sys.exit(_drive(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} drive --prefix P --scene DIR --report FILE --timeout S")
