"""nis-slam-bag: dataset -> rosbag2 conversion (sqlite3 and MCAP, read back with rosbags'
own CDR deserialiser), playback to a plain rclpy subscriber in another process (raw bytes
unchanged, timing), recording what the player publishes, and the CLI's errors.

The DDS tests run the CLI (``python -m nis_slam_ros.bag_cli``) and a listener (this file run
as a script: ``python test_bag.py listen ...``) as separate OS processes on a ROS domain id
unique to the test; every wait has a deadline and every child is killed in ``finally``.
"""

from __future__ import annotations

import argparse
import hashlib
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
if str(REPO) not in sys.path:  # when run as the listener script
    sys.path.insert(0, str(REPO))

from nis_slam_ros import bag, dds  # noqa: E402

TUM = REPO.parent / "shared" / "data" / "tum_fr1_desk_9frames" / "rgbd_dataset_freiburg1_desk"
TOPICS = [bag.COLOR_TOPIC, bag.DEPTH_TOPIC, bag.CAMERA_INFO_TOPIC, bag.GROUND_TRUTH_TOPIC]
N_FRAMES = 9
TOPIC_TYPES = {bag.COLOR_TOPIC: "sensor_msgs/msg/Image", bag.DEPTH_TOPIC: "sensor_msgs/msg/Image",
               bag.CAMERA_INFO_TOPIC: "sensor_msgs/msg/CameraInfo",
               bag.GROUND_TRUTH_TOPIC: "geometry_msgs/msg/PoseStamped"}
CHILD_TIMEOUT_S = 60.0

requires_tum = pytest.mark.skipif(not TUM.is_dir(), reason=f"TUM fr1 desk data absent: {TUM}")


def _sha(data) -> str:
    return hashlib.sha256(bytes(data)).hexdigest()


def _on_the_wire(raw: bytes) -> bytes:
    """CDR bytes as a DDS reader hands them over: Fast DDS pads every serialized payload
    with zeros to a multiple of 4 bytes (ros2 bag record stores the padded bytes too)."""
    return bytes(raw) + bytes(-len(raw) % 4)


def _domain_id(k: int) -> int:
    """A ROS domain id for test ``k`` of this run, outside the 1..100 test_msgs_dds uses."""
    return 101 + (os.getpid() * 7 + k) % 130


def _env(domain_id: int) -> dict[str, str]:
    env = dds.dds_environ(domain_id=domain_id)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "nis_slam_ros.bag_cli", *args]


