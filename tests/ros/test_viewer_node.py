"""nis-slam-view over real DDS, in a real headless Chromium.

A publisher process (this file run as a script: ``python test_viewer_node.py publish``)
plays what the nodes publish, on the default topics of a private ROS domain: camera info and
colour images, /nis_slam/pose along an arc, /nis_slam/path, a semantic mesh (a box whose
faces carry classes) and a status message. The viewer process (``python -m
nis_slam_ros.viewer``) serves Rerun's web viewer; Chromium opens it and the screenshot shows
the trajectory (orange) and the semantic mesh (class colours) in the 3-D view.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
for path in (REPO, HERE, HERE.parent):  # the publisher script runs outside pytest
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

import test_nodes as helpers  # noqa: E402

def _scene():
    """Poses [N,4,4] on an arc looking at a labelled 2 m box at the origin (z up)."""
    import trimesh

    from nis_slam_core.geometry import look_at_pose
    from nis_slam_core.mesh import SemanticMesh

    box = trimesh.creation.box(extents=(2.0, 2.0, 1.0)).subdivide().subdivide()
    labels = (np.floor(box.vertices[:, 0] + 1.0) + 2 * (box.vertices[:, 2] > 0)).astype(np.int32)
    mesh = SemanticMesh(box.vertices, box.faces, labels=labels)
    poses = [look_at_pose(np.array([4.0 * np.cos(a), 4.0 * np.sin(a), 2.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
             for a in np.linspace(0.0, 1.5, 30)]
    return np.stack(poses), mesh


def _publish(seconds: float) -> int:
    """Publish the scene on the default topics until ``seconds`` have passed."""
    from nav_msgs.msg import Path as PathMsg
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import String

    from geometry_msgs.msg import PoseStamped
    from nis_slam_core.geometry import Intrinsics
    from nis_slam_msgs.msg import SemanticMesh
    from nis_slam_ros import conversions as cv
    from nis_slam_ros import dds
    from nis_slam_ros.node_config import TrackingNodeConfig, qos_profile

    dds.apply_dds_environment()
    import rclpy

    rclpy.init()
    node = rclpy.create_node("viewer_test_publisher")
    t = TrackingNodeConfig().topics
    pubs = {name: node.create_publisher(kind, getattr(t, name).name, qos_profile(getattr(t, name)))
            for name, kind in (("color", Image), ("camera_info", CameraInfo), ("pose", PoseStamped),
                               ("path", PathMsg), ("semantic_mesh", SemanticMesh), ("status", String))}
    poses, mesh = _scene()
    camera = Intrinsics(80.0, 80.0, 39.5, 29.5, 80, 60)
    rgb = np.zeros((60, 80, 3), np.uint8)
    rgb[:, :, 2] = 200
    start = time.monotonic()
    i = 0
    while time.monotonic() - start < seconds:
        k = i % len(poses)
        stamp = 1_000_000_000 + 33_333_333 * i
        pubs["camera_info"].publish(cv.intrinsics_to_camera_info(camera, stamp, "camera"))
        pubs["color"].publish(cv.rgb_to_image(rgb, stamp, "camera"))
        pubs["pose"].publish(cv.matrix_to_pose_stamped(poses[k], stamp))
        if k == len(poses) - 1:
            path = PathMsg(header=cv.make_header(stamp, cv.MAP_FRAME))
            path.poses = [cv.matrix_to_pose_stamped(p, stamp) for p in poses]
            pubs["path"].publish(path)
            pubs["semantic_mesh"].publish(cv.semantic_mesh_to_msg(mesh, 1 + i // len(poses), stamp))
            pubs["status"].publish(String(data=json.dumps({"node": "tracking_node", "poses": i + 1})))
        i += 1
        rclpy.spin_once(node, timeout_sec=0.03)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def test_viewer_node_draws_what_the_nodes_publish(tmp_path):
    from headless_browser import HeadlessBrowser, chromium_path, rerun_view_drawn

    assert chromium_path() is not None, "chromium is not installed (apt-get install chromium)"
    port = 20000 + (os.getpid() * 13) % 20000
    with helpers.Children(tmp_path, helpers.env_for(helpers.domain_id(31))) as kids:
        viewer = kids.start("viewer", [sys.executable, "-m", "nis_slam_ros.viewer", "--port", str(port),
                                       "--image-every", "5"])
        kids.start("publisher", [sys.executable, str(Path(__file__).resolve()), "publish", "150"])
        url = helpers.wait_for("viewer URL", lambda: next(
            (json.loads(line)["viewer"] for line in kids.log("viewer").splitlines() if line.startswith('{"viewer"')),
            None), 60, kids)
        assert url.startswith(f"http://127.0.0.1:{port}/?url=")
        shot = tmp_path / "viewer_node.png"
        with HeadlessBrowser(1280, 800) as browser:
            browser.open(url)
            found = rerun_view_drawn(browser, shot, tries=40)
            title = browser.evaluate("document.title")
        assert viewer.poll() is None, kids.logs()  # still serving
        assert kids.stop("viewer") == 0, kids.logs()
    assert "rerun" in str(title).lower(), title
    assert 20 < found["trajectory"] < 0.05 * found["pixels"], found
    assert found["mesh"] > 0.01 * found["pixels"], found


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "publish":
    sys.exit(_publish(float(sys.argv[2])))


def _launch_with_viewer(tmp_path: Path, port: int, domain: int) -> tuple[helpers.Children, object, Path]:
    """A 30-frame synthetic bag and nis-slam-launch --viewer on it (returns the running launcher)."""
    from nis_slam_core.synthetic import generate_scene
    from nis_slam_ros import bag

    generate_scene(tmp_path / "scene", seed=helpers.SCENE_SEED, n_frames=30, width=helpers.WIDTH,
                   height=helpers.HEIGHT, texture_size=64)
    bag.convert_sequence(tmp_path / "scene", tmp_path / "bag", progress=False)
    params = helpers.write_params(tmp_path / "params.yaml", f"/nis_test_{os.getpid()}_view", segmentation=None,
                                  queue=34)
    out = tmp_path / "run"
    kids = helpers.Children(tmp_path, helpers.env_for(domain))
    launcher = kids.start("launcher", [sys.executable, "-m", "nis_slam_ros.launch", "--bag", str(tmp_path / "bag"),
                                       "--out", str(out), "--params", str(params), "--rate", "0.2",
                                       "--domain-id", str(domain), "--viewer", "--viewer-port", str(port)])
    return kids, launcher, out


def test_a_viewer_that_cannot_start_does_not_fail_the_run(tmp_path):
    """Its port taken: the viewer exits, the launcher says so and the run's results stand."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        kids, launcher, out = _launch_with_viewer(tmp_path, port, helpers.domain_id(37))
        with kids:
            assert launcher.wait(timeout=240) == 0, kids.logs()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ok"] is True and summary["exit_codes"]["viewer"] != 0, summary
    assert "the viewer exited with" in kids.log("launcher")


