"""rosbag2 files for NIS-SLAM: dataset -> bag conversion, playback and recording.

* :func:`convert_sequence` writes a dataset folder (TUM / Replica / ScanNet / 7-Scenes /
  synthetic, read by ``nis_slam_core.datasets.open_sequence``) as a standard rosbag2 (sqlite3
  or MCAP, metadata version 8, which ROS 2 Jazzy reads and writes) with the topics the nodes
  subscribe to: ``/camera/color/image_raw`` (rgb8), ``/camera/depth/image_raw`` (16UC1 mm or
  32FC1 m, registered to the colour image), ``/camera/color/camera_info`` and, where the
  dataset has it, ``/ground_truth/pose`` (PoseStamped, frame "map"). Messages are built by
  :mod:`nis_slam_ros.conversions` and CDR-serialised by rclpy itself, so the bytes are exactly
  what a live publisher sends; message definitions and type hashes come from the rosbags
  typestore of ROS 2 Jazzy.
* :func:`play_bag` publishes the recorded CDR bytes through rclpy unchanged
  (``Publisher.publish(bytes)``), on the recorded schedule scaled by ``rate``. (Subscribers
  receive them zero-padded to a multiple of 4 bytes: Fast DDS aligns every payload.)
* :func:`record_bag` subscribes with ``raw=True`` and writes the received bytes.
* :func:`verify_bag` checks a bag's integrity before it is played: every CRC an MCAP file
  carries (chunks, data section, summary; the bags written here carry all of them,
  :func:`seal_mcap`), ``PRAGMA integrity_check`` of a sqlite3 file. A bag with a corrupted
  stretch is refused instead of delivering corrupted images as if they were real.

Both ROS-side functions apply the shipped Fast DDS profile before ``rclpy.init`` and stop
cleanly when their ``stop`` event is set (the CLI sets it on SIGINT/SIGTERM).
"""

from __future__ import annotations

import importlib
import logging
import math
import os
import shutil
import threading
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype

log = logging.getLogger(__name__)

COLOR_TOPIC = "/camera/color/image_raw"
DEPTH_TOPIC = "/camera/depth/image_raw"
CAMERA_INFO_TOPIC = "/camera/color/camera_info"
GROUND_TRUTH_TOPIC = "/ground_truth/pose"

#: Optical frame of the colour camera; the depth image is registered to it.
CAMERA_FRAME = "camera_color_optical_frame"

#: rosbag2 metadata version written: 8 is ROS 2 Jazzy's own format (QoS profiles as a YAML
#: string, type description hashes); rosbags can also write 9 (Kilted and later).
BAG_VERSION = 8

STORAGES = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}

#: The QoS the converter declares as offered for every topic: what a camera driver offers.
OFFERED_QOS = Qos(
    history=QosHistory.KEEP_LAST, depth=10, reliability=QosReliability.RELIABLE,
    durability=QosDurability.VOLATILE, deadline=QosTime(0, 0), lifespan=QosTime(0, 0),
    liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=QosTime(0, 0),
    avoid_ros_namespace_conventions=False)

_NS = 1_000_000_000

#: Seconds the player waits at the end for reliable subscribers' acknowledgements: a little
#: more than Fast DDS's default heartbeat period (3 s), after which small samples are acked.
ACK_TIMEOUT_S = 3.5

#: Seconds the player waits after its publishers matched the subscribers it waits for: the
#: subscriber side of discovery completes a little later, and a volatile reader drops what a
#: writer sent before the reader matched it.
SUBSCRIBER_SETTLE_S = 0.5


class BagError(RuntimeError):
    """A bag cannot be written, read, played or recorded as asked."""


def typestore():
    """A fresh rosbags typestore with ROS 2 Jazzy's message definitions."""
    return get_typestore(Stores.ROS2_JAZZY)


def timestamp_to_ns(t: float) -> int:
    """Dataset seconds -> integer nanoseconds, rounded to the microsecond (a float64 epoch
    stamp of ~1e9 s only holds ~0.2 us, and TUM stamps have 6 decimals)."""
    if not math.isfinite(t) or t < 0:
        raise BagError(f"frame timestamp must be finite and >= 0, got {t}")
    return round(t * 1e6) * 1000