def _read_bag(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    from rosbags.rosbag2 import Reader

    out: dict[str, list[tuple[int, bytes]]] = {}
    with Reader(path) as reader:
        for conn, stamp, data in reader.messages():
            out.setdefault(conn.topic, []).append((stamp, bytes(data)))
    return out


@pytest.fixture(scope="module")
def sequence():
    if not TUM.is_dir():
        pytest.skip(f"TUM fr1 desk data absent: {TUM}")
    from nis_slam_core.datasets import open_sequence

    return open_sequence(TUM)


@pytest.fixture(scope="module")
def frames(sequence):
    return [sequence[i] for i in range(len(sequence))]


@pytest.fixture(scope="module")
def tum_bag(tmp_path_factory, sequence):
    path = tmp_path_factory.mktemp("bags") / "tum_sqlite"
    report = bag.convert_sequence(TUM, path, storage="sqlite3", progress=False)
    return path, report


# --------------------------------------------------------------------------- convert


@requires_tum
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_convert_tum_reads_back_with_rosbags(tmp_path, sequence, frames, storage):
    from rosbags.rosbag2 import Reader

    from nis_slam_core.geometry import quat_to_rotmat

    path = tmp_path / f"tum_{storage}"
    report = bag.convert_sequence(TUM, path, storage=storage, progress=False)
    assert report.frames == N_FRAMES and report.storage == storage
    assert report.messages == dict.fromkeys(TOPICS, N_FRAMES)
    assert report.bag_bytes > N_FRAMES * 640 * 480 * 5

    store = bag.typestore()
    expected_stamps = [round(t * 1e6) * 1000 for t in sequence.timestamps]
    with Reader(path) as reader:
        assert reader.message_count == 4 * N_FRAMES
        assert reader.start_time == expected_stamps[0]
        assert {t: (i.msgtype, i.msgcount) for t, i in reader.topics.items()} == {
            bag.COLOR_TOPIC: ("sensor_msgs/msg/Image", N_FRAMES),
            bag.DEPTH_TOPIC: ("sensor_msgs/msg/Image", N_FRAMES),
            bag.CAMERA_INFO_TOPIC: ("sensor_msgs/msg/CameraInfo", N_FRAMES),
            bag.GROUND_TRUTH_TOPIC: ("geometry_msgs/msg/PoseStamped", N_FRAMES),
        }
        assert {c.topic: c.msgtype for c in reader.connections} == TOPIC_TYPES
        for conn in reader.connections:
            assert conn.digest == store.hash_rihs01(conn.msgtype)
            (qos,) = conn.ext.offered_qos_profiles
            assert qos == bag.OFFERED_QOS
        seen = {t: 0 for t in TOPICS}
        for conn, stamp, raw in reader.messages():
            i = seen[conn.topic]
            seen[conn.topic] += 1
            msg = store.deserialize_cdr(raw, conn.msgtype)
            header_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert stamp == header_ns == expected_stamps[i], conn.topic
            frame = frames[i]
            if conn.topic == bag.COLOR_TOPIC:
                assert (msg.encoding, msg.width, msg.height, msg.step) == ("rgb8", 640, 480, 1920)
                assert msg.header.frame_id == bag.CAMERA_FRAME
                np.testing.assert_array_equal(msg.data.reshape(480, 640, 3), frame.color)
            elif conn.topic == bag.DEPTH_TOPIC:
                assert (msg.encoding, msg.step, msg.is_bigendian) == ("16UC1", 1280, 0)
                mm = msg.data.view(np.uint16).reshape(480, 640)
                np.testing.assert_allclose(mm / 1000.0, frame.depth, atol=0.5e-3 + 1e-6)
                assert np.array_equal(mm == 0, frame.depth == 0)
            elif conn.topic == bag.CAMERA_INFO_TOPIC:
                k = sequence.intrinsics
                assert (msg.width, msg.height, msg.distortion_model) == (640, 480, "plumb_bob")
                np.testing.assert_array_equal(msg.k.reshape(3, 3), k.K)
                np.testing.assert_array_equal(msg.d, k.distortion)
            else:
                assert msg.header.frame_id == "map"
                p, q = msg.pose.position, msg.pose.orientation
                np.testing.assert_allclose([p.x, p.y, p.z], frame.pose_gt[:3, 3], atol=1e-12)
                np.testing.assert_allclose(quat_to_rotmat(np.array([q.x, q.y, q.z, q.w])),
                                           frame.pose_gt[:3, :3], atol=1e-9)
        assert seen == dict.fromkeys(TOPICS, N_FRAMES)

    info = bag.bag_info(path)
    assert info["storage"] == storage and info["version"] == bag.BAG_VERSION
    assert info["messages"] == 4 * N_FRAMES


@requires_tum
def test_bag_messages_synchronise_and_convert_back(tum_bag, sequence, frames):
    """What a node does with the bag's messages: rclpy-deserialise, synchronise colour, depth
    and camera info by stamp, convert to core types: every frame, equal to the dataset."""
    from rclpy.serialization import deserialize_message

    from nis_slam_ros import conversions as cv
    from nis_slam_ros.sync import ApproximateTimeSync

    path, _ = tum_bag
    sync = ApproximateTimeSync([bag.COLOR_TOPIC, bag.DEPTH_TOPIC],
                               camera_info=bag.CAMERA_INFO_TOPIC)
    matched = []
    for topic, messages in _read_bag(path).items():
        if topic == bag.GROUND_TRUTH_TOPIC:
            continue
        cls = bag.message_class(TOPIC_TYPES[topic])
        for _, raw in messages:  # topic after topic: the sync queues what waits
            msg = deserialize_message(raw, cls)
            matched += sync.add(topic, cv.stamp_to_ns(msg.header.stamp), msg)
    assert len(matched) == N_FRAMES and sync.stats()["matched"] == N_FRAMES
    assert sum(sync.stats()["dropped"].values()) == 0
    for frame, synced in zip(frames, matched):
        assert synced.spread_ns == 0
        np.testing.assert_array_equal(cv.image_to_rgb(synced.messages[bag.COLOR_TOPIC]),
                                      frame.color)
        depth = cv.image_to_depth(synced.messages[bag.DEPTH_TOPIC])
        np.testing.assert_allclose(depth, frame.depth, atol=0.5e-3 + 1e-6)
        assert cv.camera_info_to_intrinsics(synced.camera_info) == sequence.intrinsics


@requires_tum
def test_convert_options(tmp_path, frames):
    path = tmp_path / "opts"
    report = bag.convert_sequence(TUM, path, storage="mcap", intrinsics=[500, 501, 320, 240],
                                  depth_scale=2500.0, max_frames=3, kind="tum",
                                  depth_encoding="32FC1", frame_id="cam", progress=False)
    assert report.frames == 3 and report.messages[bag.COLOR_TOPIC] == 3
    store = bag.typestore()
    msgs = _read_bag(path)
    info = store.deserialize_cdr(msgs[bag.CAMERA_INFO_TOPIC][0][1], "sensor_msgs/msg/CameraInfo")
    np.testing.assert_array_equal(info.k, [500, 0, 320, 0, 501, 240, 0, 0, 1])
    assert info.header.frame_id == "cam" and not any(info.d)
    depth = store.deserialize_cdr(msgs[bag.DEPTH_TOPIC][0][1], "sensor_msgs/msg/Image")
    assert depth.encoding == "32FC1"
    metres = depth.data.view(np.float32).reshape(480, 640)
    np.testing.assert_allclose(metres, frames[0].depth * 2.0, rtol=1e-6)  # 5000 -> 2500 /m


SEVEN_SCENES = REPO.parent / "shared" / "data" / "7scenes_redkitchen_150-199_png"


@pytest.mark.skipif(not SEVEN_SCENES.is_dir(), reason=f"7-Scenes data absent: {SEVEN_SCENES}")
def test_convert_7scenes_with_four_decimal_poses(tmp_path):
    """7-Scenes poses are rigid only to ~2e-4 (few decimals in the files): they still become
    unit-quaternion ground-truth poses."""
    from nis_slam_core.datasets import open_sequence
    from nis_slam_core.geometry import quat_to_rotmat

    report = bag.convert_sequence(SEVEN_SCENES, tmp_path / "7s", storage="mcap", max_frames=2,
                                  progress=False)
    assert report.messages == dict.fromkeys(TOPICS, 2)
    pose = open_sequence(SEVEN_SCENES).poses_gt[1]
    msg = bag.typestore().deserialize_cdr(_read_bag(tmp_path / "7s")[bag.GROUND_TRUTH_TOPIC][1][1],
                                          "geometry_msgs/msg/PoseStamped")
    q = msg.pose.orientation
    np.testing.assert_allclose(quat_to_rotmat(np.array([q.x, q.y, q.z, q.w])), pose[:3, :3],
                               atol=1e-3)
    with pytest.raises(bag.BagError, match="TUM folders only"):
        bag.convert_sequence(SEVEN_SCENES, tmp_path / "x", undistort=True, progress=False)
    assert not (tmp_path / "x").exists()


@requires_tum
def test_convert_undistorted_tum_through_the_cli(tmp_path, frames):
    path = tmp_path / "undistorted"
    result = subprocess.run(_cli("convert", str(TUM), str(path), "--undistort", "--max-frames",
                                 "1", "--no-progress"), cwd=REPO, env=os.environ | {
                                     "PYTHONPATH": str(REPO)},
                            capture_output=True, text=True, timeout=CHILD_TIMEOUT_S)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1])["frames"] == 1
    store = bag.typestore()
    msgs = _read_bag(path)
    info = store.deserialize_cdr(msgs[bag.CAMERA_INFO_TOPIC][0][1], "sensor_msgs/msg/CameraInfo")
    assert not any(info.d) and info.k[0] == 517.3
    color = store.deserialize_cdr(msgs[bag.COLOR_TOPIC][0][1], "sensor_msgs/msg/Image")
    diff = np.abs(color.data.reshape(480, 640, 3).astype(int) - frames[0].color).mean()
    assert diff > 1.0  # the raw image was remapped


