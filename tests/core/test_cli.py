"""`nis-slam run` / `eval` end to end on a tiny synthetic scene: every promised output file."""

import json

import numpy as np
import pytest
import yaml

from nis_slam_core.cli import build_parser, main, open_input
from nis_slam_core.eval.ate import read_tum_trajectory
from nis_slam_core.mesh import read_ply
from nis_slam_core.synthetic import generate_scene

TINY = {
    "encoding": {"log2_hashmap_size": 12},
    "mapping": {"iterations": 8, "first_frame_iterations": 40, "rays": 256, "rays_per_keyframe": 256,
                "keyframe_every": 4, "mesh_voxel_size": 0.1},
    "tracking": {"iterations": 8, "rays": 256},
    "render": {"n_uniform": 16, "n_surface": 8},
}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    generate_scene(root / "room", seed=3, n_frames=12, width=80, height=60, room_size=(4, 3.5, 2.6), progress=False)
    cfg = root / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    return root / "room", cfg


@pytest.mark.parametrize("gt_poses", [False, True])
def test_run_writes_every_output(scene, tmp_path, gt_poses):
    room, cfg = scene
    out = tmp_path / "out"
    args = ["run", str(room), "--out", str(out), "--config", str(cfg), "--max-frames", "9",
            "--labels-dir", str(room / "labels"), "--semantic-eval-frames", "2"]
    args += ["--gt-poses"] if gt_poses else []
    assert main(args) == 0
    traj = read_tum_trajectory(out / "trajectory.txt")
    assert len(traj) == 9 and np.allclose(traj.timestamps, np.arange(9) / 30.0, atol=1e-3)
    gt = read_tum_trajectory(room / "poses.txt")
    assert np.allclose(traj.poses[0], gt.poses[0], atol=1e-6)  # anchored to the first GT pose
    for name in ("mesh.ply", "semantic_mesh.ply", "map.npz", "mapper_state.npz", "keyframes.txt", "trajectory.png",
                 "config.yaml"):
        assert (out / name).is_file(), name
    # a map folder the mapping node's load_map goes on from: the mapper, its keyframes and their poses
    from nis_slam_core.config import load_config
    from nis_slam_core.mapper_state import load_mapper_state

    mapper, stamps = load_mapper_state(out / "mapper_state.npz", load_config(out / "config.yaml"))
    keyframes = read_tum_trajectory(out / "keyframes.txt")
    assert len(mapper.frame_indices) == len(keyframes) >= 2
    assert np.allclose(keyframes.timestamps, np.asarray(mapper.frame_indices) / 30.0, atol=1e-3)
    assert sorted(stamps) == list(mapper.frame_indices)
    mesh = read_ply(out / "semantic_mesh.ply")
    assert mesh.num_faces > 0 and mesh.labels.max() >= 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 9 and metrics["dropped"] == 0
    assert metrics["mesh"]["completion_ratio_percent"] > 0
    sem = metrics["semantic"]  # ground-truth labels as the 2-D input: a perfect 2-D score
    assert sem["frames"] == [0, 8] and sem["input_2d"]["miou"] == 1.0 and sem["input_2d"]["total_accuracy"] == 1.0
    assert 0.0 <= sem["field_3d"]["miou"] <= 1.0 and (out / "semantic_views.png").is_file()
    if not gt_poses:
        assert metrics["ate"]["ate_rmse_cm"] < 20.0  # a sanity bound for 8 iterations on 80x60 frames