# --------------------------------------------------------------------------- convert


@dataclass
class ConvertReport:
    """What :func:`convert_sequence` wrote: frames, messages per topic, bag size (bytes),
    wall time (s) and frames per second."""

    bag: str
    storage: str
    frames: int
    messages: dict[str, int]
    bag_bytes: int
    seconds: float
    frames_per_second: float


def convert_sequence(src: str | os.PathLike, bag: str | os.PathLike, *,
                     storage: str = "sqlite3", intrinsics: Sequence[float] | None = None,
                     depth_scale: float | None = None, max_frames: int | None = None,
                     kind: str | None = None, depth_encoding: str = "16UC1",
                     undistort: bool = False, frame_id: str = CAMERA_FRAME,
                     progress: bool = True) -> ConvertReport:
    """Write the dataset folder ``src`` as a rosbag2 at ``bag`` (a new folder).

    ``intrinsics``: fx, fy, cx, cy (pixels) overriding the dataset's calibration, without
    distortion (the image size stays the dataset's); ``depth_scale``: raw depth units per
    metre, overriding the dataset's; ``kind``: a ``nis_slam_core.datasets.READERS`` key, else
    inferred; ``undistort``: undistort the images (TUM: Freiburg images are published
    distorted) and publish the distortion-free camera info. Stamps are
    the dataset's timestamps (header stamps and bag receive times alike). On any error the
    partial bag folder is removed.
    """
    from rclpy.serialization import serialize_message
    from tqdm import tqdm

    from nis_slam_core.datasets import open_sequence

    from . import conversions as cv

    if storage not in STORAGES:
        raise BagError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
    if depth_encoding not in cv.DEPTH_ENCODINGS:
        raise BagError(f"depth encoding must be one of {sorted(cv.DEPTH_ENCODINGS)}")
    if max_frames is not None and max_frames < 1:
        raise BagError(f"max_frames must be >= 1, got {max_frames}")
    if intrinsics is not None and len(intrinsics) != 4:
        raise BagError(f"intrinsics must be fx,fy,cx,cy, got {list(intrinsics)}")
    seq = open_sequence(src, kind=kind, intrinsics=intrinsics, depth_scale=depth_scale)
    if undistort and seq.kind != "tum":
        raise BagError(f"undistortion is supported for TUM folders only, not {seq.kind}")
    if undistort:
        seq = open_sequence(seq.root, kind=seq.kind, intrinsics=seq.intrinsics, depth_scale=depth_scale,
                            undistort=True)
    n = len(seq) if max_frames is None else min(len(seq), max_frames)
    has_gt = any(p is not None for p in seq.poses_gt[:n])
    bag = Path(bag)
    if bag.exists():
        raise BagError(f"{bag} exists already; not overwriting")

    store = typestore()
    counts = dict.fromkeys([COLOR_TOPIC, DEPTH_TOPIC, CAMERA_INFO_TOPIC], 0)
    if has_gt:
        counts[GROUND_TRUTH_TOPIC] = 0
    types = {COLOR_TOPIC: "sensor_msgs/msg/Image", DEPTH_TOPIC: "sensor_msgs/msg/Image",
             CAMERA_INFO_TOPIC: "sensor_msgs/msg/CameraInfo",
             GROUND_TRUTH_TOPIC: "geometry_msgs/msg/PoseStamped"}
    t0 = time.perf_counter()
    writer = Writer(bag, version=BAG_VERSION, storage_plugin=STORAGES[storage])
    try:
        writer.open()
        writer.set_custom_data("nis_slam.source", str(Path(seq.root).resolve()))
        writer.set_custom_data("nis_slam.dataset_kind", seq.kind)
        conns = {topic: writer.add_connection(topic, types[topic], typestore=store,
                                              offered_qos_profiles=[OFFERED_QOS])
                 for topic in counts}
        camera_info = cv.intrinsics_to_camera_info(seq.intrinsics, 0, frame_id)
        for i in tqdm(range(n), desc=f"convert {seq.name}", unit="frame", disable=not progress):
            frame = seq[i]
            stamp = timestamp_to_ns(frame.timestamp)
            camera_info.header = cv.make_header(stamp, frame_id)
            msgs = {
                COLOR_TOPIC: cv.rgb_to_image(frame.color, stamp, frame_id),
                DEPTH_TOPIC: cv.depth_to_image(frame.depth, stamp, frame_id, depth_encoding),
                CAMERA_INFO_TOPIC: camera_info,
            }
            if has_gt and frame.pose_gt is not None:
                msgs[GROUND_TRUTH_TOPIC] = cv.matrix_to_pose_stamped(frame.pose_gt, stamp)
            for topic, msg in msgs.items():
                writer.write(conns[topic], stamp, serialize_message(msg))
                counts[topic] += 1
        writer.close()
        seal_bag(bag)
    except BaseException:
        writer.abort()
        shutil.rmtree(bag, ignore_errors=True)
        raise
    seconds = time.perf_counter() - t0
    size = sum(p.stat().st_size for p in bag.iterdir() if p.is_file())
    return ConvertReport(str(bag), storage, n, counts, size, seconds,
                         n / seconds if seconds > 0 else math.inf)