def test_convert_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        bag.convert_sequence(tmp_path / "nothing", tmp_path / "out", progress=False)
    with pytest.raises(bag.BagError, match="storage"):
        bag.convert_sequence(tmp_path, tmp_path / "out", storage="rosbag1", progress=False)
    with pytest.raises(bag.BagError, match="max_frames"):
        bag.convert_sequence(tmp_path, tmp_path / "out", max_frames=0, progress=False)
    assert not (tmp_path / "out").exists()
    with pytest.raises(bag.BagError, match=">= 0"):
        bag.timestamp_to_ns(-1.0)
    assert bag.timestamp_to_ns(1305031452.791720) == 1305031452791720000


@requires_tum
def test_convert_refuses_an_existing_bag_and_leaves_no_partial_bag(tmp_path):
    (tmp_path / "exists").mkdir()
    with pytest.raises(bag.BagError, match="exists already"):
        bag.convert_sequence(TUM, tmp_path / "exists", progress=False)
    with pytest.raises(bag.BagError, match="fx,fy,cx,cy"):
        bag.convert_sequence(TUM, tmp_path / "bad", intrinsics=[1, 2, 3], progress=False)
    with pytest.raises(ValueError, match="focal"):  # zero focal length: Intrinsics refuses
        bag.convert_sequence(TUM, tmp_path / "bad", intrinsics=[0, 1, 2, 3], progress=False)
    assert not (tmp_path / "bad").exists()