def test_launcher_viewer_serves_the_run(tmp_path):
    """nis-slam-launch --viewer: the viewer starts with the nodes on the run's domain, serves
    Rerun's page while the bag plays, is in the summary and stops cleanly with the run."""
    import urllib.request

    port = 20000 + (os.getpid() * 17) % 20000
    kids, launcher, out = _launch_with_viewer(tmp_path, port, helpers.domain_id(35))
    with kids:
        viewer_log = out / "logs" / "viewer.log"
        url = helpers.wait_for("viewer URL", lambda: viewer_log.is_file() and next(
            (json.loads(line)["viewer"] for line in viewer_log.read_text().splitlines()
             if line.startswith('{"viewer"')), None), 90, kids)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30) as page:
            served = page.status, page.read().decode("utf-8", "replace")
        assert launcher.wait(timeout=240) == 0, kids.logs() + viewer_log.read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert served[0] == 200 and "rerun" in served[1].lower()
    assert summary["viewer"] == url and summary["exit_codes"]["viewer"] == 0, summary
    assert summary["ok"] is True and len((out / "trajectory.txt").read_text().splitlines()) >= 30


def test_nis_slam_view_is_the_viewer():
    """``nis-slam view ARGS`` runs nis-slam-view with ARGS (the core CLI starts it as a program,
    it never imports ROS)."""
    import subprocess

    run = subprocess.run([sys.executable, "-c", "import sys; from nis_slam_core.cli import main; "
                          "sys.exit(main(['view', '--help']))"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and run.stdout.startswith("usage: nis-slam-view"), run.stderr
    bad = subprocess.run([sys.executable, "-c", "import sys; from nis_slam_core.cli import main; "
                          "sys.exit(main(['view', '--port', '0']))"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--port must be in 1..65534" in bad.stderr