# --------------------------------------------------------------------------- ROS side


def message_class(msgtype: str) -> type:
    """The rclpy message class of ``pkg/msg/Name`` (BagError if it is not installed)."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise BagError(f"not a message type name: {msgtype!r}")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError):
        raise BagError(f"message type {msgtype} is not installed for Python") from None


def _rclpy_qos(qos: Qos | None):
    """A recorded rosbags QoS profile -> rclpy QoSProfile (default: reliable, volatile,
    keep last 10). System-default / unknown policies keep rclpy's defaults; a depth of 0 (what
    discovery reports, and so what ``ros2 bag record`` stores) becomes 10."""
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if qos is None:
        qos = OFFERED_QOS
    profile = QoSProfile(depth=int(qos.depth) if qos.depth > 0 else 10)
    if qos.history == QosHistory.KEEP_ALL:
        profile.history = HistoryPolicy.KEEP_ALL
    if qos.reliability == QosReliability.BEST_EFFORT:
        profile.reliability = ReliabilityPolicy.BEST_EFFORT
    if qos.durability == QosDurability.TRANSIENT_LOCAL:
        profile.durability = DurabilityPolicy.TRANSIENT_LOCAL
    for name in ("deadline", "lifespan"):
        t = getattr(qos, name)
        if 0 < t.sec < 2**31 - 1:
            setattr(profile, name, Duration(seconds=t.sec, nanoseconds=t.nsec))
    return profile


def _init_ros(domain_id: int | None):
    """Apply the project's DDS settings, then rclpy.init without rclpy's signal handlers."""
    from . import dds

    dds.apply_dds_environment(domain_id=domain_id)
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    return rclpy


def _wait(stop: threading.Event, seconds: float) -> bool:
    """Sleep up to ``seconds``; True if ``stop`` was set."""
    return stop.wait(max(seconds, 0.0))


def stop_on_signals(stop: threading.Event) -> None:
    """Set ``stop`` on SIGINT and SIGTERM. The event is set from a helper thread: setting it
    inside the handler could deadlock when the signal lands while this (main) thread holds
    the event's lock."""
    import signal

    def handler(signum, frame) -> None:
        threading.Thread(target=stop.set, daemon=True).start()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


@dataclass
class PlayReport:
    """What :func:`play_bag` published. Lateness: how far after its scheduled time each
    message was handed to rclpy (ms)."""

    published: dict[str, int]
    loops: int
    seconds: float
    stopped: bool
    lateness_ms_mean: float
    lateness_ms_max: float
    subscribers_waited_s: float = 0.0