def test_message_types_and_qos_mapping(tmp_path):
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    from rosbags.interfaces import QosDurability, QosReliability

    assert bag.message_class("sensor_msgs/msg/Image").__name__ == "Image"
    with pytest.raises(bag.BagError, match="not installed"):
        bag.message_class("no_such_pkg/msg/Thing")
    with pytest.raises(bag.BagError, match="not a message type"):
        bag.message_class("sensor_msgs/Image")

    store = bag.typestore()
    bag._ensure_type(store, "nis_slam_msgs/msg/Keyframe")
    from nis_slam_msgs.msg import Keyframe

    assert store.hash_rihs01("nis_slam_msgs/msg/Keyframe") == _rosidl_hash(Keyframe)
    with pytest.raises(bag.BagError, match="no message definition"):
        bag._ensure_type(store, "nis_slam_msgs/msg/Missing", prefixes=[str(tmp_path)])

    profile = bag._rclpy_qos(bag.OFFERED_QOS._replace(
        reliability=QosReliability.BEST_EFFORT, durability=QosDurability.TRANSIENT_LOCAL,
        depth=3))
    assert profile.reliability == ReliabilityPolicy.BEST_EFFORT
    assert profile.durability == DurabilityPolicy.TRANSIENT_LOCAL and profile.depth == 3
    sub = bag._subscription_qos([bag.OFFERED_QOS, bag.OFFERED_QOS._replace(
        reliability=QosReliability.BEST_EFFORT)])
    assert sub.reliability == ReliabilityPolicy.BEST_EFFORT
    assert sub.durability == DurabilityPolicy.VOLATILE


def _rosidl_hash(msg_type) -> str:
    """The type hash rosidl generated for ``msg_type`` (from its installed .json)."""
    pkg, name = msg_type.__module__.split(".")[0], msg_type.__name__
    prefix = next(p for p in os.environ["AMENT_PREFIX_PATH"].split(os.pathsep)
                  if (Path(p) / "share" / pkg / "msg" / f"{name}.json").is_file())
    data = json.loads((Path(prefix) / "share" / pkg / "msg" / f"{name}.json").read_text())
    return data["type_hashes"][0]["hash_string"]


