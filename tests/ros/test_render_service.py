"""The mapping node's RenderView service over real DDS, between real processes.

The mapping node runs alone; a driver process (this file run as a script: ``python
test_render_service.py drive ...``) asks for a view before any map exists, publishes four
keyframes of a tiny synthetic scene (80x60 pixels, ground-truth poses and classes), waits
until they are mapped, then asks for the 40x30 central crop of keyframe ``VIEW_FRAME`` (same
focal lengths, principal point shifted), for a set of invalid views, and once more for the
valid one. It saves every response (images decoded) and the node's last status; the test
checks the rendered depth, colour and classes against the scene's ground truth, that every
invalid request got ``success = false`` with its reason and a counted drop, and that the node
kept answering.
"""

from __future__ import annotations

import argparse
import json
import math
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

KEYFRAMES = (0, 5, 10, 15)
VIEW_FRAME = 10
CROP = (20, 15, 40, 30)  # u0, v0, width, height of the requested view inside the 80x60 frame
MAX_PIXELS = 80 * 60  # the node's render_max_pixels in this test
N_SCENE_CLASSES = 11  # nis_slam_core.synthetic.classes.CLASSES
# Measured with this map (30 + 3 x 10 BA iterations): median |depth error| 1.0 cm, 77 % of the
# pixels within 5 cm (the rest found a surface behind the true one: the floater check skips
# weak surfaces of this under-fitted map; with confirm=0, 94 %), colour median error 13/255,
# classes 77 % right.
DEPTH_MEDIAN_BOUND_M = 0.03
DEPTH_WITHIN_5CM_MIN = 0.6
COLOR_MEDIAN_BOUND = 40  # 0..255
LABEL_ACCURACY_MIN = 0.6
UNKNOWN_LABEL = 0xFFFF

#: name -> (request changes, words the refusal must contain)
INVALID = {
    "zero_quaternion": ({"q": (0.0, 0.0, 0.0, 0.0)}, "unit quaternion"),
    "scaled_quaternion": ({"q": (0.0, 0.0, 0.0, 2.0)}, "unit quaternion"),
    "nan_position": ({"t": (math.nan, 0.0, 0.0)}, "not finite"),
    "zero_fx": ({"fx": 0.0}, "focal lengths must be positive"),
    "infinite_cx": ({"cx": math.inf}, "must be finite"),
    "zero_width": ({"width": 0}, "image size must be positive"),
    "too_many_pixels": ({"width": 100, "height": 60}, "exceed render_max_pixels"),
}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from nis_slam_core.synthetic import generate_scene

    root = tmp_path_factory.mktemp("scene") / "scene"
    generate_scene(root, seed=helpers.SCENE_SEED, n_frames=max(KEYFRAMES) + 1, width=helpers.WIDTH,
                   height=helpers.HEIGHT, texture_size=64)
    return root