def play_bag(bag: str | os.PathLike, *, rate: float = 1.0, start_offset: float = 0.0,
             duration: float | None = None, loop: bool = False, topics: Sequence[str] | None = None,
             wait_for_subscribers: int = 0, wait_timeout: float = 10.0, delay: float = 0.0,
             ack_timeout: float = ACK_TIMEOUT_S, stop: threading.Event | None = None,
             domain_id: int | None = None,
             node_name: str = "nis_slam_bag_player") -> PlayReport:
    """Publish the bag's messages (raw CDR bytes, unchanged) on their recorded schedule.

    ``rate``: playback speed factor; ``start_offset``: seconds skipped from the bag start;
    ``duration``: only the messages of the next S seconds of bag time (None: to the end);
    ``topics``: only these (each must be in the bag); ``wait_for_subscribers``: first wait until
    every topic has that many subscribers (BagError after ``wait_timeout`` s), then
    ``SUBSCRIBER_SETTLE_S``; ``delay``: seconds to sleep before the first message. Each topic is
    published with the QoS recorded for it. Returns when the bag (or, with ``loop``, ``stop``)
    ends, after waiting up to ``ack_timeout`` s for reliable subscribers to acknowledge
    everything (not when stopped).
    """
    if not rate > 0 or not math.isfinite(rate):
        raise BagError(f"rate must be a positive number, got {rate}")
    if start_offset < 0 or delay < 0:
        raise BagError(f"start offset and delay must be >= 0 s, got {start_offset}, {delay}")
    if duration is not None and not (duration > 0 and math.isfinite(duration)):
        raise BagError(f"duration must be a positive number of seconds, got {duration}")
    stop = stop or threading.Event()
    verify_bag(bag)
    with Reader(bag) as reader:
        conns = _select(reader.connections, topics)
        start = reader.start_time + round(start_offset * _NS)
        end = None if duration is None else start + round(duration * _NS)
        classes = {c.topic: message_class(c.msgtype) for c in conns}
        rclpy = _init_ros(domain_id)
        node = rclpy.create_node(node_name)
        try:
            pubs = {}
            for c in conns:  # a topic recorded from several connections: one publisher
                if c.topic not in pubs:
                    offered = c.ext.offered_qos_profiles
                    pubs[c.topic] = node.create_publisher(
                        classes[c.topic], c.topic, _rclpy_qos(offered[0] if offered else None))
            waited = _wait_for_subscribers(pubs, wait_for_subscribers, wait_timeout, stop)
            if _wait(stop, delay):
                return PlayReport(dict.fromkeys(pubs, 0), 0, 0.0, True, 0.0, 0.0, waited)
            report = _publish_loop(reader, conns, pubs, start, end, rate, loop, stop)
            report.subscribers_waited_s = waited
            if not report.stopped:
                _wait_for_acks(pubs.values(), ack_timeout)
            return report
        finally:
            node.destroy_node()
            rclpy.try_shutdown()


def _select(connections: list[Connection], topics: Sequence[str] | None) -> list[Connection]:
    if not topics:
        return list(connections)
    missing = sorted(set(topics) - {c.topic for c in connections})
    if missing:
        raise BagError(f"topics not in the bag: {missing}")
    return [c for c in connections if c.topic in set(topics)]


def _wait_for_subscribers(pubs: dict, count: int, timeout: float,
                          stop: threading.Event) -> float:
    if count <= 0:
        return 0.0
    t0 = time.monotonic()
    while True:
        short = {t: p.get_subscription_count() for t, p in pubs.items()
                 if p.get_subscription_count() < count}
        if not short:
            if _wait(stop, SUBSCRIBER_SETTLE_S):
                raise BagError("stopped while waiting for subscribers")
            return time.monotonic() - t0
        if time.monotonic() - t0 > timeout:
            raise BagError(f"fewer than {count} subscriber(s) after {timeout} s on: {short}")
        if _wait(stop, 0.02):
            raise BagError("stopped while waiting for subscribers")


def _stamp_groups(messages, limit: int = 64):
    """Consecutive (connection, stamp, data) items with equal stamps, at most ``limit`` per
    group. Reading a whole group before its publish time keeps the bag reads out of the schedule of messages that share a stamp (colour, depth, camera info)."""
    group: list = []
    for item in messages:
        if group and (item[1] != group[0][1] or len(group) >= limit):
            yield group
            group = []
        group.append((item[0], item[1], bytes(item[2])))
    if group:
        yield group