# --------------------------------------------------------------------------- DDS helpers


class _Children:
    """Subprocesses with their output in files; all killed on exit."""

    def __init__(self, tmp_path: Path, env: dict[str, str]):
        self.tmp, self.env, self.procs = tmp_path, env, {}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        out = (self.tmp / f"{name}.out").open("w")
        err = (self.tmp / f"{name}.err").open("w")
        proc = subprocess.Popen(argv, cwd=REPO, env=self.env, stdin=subprocess.DEVNULL,
                                stdout=out, stderr=err)
        self.procs[name] = (proc, out, err)
        return proc

    def wait(self, name: str, timeout: float = CHILD_TIMEOUT_S) -> tuple[int, dict | None, str]:
        """(exit code, the JSON report on the last stdout line or None, stderr)."""
        proc, out, err = self.procs[name]
        proc.wait(timeout=timeout)
        out.close()
        err.close()
        text = (self.tmp / f"{name}.out").read_text().strip().splitlines()
        report = json.loads(text[-1]) if text else None
        return proc.returncode, report, (self.tmp / f"{name}.err").read_text()

    def wait_for_line(self, name: str, needle: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        path = self.tmp / f"{name}.err"
        while needle not in path.read_text():
            proc = self.procs[name][0]
            assert proc.poll() is None, f"{name} exited early:\n{path.read_text()}"
            assert time.monotonic() < deadline, f"{name}: no {needle!r}:\n{path.read_text()}"
            time.sleep(0.05)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for proc, out, err in self.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
            out.close()
            err.close()


def _listener(topics, expect: int, timeout: float, out_extra=()) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), "listen", "--expect", str(expect),
            "--timeout", str(timeout), "--topics", *topics, *out_extra]


def _expected_decoded(frames) -> dict[str, list[str]]:
    """sha256 of the arrays a subscriber should decode: the dataset's colour exactly, its
    depth after the converter's 16UC1 millimetre rounding."""
    from nis_slam_ros import conversions as cv

    out = {bag.COLOR_TOPIC: [], bag.DEPTH_TOPIC: []}
    for frame in frames:
        out[bag.COLOR_TOPIC].append(_sha(frame.color.tobytes()))
        depth = cv.image_to_depth(cv.depth_to_image(frame.depth, encoding="16UC1"))
        out[bag.DEPTH_TOPIC].append(_sha(depth.tobytes()))
    return out


# --------------------------------------------------------------------------- play