def test_render_view_service(tmp_path, scene):
    from nis_slam_core.datasets import open_sequence

    prefix = f"/nis_test_{os.getpid()}_render"
    params = helpers.write_params(
        tmp_path / "params.yaml", prefix, segmentation=None, queue=4,
        mapping={"render_max_pixels": MAX_PIXELS, "services": {"render_view": f"{prefix}/render_view"}},
        slam={"mapping": {"first_frame_iterations": 30}})
    report_path, images_path = tmp_path / "report.json", tmp_path / "views.npz"
    t0 = time.monotonic()
    with helpers.Children(tmp_path, helpers.env_for(helpers.domain_id(5))) as kids:
        kids.start("mapping", helpers.node_cmd("mapping_node", params))
        driver = kids.start("driver", [sys.executable, str(Path(__file__).resolve()), "drive", "--prefix", prefix,
                                       "--scene", str(scene), "--report", str(report_path), "--images",
                                       str(images_path), "--timeout", "100"])
        try:
            rc = driver.wait(timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail(f"driver still running after 120 s\n{kids.logs()}")
        assert rc == 0 and report_path.is_file(), kids.logs()
        assert kids.procs["mapping"].poll() is None, kids.logs()
        assert kids.stop("mapping") == 0, kids.logs()
        log = kids.log("mapping")
    wall = time.monotonic() - t0
    report = json.loads(report_path.read_text())
    images = np.load(images_path)

    # before the first keyframe: a clear refusal, no images
    assert report["no_map"]["success"] is False and "no map yet" in report["no_map"]["message"]
    # the rendered view: encodings and sizes of the .srv, depth and classes of the scene
    view = report["view"]
    assert view["success"] is True, view
    u0, v0, w, h = CROP
    assert view["encodings"] == ["rgb8", "32FC1", "16UC1"] and view["size"] == [w, h]
    frame = open_sequence(scene)[VIEW_FRAME]
    gt_depth = frame.depth[v0:v0 + h, u0:u0 + w]
    depth, color, labels = images["depth"], images["color"], images["labels"]
    assert depth.shape == (h, w) and color.shape == (h, w, 3) and labels.shape == (h, w)
    hit = depth > 0
    assert np.array_equal(hit, labels != UNKNOWN_LABEL)  # no surface: depth 0 and the unknown label
    valid = hit & (gt_depth > 0)
    assert valid.mean() > 0.9, valid.mean()
    err = np.abs(depth - gt_depth)[valid]
    assert np.median(err) < DEPTH_MEDIAN_BOUND_M, np.median(err)
    assert (err < 0.05).mean() > DEPTH_WITHIN_5CM_MIN, (err < 0.05).mean()
    color_err = np.abs(color.astype(int) - frame.color[v0:v0 + h, u0:u0 + w].astype(int))[valid]
    assert np.median(color_err) < COLOR_MEDIAN_BOUND, np.median(color_err)
    assert labels[hit].max() < N_SCENE_CLASSES
    accuracy = (labels == frame.labels_gt[v0:v0 + h, u0:u0 + w])[valid].mean()
    assert accuracy > LABEL_ACCURACY_MIN, accuracy
    # every invalid request: refused with its reason, counted; the node answered the next one
    for name, (_, words) in INVALID.items():
        answer = report["invalid"][name]
        assert answer["success"] is False and words in answer["message"], (name, answer)
    again = report["again"]
    assert again["success"] is True and np.array_equal(images["depth_again"], depth)
    status = report["status"]
    assert status["drops"].get("bad_render_request") == len(INVALID), status["drops"]
    assert status["events"]["render_requests"] == len(INVALID) + 3
    assert status["events"]["views_rendered"] == 2 and status["render"]["n"] == 2
    assert status["keyframes"] == len(KEYFRAMES) and "internal_error" not in status["drops"]
    assert "dropped (bad_render_request, 1 so far): bad render request: pose orientation" in log
    print(json.dumps({"render_ms": status["render"], "depth_median_cm": round(100 * float(np.median(err)), 2),
                      "within_5cm": round(float((err < 0.05).mean()), 3), "label_accuracy": round(float(accuracy), 3),
                      "mapping_step_ms": status["mapping_step"], "wall_s": round(wall, 1)}))


# --------------------------------------------------------------------------- driver process


def _request(cam, pose: np.ndarray, **changes):
    """RenderView request for the CROP of camera ``cam`` at ``pose`` [4,4], with ``changes``
    (t / q: position / quaternion xyzw; fx, fy, cx, cy, width, height)."""
    from nis_slam_msgs.srv import RenderView
    from nis_slam_ros import conversions as cv

    u0, v0, w, h = CROP
    req = RenderView.Request(pose=cv.matrix_to_pose(pose), fx=cam.fx, fy=cam.fy, cx=cam.cx - u0, cy=cam.cy - v0,
                             width=w, height=h)
    if "t" in changes:
        p = req.pose.position
        p.x, p.y, p.z = changes.pop("t")
    if "q" in changes:
        q = req.pose.orientation
        q.x, q.y, q.z, q.w = changes.pop("q")
    for name, value in changes.items():
        setattr(req, name, value)
    return req


def _drive(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    for name in ("--prefix", "--scene", "--report", "--images"):
        parser.add_argument(name, required=True)
    parser.add_argument("--timeout", type=float, required=True)
    args = parser.parse_args(argv)
    from nis_slam_ros import dds

    dds.apply_dds_environment()
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    from nis_slam_core.datasets import open_sequence
    from nis_slam_msgs.msg import Keyframe
    from nis_slam_msgs.srv import RenderView
    from nis_slam_ros import conversions as cv

    rclpy.init()
    node = rclpy.create_node("nis_slam_render_driver")
    deadline = time.monotonic() + args.timeout
    status: dict = {}

    def on_status(msg) -> None:
        data = json.loads(msg.data)
        if data["node"] == "mapping_node":
            status.clear()
            status.update(data)

    def wait(what: str, cond, timeout: float = 60.0) -> None:
        end = min(time.monotonic() + timeout, deadline)
        while not cond():
            if time.monotonic() > end:
                raise TimeoutError(f"{what}: not reached; status {json.dumps(status)[:2000]}")
            rclpy.spin_once(node, timeout_sec=0.05)

    def call(request) -> RenderView.Response:
        future = client.call_async(request)
        wait("render answer", future.done)
        return future.result()

    try:
        node.create_subscription(String, f"{args.prefix}/status", on_status,
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        kf_pub = node.create_publisher(Keyframe, f"{args.prefix}/keyframe", QoSProfile(
            depth=len(KEYFRAMES), reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        client = node.create_client(RenderView, f"{args.prefix}/render_view")
        wait("mapping node up", lambda: client.service_is_ready() and status and kf_pub.get_subscription_count())
        seq = open_sequence(args.scene)
        cam, view_pose = seq.intrinsics, seq[VIEW_FRAME].pose_gt
        report: dict = {}
        answer = call(_request(cam, view_pose))
        report["no_map"] = {"success": answer.success, "message": answer.message}
        for i in KEYFRAMES:
            f = seq[i]
            kf_pub.publish(cv.keyframe_to_msg(cv.KeyframeData(
                index=i, stamp_ns=1_000_000_000 + i * 33_000_000, color=f.color, depth=f.depth, pose=f.pose_gt,
                intrinsics=cam, num_classes=N_SCENE_CLASSES, labels=f.labels_gt.astype(np.uint16))))
        wait("keyframes mapped", lambda: status.get("keyframes") == len(KEYFRAMES) and status.get("idle"), 90)
        answer = call(_request(cam, view_pose))
        images = {}
        if answer.success:
            images = {"color": cv.image_to_rgb(answer.color), "depth": cv.image_to_depth(answer.depth),
                      "labels": np.frombuffer(bytes(answer.labels.data), "<u2").reshape(answer.labels.height,
                                                                                       answer.labels.width)}
        report["view"] = {"success": answer.success, "message": answer.message,
                          "encodings": [answer.color.encoding, answer.depth.encoding, answer.labels.encoding],
                          "size": [answer.depth.width, answer.depth.height]}
        report["invalid"] = {}
        for name, (changes, _) in INVALID.items():
            answer = call(_request(cam, view_pose, **changes))
            report["invalid"][name] = {"success": answer.success, "message": answer.message}
        answer = call(_request(cam, view_pose))
        report["again"] = {"success": answer.success, "message": answer.message}
        if answer.success:
            images["depth_again"] = cv.image_to_depth(answer.depth)
        seen = status.get("uptime_s", 0.0)
        wait("fresh status", lambda: status.get("uptime_s", 0.0) > seen)
        report["status"] = dict(status)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    np.savez(args.images, **images)
    Path(args.report).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["drive"]:
        sys.exit(_drive(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} drive --prefix P --scene DIR --report FILE --images FILE --timeout S")