def _publish_loop(reader: Reader, conns: list[Connection], pubs: dict, start: int,
                  end: int | None, rate: float, loop: bool, stop: threading.Event) -> PlayReport:
    published = dict.fromkeys(pubs, 0)
    late_sum, late_max, late_n, loops = 0.0, 0.0, 0, 0
    t_begin = time.monotonic()
    stopped = False
    while not stopped:
        t0 = None
        played = 0
        for group in _stamp_groups(reader.messages(connections=conns, start=start, stop=end)):
            stamp = group[0][1]
            if t0 is None:
                t0, first = time.monotonic(), stamp
            target = t0 + (stamp - first) / _NS / rate
            if _wait(stop, target - time.monotonic()):
                stopped = True
                break
            for conn, _, data in group:
                late = time.monotonic() - target
                pubs[conn.topic].publish(data)
                published[conn.topic] += 1
                late_sum, late_max, late_n = late_sum + late, max(late_max, late), late_n + 1
            played += len(group)
        loops += 1
        if not loop or played == 0 or stop.is_set():
            stopped = stopped or stop.is_set()
            break
    return PlayReport(published, loops, time.monotonic() - t_begin, stopped,
                      1e3 * late_sum / late_n if late_n else 0.0, 1e3 * late_max)


def _wait_for_acks(pubs, timeout: float) -> None:
    """Keep the writers alive until reliable readers acknowledged everything (a reader that
    missed a sample asks for it again after the writer's next heartbeat), at most ``timeout``."""
    from rclpy.duration import Duration

    if timeout <= 0:
        return
    deadline = time.monotonic() + timeout
    for pub in pubs:
        remaining = max(deadline - time.monotonic(), 0.0)
        if not pub.wait_for_all_acked(Duration(nanoseconds=int(remaining * 1e9))):
            log.warning("%s: not every subscriber acknowledged every message within %.1f s",
                        pub.topic_name, timeout)


# --------------------------------------------------------------------------- record


def _type_names(node) -> list[str]:
    """Message type names a rosbags field definition refers to (nested in arrays too)."""
    kind, arg = node
    if kind == Nodetype.NAME:
        return [arg]
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return _type_names(arg[0])
    return []


def _ensure_type(store, msgtype: str, prefixes: Sequence[str] | None = None) -> None:
    """Register ``msgtype`` (and the types it uses) in ``store`` from the ``.msg`` files
    installed under the ament prefixes (``AMENT_PREFIX_PATH``), if the store lacks it."""
    if msgtype in store.fielddefs:
        return
    if prefixes is None:
        prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    pkg, _, name = msgtype.split("/")
    for prefix in prefixes:
        path = Path(prefix) / "share" / pkg / "msg" / f"{name}.msg"
        if path.is_file():
            store.register(get_types_from_msg(path.read_text(), msgtype))
            break
    else:
        raise BagError(f"no message definition for {msgtype} in the typestore or under "
                       f"AMENT_PREFIX_PATH {list(prefixes)}")
    for _, node in store.fielddefs[msgtype][1]:
        for used in _type_names(node):
            _ensure_type(store, used, prefixes)


def _offered_qos(infos) -> list[Qos]:
    """rclpy TopicEndpointInfo list -> rosbags Qos profiles (as rosbag2 records them)."""
    out = []
    for info in infos:
        q = info.qos_profile
        out.append(Qos(
            history=QosHistory(int(q.history)), depth=int(q.depth),
            reliability=QosReliability(int(q.reliability)),
            durability=QosDurability(int(q.durability)),
            deadline=QosTime(*divmod(q.deadline.nanoseconds, _NS)),
            lifespan=QosTime(*divmod(q.lifespan.nanoseconds, _NS)),
            liveliness=QosLiveliness(int(q.liveliness)),
            liveliness_lease_duration=QosTime(*divmod(q.liveliness_lease_duration.nanoseconds,
                                                      _NS)),
            avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions)))
    return out