@requires_tum
def test_play_delivers_every_frame_unchanged_on_schedule(tmp_path, tum_bag, frames):
    path, _ = tum_bag
    recorded = _read_bag(path)
    rate = 1.0
    with _Children(tmp_path, _env(_domain_id(1))) as kids:
        kids.start("listener", _listener(TOPICS, N_FRAMES, 40.0))
        kids.start("player", _cli("play", str(path), "--rate", str(rate), "--ack-timeout", "1",
                                  "--wait-for-subscribers", "1", "--wait-timeout", "30"))
        rc_play, play, play_err = kids.wait("player")
        rc_listen, heard, listen_err = kids.wait("listener")
    assert rc_play == 0, play_err
    assert rc_listen == 0, listen_err
    assert play["published"] == dict.fromkeys(TOPICS, N_FRAMES) and play["loops"] == 1
    assert not play["stopped"]

    expected = _expected_decoded(frames)
    for topic in TOPICS:
        got = heard["messages"][topic]
        assert len(got) == N_FRAMES, topic
        # Byte for byte what the bag holds (plus DDS alignment padding), in order.
        assert [m["raw_sha"] for m in got] == [_sha(_on_the_wire(raw))
                                               for _, raw in recorded[topic]]
        assert [m["stamp_ns"] for m in got] == [s for s, _ in recorded[topic]]
        if topic in expected:
            assert [m["decoded_sha"] for m in got] == expected[topic], topic

    # Timing: receive times follow the recorded stamps divided by the rate.
    colour = heard["messages"][bag.COLOR_TOPIC]
    stamps = np.array([m["stamp_ns"] for m in colour], dtype=np.float64) / 1e9
    recv = np.array([m["recv_ns"] for m in colour], dtype=np.float64) / 1e9
    error_ms = 1e3 * ((recv - recv[0]) - (stamps - stamps[0]) / rate)
    # The very first sample takes ~10 ms longer to arrive (shared-memory set-up): judge the
    # schedule by the jitter around the median offset, and the rate by the slope. Robust to
    # one scheduling hiccup on a loaded 2-core machine, not to a wrong rate (which would be
    # off by up to the bag's duration, 270 ms).
    jitter_ms = error_ms - np.median(error_ms)
    slope = np.polyfit(stamps - stamps[0], recv - recv[0], 1)[0]
    assert abs(slope * rate - 1.0) < 0.15, (slope, error_ms)
    assert np.median(np.abs(jitter_ms)) < 10.0, error_ms
    assert play["lateness_ms_mean"] < 15.0
    print(json.dumps({"play_rate": rate,
                      "recv_jitter_ms_max": round(float(np.abs(jitter_ms).max()), 2),
                      "recv_error_vs_first_ms_max": round(float(np.abs(error_ms).max()), 2),
                      "player_lateness_ms_mean": round(play["lateness_ms_mean"], 3),
                      "player_lateness_ms_max": round(play["lateness_ms_max"], 3)}))


@requires_tum
def test_play_loop_offset_topics_and_sigterm(tmp_path, tum_bag):
    path, _ = tum_bag
    recorded = _read_bag(path)[bag.COLOR_TOPIC]
    offset = 0.1
    kept = [(s, raw) for s, raw in recorded if s >= recorded[0][0] + offset * 1e9]
    assert 0 < len(kept) < N_FRAMES
    expect = 2 * len(kept) + 1  # more than two passes: the loop really restarts
    with _Children(tmp_path, _env(_domain_id(2))) as kids:
        kids.start("listener", _listener([bag.COLOR_TOPIC], expect, 40.0))
        player = kids.start("player", _cli(
            "play", str(path), "--loop", "--rate", "4", "--start-offset", str(offset),
            "--topics", bag.COLOR_TOPIC, "--wait-for-subscribers", "1", "--wait-timeout", "30"))
        rc_listen, heard, listen_err = kids.wait("listener")
        assert player.poll() is None, "a looping player must still be running"
        player.send_signal(signal.SIGTERM)
        rc_play, play, play_err = kids.wait("player", timeout=15)
    assert rc_listen == 0, listen_err
    assert rc_play == 130, play_err
    assert play["stopped"] and play["loops"] >= 3
    assert list(play["published"]) == [bag.COLOR_TOPIC]
    got = heard["messages"][bag.COLOR_TOPIC][:expect]
    want = [_sha(_on_the_wire(raw)) for _, raw in kept]
    assert [m["raw_sha"] for m in got] == (want * 3)[:expect]


def test_play_errors(tmp_path, tum_bag):
    path, _ = tum_bag
    with pytest.raises(bag.BagError, match=r"topics not in the bag: \['/not/there'\]"):
        bag.play_bag(path, topics=["/not/there"])
    with pytest.raises(bag.BagError, match="rate must be a positive number"):
        bag.play_bag(path, rate=0.0)
    with pytest.raises(bag.BagError, match="start offset and delay"):
        bag.play_bag(path, start_offset=-1.0)
    with pytest.raises(bag.BagError, match="delay"):
        bag.play_bag(path, delay=-1.0)
    with pytest.raises(bag.BagError, match="duration must be a positive number"):
        bag.play_bag(path, duration=0.0)
    with pytest.raises(FileNotFoundError):
        bag.play_bag(tmp_path / "missing")
    # Through the CLI: nobody subscribes, so the wait times out with exit status 1.
    t0 = time.monotonic()
    result = subprocess.run(_cli("play", str(path), "--wait-for-subscribers", "1",
                                 "--wait-timeout", "0.5"), cwd=REPO, env=_env(_domain_id(3)),
                            capture_output=True, text=True, timeout=CHILD_TIMEOUT_S)
    assert result.returncode == 1 and "fewer than 1 subscriber(s)" in result.stderr
    assert result.stdout == "" and time.monotonic() - t0 < 20