def test_run_live_replays_in_real_time(scene, tmp_path):
    """--live: the sequence replayed at its recorded pace on the live schedule; the poses as
    they were produced go to trajectory_live.txt, the refined ones to trajectory.txt, and
    metrics.json accounts for every frame (posed, skipped, dropped)."""
    room, cfg = scene
    out = tmp_path / "out"
    assert main(["run", str(room), "--out", str(out), "--config", str(cfg), "--live", "--rate", "0.5",
                 "--labels-dir", str(room / "labels"), "--semantic-eval-frames", "0"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    live = metrics["live"]
    assert metrics["schedule"] == "live" and live["offered"] == 12
    assert live["with_pose"] + live["skipped"] + live["dropped"] == 12 and live["with_pose"] >= 4
    assert live["keyframes"] >= 1 and live["latency_ms_p50"] is not None
    published = read_tum_trajectory(out / "trajectory_live.txt")
    refined = read_tum_trajectory(out / "trajectory.txt")
    assert len(published) == len(refined) == live["with_pose"]
    np.testing.assert_allclose(published.timestamps, refined.timestamps)
    assert live["ate_as_published"]["ate_rmse_cm"] < 20.0 and (out / "mesh.ply").is_file()
    assert main(["run", str(room), "--out", str(tmp_path / "o2"), "--live", "--gt-poses"]) == 2


def test_eval_and_errors(scene, tmp_path, capsys):
    room, cfg = scene
    gt = room / "poses.txt"
    assert main(["eval", "--trajectory", str(gt), "--gt-trajectory", str(gt), "--out", str(tmp_path / "m.json")]) == 0
    assert json.loads((tmp_path / "m.json").read_text())["ate"]["ate_rmse_cm"] < 1e-6
    assert main(["run", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert main(["eval"]) == 2
    assert main(["run", str(room), "--out", str(tmp_path / "o"), "--labels-dir", str(room / "labels"),
                 "--dataset", "tum"]) == 2


def test_ctrl_c_still_writes_the_results(scene, tmp_path):
    """SIGINT mid-run (Ctrl-C): exit 130 and the trajectory so far, checkpoint and meshes are
    written, with ``interrupted`` in metrics.json, also when a second Ctrl-C comes while saving."""
    import os
    import re
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    room, _ = scene
    cfg = tmp_path / "slow.yaml"  # the keyframe after the interrupt takes seconds: the run cannot end first
    cfg.write_text(yaml.safe_dump(TINY | {"mapping": TINY["mapping"] | {"iterations": 200}}))
    out = tmp_path / "out"
    log = tmp_path / "run.log"
    repo = Path(__file__).resolve().parents[2]
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(repo), os.environ.get("PYTHONPATH", "")])}
    with log.open("w") as f:
        # started with SIGINT ignored, as a background job of a non-interactive shell (CI) is:
        # the CLI must still stop on it
        proc = subprocess.Popen([sys.executable, "-m", "nis_slam_core", "run", str(room), "--out", str(out),
                                 "--config", str(cfg)], cwd=repo, env=env, stdout=f, stderr=subprocess.STDOUT,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.monotonic() + 240
        def done() -> int:  # frames done, from tqdm's "| k/12 [" (it may skip counts)
            return max((int(k) for k in re.findall(r"\| (\d+)/12 \[", log.read_text())), default=0)

        while done() < 4:  # keyframes 0 and 4 mapped
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        while "interrupted: writing" not in log.read_text():  # a second Ctrl-C while it saves
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=120) == 130, log.read_text()
        assert "Traceback" not in log.read_text()
    finally:
        proc.kill()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and 4 <= metrics["frames"] < 12, metrics
    assert len(read_tum_trajectory(out / "trajectory.txt")) == metrics["frames"]
    for name in ("mesh.ply", "semantic_mesh.ply", "map.npz"):
        assert (out / name).is_file(), name


def test_run_undistorts_freiburg_images_unless_told_not_to(fr1_desk):
    """nis-slam run undistorts TUM fr1/fr2 images as the tracking node does (pinhole core)."""
    raw = open_input(build_parser().parse_args(["run", str(fr1_desk), "--out", "x", "--no-undistort"]))
    seq = open_input(build_parser().parse_args(["run", str(fr1_desk), "--out", "x"]))
    assert raw.intrinsics.has_distortion and not seq.intrinsics.has_distortion
    a, b = raw[0], seq[0]
    assert a.depth.shape == b.depth.shape
    assert float(np.mean(a.color != b.color)) > 0.5  # remapped pixels
    assert np.array_equal(raw.poses_gt[0], seq.poses_gt[0])


# --------------------------------------------------------------------------- the CLI contract


@pytest.fixture
def plain_tum(fr1_desk, tmp_path):
    """The fr1/desk frames in a TUM folder whose name names no Freiburg camera."""
    import shutil

    return shutil.copytree(fr1_desk, tmp_path / "my_camera_desk")


def _run_args(*argv):
    return build_parser().parse_args(["run", *map(str, argv)])


def test_intrinsics_flag_camera_file_and_no_silent_guess(plain_tum, tmp_path, caplog):
    """--intrinsics works (it crashed), a camera file beside the images is used, and a TUM
    folder naming no camera is an error unless --default-intrinsics."""
    from nis_slam_core.geometry import Intrinsics

    seq = open_input(_run_args(plain_tum, "--out", tmp_path / "o", "--intrinsics", "517.3,516.5,318.6,255.3"))
    assert seq.intrinsics == Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480)
    assert main(["run", str(plain_tum), "--out", str(tmp_path / "o")]) == 2
    assert "no camera calibration" in caplog.text and "--default-intrinsics" in caplog.text
    assert not (tmp_path / "o").exists()
    seq = open_input(_run_args(plain_tum, "--out", tmp_path / "o", "--default-intrinsics"))
    assert (seq.intrinsics.fx, seq.intrinsics.cx) == (525.0, 319.5)
    (plain_tum / "intrinsics.txt").write_text("520 521 320 240\n")
    assert open_input(_run_args(plain_tum, "--out", "x")).intrinsics == Intrinsics(520, 521, 320, 240, 640, 480)
    (plain_tum / "camera.yaml").write_text(yaml.safe_dump({  # the ROS camera_calibration layout wins
        "image_width": 640, "image_height": 480, "camera_matrix": {"data": [510, 0, 300, 0, 511, 250, 0, 0, 1]},
        "distortion_coefficients": {"data": [0.1, -0.2, 0, 0, 0]}}))
    raw = open_input(_run_args(plain_tum, "--out", "x", "--no-undistort"))
    assert raw.intrinsics == Intrinsics(510, 511, 300, 250, 640, 480, (0.1, -0.2, 0, 0, 0))
    assert not open_input(_run_args(plain_tum, "--out", "x")).intrinsics.has_distortion  # undistorted
    (plain_tum / "camera.yaml").write_text("fx: 500\nfy: 500\ncx: 320\ncy: 240\nwidth: 320\nheight: 240\n")
    assert main(["run", str(plain_tum), "--out", str(tmp_path / "o")]) == 2
    assert "the camera is for 320x240, the images are 640x480" in caplog.text