def _subscription_qos(offered: list[Qos]):
    """A QoS that matches every offered profile (as ``ros2 bag record`` adapts): best effort
    if any publisher is best effort, transient local only if all are; keep last 100."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    profile = QoSProfile(depth=100)
    if any(q.reliability == QosReliability.BEST_EFFORT for q in offered):
        profile.reliability = ReliabilityPolicy.BEST_EFFORT
    if offered and all(q.durability == QosDurability.TRANSIENT_LOCAL for q in offered):
        profile.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return profile


@dataclass
class RecordReport:
    """What :func:`record_bag` wrote: messages and type per topic, topics never seen, topics
    seen but not recordable (several types, unknown definition), wall time (s), what stopped
    it ("duration", "max_messages" or "signal")."""

    bag: str
    messages: dict[str, int]
    missing_topics: list[str]
    seconds: float
    stopped_by: str = ""
    types: dict[str, str] = field(default_factory=dict)
    skipped_topics: list[str] = field(default_factory=list)


def record_bag(bag: str | os.PathLike, topics: Sequence[str], *, duration: float | None = None,
               storage: str = "sqlite3", max_messages: int | None = None,
               stop: threading.Event | None = None, domain_id: int | None = None,
               node_name: str = "nis_slam_bag_recorder",
               on_ready: Callable[[], None] | None = None) -> RecordReport:
    """Record ``topics`` (raw CDR bytes, the DDS receive time as bag time) into a new bag.

    Each topic is subscribed once a publisher of it is discovered, with a QoS matching what is
    offered; its offered QoS profiles go into the bag's metadata. Stops after ``duration``
    seconds, ``max_messages`` messages or when ``stop`` is set, then takes what is still
    arriving for up to 1 s and closes the bag (metadata.yaml written) in every case.
    ``on_ready`` is called once the node exists (e.g. to say "recording").
    """
    if storage not in STORAGES:
        raise BagError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
    topics = list(dict.fromkeys(topics))
    if not topics:
        raise BagError("no topics to record")
    stop = stop or threading.Event()
    bag = Path(bag)
    if bag.exists():
        raise BagError(f"{bag} exists already; not overwriting")
    store = typestore()
    rclpy = _init_ros(domain_id)
    from rclpy.executors import SingleThreadedExecutor

    node = rclpy.create_node(node_name)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    writer = Writer(bag, version=BAG_VERSION, storage_plugin=STORAGES[storage])
    writer.open()
    counts: dict[str, int] = {}
    types: dict[str, str] = {}
    subs = []
    t0 = time.monotonic()
    stopped_by = ""

    skipped: set[str] = set()

    def subscribe_new() -> None:
        for topic, names in node.get_topic_names_and_types():
            if topic not in topics or topic in counts or topic in skipped:
                continue
            if len(names) != 1:
                log.error("%s has several types %s; not recorded", topic, names)
                skipped.add(topic)
                continue
            msgtype = names[0]
            try:
                _ensure_type(store, msgtype)
                msg_class = message_class(msgtype)
            except BagError as e:
                log.error("%s not recorded: %s", topic, e)
                skipped.add(topic)
                continue
            offered = _offered_qos(node.get_publishers_info_by_topic(topic))
            conn = writer.add_connection(topic, msgtype, typestore=store,
                                         offered_qos_profiles=offered)
            counts[topic], types[topic] = 0, msgtype

            def write(data: bytes, info: dict, conn=conn, topic=topic) -> None:
                writer.write(conn, int(info["received_timestamp"]), data)
                counts[topic] += 1

            subs.append(node.create_subscription(msg_class, topic, write,
                                                 _subscription_qos(offered), raw=True))
            log.info("recording %s [%s]", topic, msgtype)

    try:
        if on_ready is not None:
            on_ready()
        next_scan = 0.0
        while True:
            now = time.monotonic()
            if stop.is_set():
                stopped_by = "signal"
                break
            if duration is not None and now - t0 >= duration:
                stopped_by = "duration"
                break
            if max_messages is not None and sum(counts.values()) >= max_messages:
                stopped_by = "max_messages"
                break
            if now >= next_scan and len(counts) < len(topics):
                subscribe_new()
                next_scan = now + 0.1
            executor.spin_once(timeout_sec=0.02)
        _drain(executor, counts, 1.0)
    finally:
        try:
            writer.close()
            seal_bag(bag)
        finally:
            executor.shutdown(timeout_sec=1.0)
            node.destroy_node()
            rclpy.try_shutdown()
    missing = [t for t in topics if t not in counts and t not in skipped]
    if missing:
        log.warning("never saw a publisher of %s", missing)
    return RecordReport(str(bag), counts, missing, time.monotonic() - t0, stopped_by, types,
                        sorted(skipped))


def _drain(executor, counts: dict[str, int], limit: float) -> None:
    """Spin while messages keep arriving (a quiet 0.1 s ends it), at most ``limit`` s."""
    deadline = time.monotonic() + limit
    quiet_since = time.monotonic()
    seen = sum(counts.values())
    while time.monotonic() < deadline and time.monotonic() - quiet_since < 0.1:
        executor.spin_once(timeout_sec=0.02)
        if sum(counts.values()) != seen:
            seen, quiet_since = sum(counts.values()), time.monotonic()


# --------------------------------------------------------------------------- integrity

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_CHUNK, _OP_DATA_END = 0x02, 0x06, 0x0F
_CRC_OFFSET_IN_CHUNK = 24  # message_start_time, message_end_time, uncompressed_size (u64 each)


def _mcap_records(fh):
    """(opcode, record start offset, content bytes) of each record of an open MCAP file after
    the leading magic, up to and including the footer. BagError on a truncated record."""
    fh.seek(0)
    if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise BagError(f"{fh.name}: not an MCAP file (bad magic)")
    while True:
        start = fh.tell()
        header = fh.read(9)
        if len(header) != 9:
            raise BagError(f"{fh.name}: truncated at byte {start} (no footer record)")
        op, length = header[0], int.from_bytes(header[1:], "little")
        content = fh.read(length)
        if len(content) != length:
            raise BagError(f"{fh.name}: record at byte {start} is truncated ({len(content)} of {length} bytes)")
        yield op, start, content
        if op == _OP_FOOTER:
            return


def _chunk_crc(content: bytes, where: str) -> tuple[int, int]:
    """(stored, computed) CRC32 of a chunk record's uncompressed records."""
    from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

    size = int.from_bytes(content[16:24], "little")
    stored = int.from_bytes(content[24:28], "little")
    n = int.from_bytes(content[28:32], "little")
    compression = content[32:32 + n].decode(errors="replace")
    body = content[32 + n + 8:]
    if compression not in DECOMPRESSORS:
        raise BagError(f"{where}: unsupported chunk compression {compression!r}")
    try:
        raw = DECOMPRESSORS[compression](body, size)
    except Exception as exc:  # noqa: BLE001 - any decompressor failure is a corrupt chunk
        raise BagError(f"{where}: chunk does not decompress ({exc})") from None
    return stored, zlib.crc32(raw)