def _overwrite_middle(path: Path, n: int = 50_000, seed: int = 0) -> None:
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + n] = np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))


@requires_tum
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_corrupted_bag_is_refused_before_playing(tmp_path, storage):
    """50 kB overwritten in the middle of the storage file: play refuses the bag (MCAP: the
    CRCs the converter writes; sqlite3: its integrity check) instead of delivering corrupted
    images; an intact bag passes the same checks."""
    path = tmp_path / f"bag_{storage}"
    bag.convert_sequence(TUM, path, storage=storage, progress=False)
    (storage_file,) = [p for p in path.iterdir() if p.suffix in (".mcap", ".db3")]
    bag.verify_bag(path)
    if storage == "mcap":
        checked = bag.verify_mcap(storage_file)
        assert checked["crcs_checked"] == checked["chunks"] + 2 > 2  # every chunk, data section, summary
    _overwrite_middle(storage_file)
    with pytest.raises(bag.BagError, match="the bag is corrupted"):
        bag.play_bag(path)
    result = subprocess.run(_cli("play", str(path)), cwd=REPO, env=_env(_domain_id(6)), capture_output=True,
                            text=True, timeout=CHILD_TIMEOUT_S)
    assert result.returncode != 0 and "the bag is corrupted" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


# --------------------------------------------------------------------------- record


@requires_tum
@pytest.mark.parametrize("storage", ["mcap"])
def test_record_what_play_publishes(tmp_path, tum_bag, storage):
    from rosbags.rosbag2 import Reader

    path, _ = tum_bag
    recorded = _read_bag(path)
    out = tmp_path / "recorded"
    with _Children(tmp_path, _env(_domain_id(4))) as kids:
        kids.start("recorder", _cli("record", str(out), "--topics", *TOPICS, "--storage",
                                    storage, "--duration", "45", "--max-messages", "36"))
        kids.wait_for_line("recorder", "recording [", timeout=30)
        kids.start("player", _cli("play", str(path), "--wait-for-subscribers", "1",
                                  "--wait-timeout", "30"))
        rc_rec, rec, rec_err = kids.wait("recorder")
        rc_play, play, play_err = kids.wait("player")
    assert rc_play == 0, play_err
    assert rc_rec == 0, rec_err
    assert rec["stopped_by"] == "max_messages" and rec["missing_topics"] == []
    assert rec["messages"] == dict.fromkeys(TOPICS, N_FRAMES)

    again = _read_bag(out)
    for topic in TOPICS:
        assert [_sha(raw) for _, raw in again[topic]] == [_sha(_on_the_wire(raw))
                                                          for _, raw in recorded[topic]]
    with Reader(out) as reader:
        assert reader.message_count == 4 * N_FRAMES
        assert {c.topic: c.msgtype for c in reader.connections} == TOPIC_TYPES
        for conn in reader.connections:
            # The player's publisher as discovery reports it (no history depth, like
            # ros2 bag record stores it).
            (qos,) = conn.ext.offered_qos_profiles
            assert (qos.reliability.name, qos.durability.name) == ("RELIABLE", "VOLATILE")
            assert bag._rclpy_qos(qos).depth == 10
    # Receive times (bag time of the recording) keep the original spacing.
    stamps = np.array([s for s, _ in recorded[bag.COLOR_TOPIC]], np.float64) / 1e9
    recv = np.array([s for s, _ in again[bag.COLOR_TOPIC]], np.float64) / 1e9
    assert np.abs((recv - recv[0]) - (stamps - stamps[0])).max() < 0.05