def test_bad_arguments_are_clear_errors_not_tracebacks(scene, tmp_path, capsys):
    """Exit 2 with a message for: --max-frames <= 0, --out naming a file, a non-empty --out,
    eval given folders, render --size beyond the cap."""
    from nis_slam_core.config import config_from_dict
    from nis_slam_core.model import ImplicitMap, save_checkpoint

    room, cfg = scene
    for bad in ("-1", "0"):
        with pytest.raises(SystemExit) as exc:
            main(["run", str(room), "--out", str(tmp_path / "o"), "--max-frames", bad])
        assert exc.value.code == 2 and "positive integer" in capsys.readouterr().err
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert main(["run", str(room), "--out", str(a_file)]) == 2
    used = tmp_path / "used"
    used.mkdir()
    (used / "notes.txt").write_text("mine")
    assert main(["run", str(room), "--out", str(used), "--config", str(cfg)]) == 2
    assert sorted(p.name for p in used.iterdir()) == ["notes.txt"]
    assert main(["eval", "--trajectory", str(tmp_path), "--gt-trajectory", str(room / "poses.txt")]) == 2
    assert main(["eval", "--mesh", str(tmp_path), "--gt-mesh", str(tmp_path)]) == 2
    assert main(["eval", "--trajectory", str(room / "poses.txt"), "--gt-trajectory", str(room / "poses.txt"),
                 "--out", str(tmp_path)]) == 2
    ckpt = tmp_path / "map.npz"
    model_cfg = config_from_dict({"encoding": {"log2_hashmap_size": 10, "n_levels": 4}})
    save_checkpoint(ckpt, ImplicitMap(model_cfg, np.array([[-2.0, -2, -2], [2, 2, 2]]), 3), 1,
                    extra={"intrinsics": [50.0, 50.0, 40.0, 30.0, 80, 60]})
    for size in ("100000x100000", "8193x10", "5000x5000"):
        assert main(["render", str(ckpt), "--poses", str(room / "poses.txt"), "--out", str(tmp_path / "r"),
                     "--size", size]) == 2
    assert not (tmp_path / "r").exists()
    assert "Traceback" not in capsys.readouterr().err


def _truncate_png(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])


def test_a_corrupt_frame_is_a_counted_drop_and_outputs_replace_a_previous_run(scene, tmp_path):
    """A truncated PNG at frame 5 of 10 drops that frame (counted in metrics.json) and the run
    goes on; --overwrite removes a previous run's outputs (no old file beside the new ones);
    --strict stops at the bad frame with everything so far written (exit 1)."""
    import shutil

    room, cfg = scene
    bad = shutil.copytree(room, tmp_path / "room")
    _truncate_png(sorted((bad / "rgb").glob("*.png"))[5])
    out = tmp_path / "out"
    out.mkdir()
    (out / "semantic_views.png").write_bytes(b"from an older run")
    args = ["run", str(bad), "--out", str(out), "--config", str(cfg), "--max-frames", "10",
            "--semantic-eval-frames", "0"]
    assert main(args) == 2  # not empty, no --overwrite
    assert main(args + ["--overwrite"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["unreadable"] == 1 and metrics["unreadable_frames"] == [5] and metrics["frames"] == 9
    traj = read_tum_trajectory(out / "trajectory.txt")
    assert len(traj) == 9 and not np.any(np.isclose(traj.timestamps, 5 / 30.0, atol=1e-3))
    assert not (out / "semantic_views.png").exists()
    assert not [p.name for p in out.iterdir() if "partial" in p.name]
    strict = tmp_path / "strict"
    assert main(["run", str(bad), "--out", str(strict), "--config", str(cfg), "--max-frames", "10",
                 "--semantic-eval-frames", "0", "--strict"]) == 1
    metrics = json.loads((strict / "metrics.json").read_text())
    assert metrics["frames"] == 5 and metrics["stopped"].startswith("frame 5:")
    assert len(read_tum_trajectory(strict / "trajectory.txt")) == 5 and (strict / "map.npz").is_file()