def seal_mcap(path: str | os.PathLike) -> None:
    """Fill in the CRCs an MCAP file leaves zero (rosbags writes none): each chunk's, the data
    section's and the summary's, in place (fixed-size fields: the layout does not change)."""
    with open(path, "r+b") as fh:
        records = list((op, start, len(content)) for op, start, content in _mcap_records(fh))
        data_crc = zlib.crc32(MCAP_MAGIC)
        summary_crc, summary_start = 0, None
        for op, start, length in records:
            fh.seek(start)
            record = bytearray(fh.read(9 + length))
            if op == _OP_CHUNK:
                _, crc = _chunk_crc(bytes(record[9:]), f"{path} byte {start}")
                record[9 + 24:9 + 28] = crc.to_bytes(4, "little")
                fh.seek(start + 9 + _CRC_OFFSET_IN_CHUNK)
                fh.write(record[9 + 24:9 + 28])
            elif op == _OP_DATA_END:
                fh.seek(start + 9)
                fh.write(data_crc.to_bytes(4, "little"))
                summary_start = start + 9 + length
                continue
            elif op == _OP_FOOTER:
                declared = int.from_bytes(record[9:17], "little")
                if declared:
                    summary_crc = zlib.crc32(bytes(record[:9 + 16]), summary_crc)
                    fh.seek(start + 9 + 16)
                    fh.write(summary_crc.to_bytes(4, "little"))
                return
            if summary_start is None:
                data_crc = zlib.crc32(bytes(record), data_crc)
            else:
                summary_crc = zlib.crc32(bytes(record), summary_crc)