def test_record_refuses_bad_requests(tmp_path):
    with pytest.raises(bag.BagError, match="no topics"):
        bag.record_bag(tmp_path / "r", [])
    with pytest.raises(bag.BagError, match="storage"):
        bag.record_bag(tmp_path / "r", ["/a"], storage="bag")
    (tmp_path / "exists").mkdir()
    with pytest.raises(bag.BagError, match="exists already"):
        bag.record_bag(tmp_path / "exists", ["/a"])


def test_record_stops_on_sigint_and_closes_the_bag(tmp_path):
    out = tmp_path / "interrupted"
    with _Children(tmp_path, _env(_domain_id(6))) as kids:
        recorder = kids.start("recorder", _cli("record", str(out), "--topics", "/nobody/here",
                                               "--storage", "mcap"))
        kids.wait_for_line("recorder", "recording [", timeout=30)
        recorder.send_signal(signal.SIGINT)
        rc, report, err = kids.wait("recorder", timeout=20)
    assert rc == 0, err
    assert report["stopped_by"] == "signal" and report["messages"] == {}
    info = bag.bag_info(out)  # metadata.yaml written, storage readable
    assert info["storage"] == "mcap" and info["messages"] == 0


def test_record_duration_with_no_publisher_closes_a_valid_empty_bag(tmp_path):
    out = tmp_path / "empty"
    result = subprocess.run(_cli("record", str(out), "--topics", "/nobody/here",
                                 "--duration", "0.5"), cwd=REPO, env=_env(_domain_id(5)),
                            capture_output=True, text=True, timeout=CHILD_TIMEOUT_S)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["stopped_by"] == "duration" and report["missing_topics"] == ["/nobody/here"]
    assert bag.bag_info(out)["messages"] == 0


# --------------------------------------------------------------------------- listener


def _listen(argv: list[str]) -> int:
    """Subscribe raw to ``--topics``, record sha256 of each message's CDR bytes, its header
    stamp, DDS receive time and (images) the sha256 of the decoded numpy array; print JSON."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--topics", nargs="+", required=True)
    parser.add_argument("--expect", type=int, required=True, help="messages per topic")
    parser.add_argument("--timeout", type=float, required=True)
    args = parser.parse_args(argv)

    dds.apply_dds_environment()
    import rclpy
    from rclpy.qos import QoSProfile
    from rclpy.serialization import deserialize_message

    from nis_slam_ros import conversions as cv

    rclpy.init()
    node = rclpy.create_node("nis_slam_bag_test_listener")
    heard: dict[str, list[dict]] = {t: [] for t in args.topics}

    def callback(raw: bytes, info: dict, topic: str, msg_type) -> None:
        msg = deserialize_message(raw, msg_type)
        entry = {"raw_sha": _sha(raw), "recv_ns": info["received_timestamp"],
                 "stamp_ns": cv.stamp_to_ns(msg.header.stamp)}
        if topic == bag.COLOR_TOPIC:
            entry["decoded_sha"] = _sha(cv.image_to_rgb(msg).tobytes())
        elif topic == bag.DEPTH_TOPIC:
            entry["decoded_sha"] = _sha(cv.image_to_depth(msg).tobytes())
        heard[topic].append(entry)

    subs = []
    for topic in args.topics:
        msg_type = bag.message_class(TOPIC_TYPES[topic])
        subs.append(node.create_subscription(
            msg_type, topic, lambda raw, info, t=topic, m=msg_type: callback(raw, info, t, m),
            QoSProfile(depth=100), raw=True))
    deadline = time.monotonic() + args.timeout
    try:
        while (any(len(v) < args.expect for v in heard.values())
               and time.monotonic() < deadline):
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    ok = all(len(v) >= args.expect for v in heard.values())
    print(json.dumps({"ok": ok, "messages": heard}), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    if sys.argv[1:2] == ["listen"]:
        sys.exit(_listen(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} listen --topics T ... --expect N --timeout S")