def verify_mcap(path: str | os.PathLike) -> dict:
    """Check every non-zero CRC of an MCAP file (chunks, data section, summary) and that it
    is complete. Returns {"chunks", "crcs_checked"}; BagError naming the first mismatch."""
    checked = chunks = 0
    with open(path, "rb") as fh:
        data_crc = zlib.crc32(MCAP_MAGIC)
        summary_crc, in_summary = 0, False
        for op, start, content in _mcap_records(fh):
            header = bytes([op]) + len(content).to_bytes(8, "little")
            where = f"{path}: record at byte {start}"
            if op == _OP_CHUNK:
                chunks += 1
                stored, crc = _chunk_crc(content, where)
                if stored:
                    checked += 1
                    if stored != crc:
                        raise BagError(f"{where}: chunk CRC mismatch (stored {stored:08x}, data {crc:08x}): "
                                       "the bag is corrupted")
            elif op == _OP_DATA_END:
                stored = int.from_bytes(content[:4], "little")
                if stored:
                    checked += 1
                    if stored != data_crc:
                        raise BagError(f"{where}: data section CRC mismatch: the bag is corrupted")
                in_summary = True
                continue
            elif op == _OP_FOOTER:
                stored = int.from_bytes(content[16:20], "little")
                if stored and int.from_bytes(content[:8], "little"):
                    checked += 1
                    if zlib.crc32(header + content[:16], summary_crc) != stored:
                        raise BagError(f"{where}: summary CRC mismatch: the bag is corrupted")
                break
            if in_summary:
                summary_crc = zlib.crc32(header + content, summary_crc)
            else:
                data_crc = zlib.crc32(header + content, data_crc)
    if chunks and not checked:
        log.warning("%s carries no CRCs: its integrity cannot be checked", path)
    return {"chunks": chunks, "crcs_checked": checked}


def verify_sqlite(path: str | os.PathLike) -> None:
    """``PRAGMA integrity_check`` of a rosbag2 sqlite3 file (read-only); BagError if not ok."""
    import sqlite3

    try:
        con = sqlite3.connect(f"file:{Path(path).resolve()}?mode=ro", uri=True)
        try:
            rows = [r[0] for r in con.execute("PRAGMA integrity_check(5)")]
        finally:
            con.close()
    except sqlite3.DatabaseError as exc:
        raise BagError(f"{path}: not a readable sqlite3 database ({exc}): the bag is corrupted") from None
    if rows != ["ok"]:
        raise BagError(f"{path}: sqlite3 integrity check failed ({'; '.join(rows)}): the bag is corrupted")


def verify_bag(bag: str | os.PathLike) -> None:
    """Integrity of every storage file of a bag folder (:func:`verify_mcap`,
    :func:`verify_sqlite`); BagError on the first problem."""
    for path in sorted(Path(bag).iterdir()):
        if path.suffix == ".mcap":
            verify_mcap(path)
        elif path.suffix == ".db3":
            verify_sqlite(path)


def seal_bag(bag: str | os.PathLike) -> None:
    """:func:`seal_mcap` every MCAP file of a bag folder just written."""
    for path in sorted(Path(bag).glob("*.mcap")):
        seal_mcap(path)


# --------------------------------------------------------------------------- info


def bag_info(bag: str | os.PathLike) -> dict:
    """Summary of a bag (like ``ros2 bag info``): storage, duration, start, message counts and
    types per topic."""
    import yaml

    meta = yaml.safe_load((Path(bag) / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    with Reader(bag) as reader:
        return {
            "bag": str(bag),
            "storage": meta["storage_identifier"],
            "version": meta["version"],
            "duration_s": reader.duration / _NS,
            "start_ns": reader.start_time,
            "messages": reader.message_count,
            "topics": {t: {"type": info.msgtype, "count": info.msgcount}
                       for t, info in sorted(reader.topics.items())},
        }
