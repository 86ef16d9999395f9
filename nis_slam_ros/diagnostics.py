"""/diagnostics and the no-input watchdog of every node, from the node's status fields.

Every node already publishes a status JSON each ``status_period`` s (counts of events and
drops by reason, queue sizes, latencies, tracking state). :class:`NodeDiagnostics` turns the
same fields into a ``diagnostic_msgs/DiagnosticArray`` on ``topics.diagnostics`` (one
``DiagnosticStatus`` named ``nis_slam/<node>``, values flattened to dotted keys, plus the
rate in Hz of every event counter since the previous status) for ``rqt_robot_monitor`` and
the diagnostic aggregator, and runs the watchdog:

when a node's inputs (:data:`INPUTS`: the camera topics of the tracking and segmentation
nodes, the keyframes of the mapping node) have brought nothing for ``input_timeout`` s, it
logs once per ``input_timeout`` which topics it waits for, with their QoS and how many
publishers each has (a reliable subscriber never matches a best-effort publisher), as
RTAB-Map's "did not receive data since 5 seconds" warning does.

Level: ERROR after a new ``internal_error`` drop, WARN while inputs are stalled, tracking is
lost or new drops were counted since the previous status, OK otherwise.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from . import conversions as cv
from .node_config import NodeCommon, TopicConfig, qos_profile

#: Which topics (fields of :class:`~nis_slam_ros.node_config.Topics`) each node waits for.
INPUTS: dict[str, tuple[str, ...]] = {
    "tracking_node": ("color", "depth", "camera_info"),
    "mapping_node": ("keyframe",),
    "segmentation_node": ("color",),
}


def flatten_fields(fields: dict, prefix: str = "") -> dict[str, str]:
    """Nested status fields -> {dotted key: text} (lists and None as JSON-like text)."""
    out: dict[str, str] = {}
    for key, value in fields.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict):
            out |= flatten_fields(value, name)
        else:
            out[name] = str(value)
    return out


def input_counts(node_name: str, fields: dict, cfg: NodeCommon) -> dict[str, int]:
    """{topic name: messages received so far} of the node's inputs, from its status fields
    (tracking: the synchroniser's per-topic counts; the others: their ``received`` event)."""
    topics = [getattr(cfg.topics, name).name for name in INPUTS.get(node_name, ())]
    if node_name == "tracking_node":
        received = fields.get("sync", {}).get("received", {})
        return {name: int(received.get(name, 0)) for name in topics}
    total = int(fields.get("events", {}).get("received", 0))
    return dict.fromkeys(topics, total)


def describe_qos(topic: TopicConfig) -> str:
    return f"{topic.reliability}, {topic.durability}, depth {topic.depth}"


@dataclass
class _Seen:
    count: int
    since: float  # monotonic time the count last changed


class NodeDiagnostics:
    """One node's /diagnostics publisher and input watchdog; :meth:`update` from its status
    timer with the status fields."""

    def __init__(self, node, cfg: NodeCommon, node_name: str):
        self.node, self.cfg, self.name = node, cfg, node_name
        self.pub = node.create_publisher(DiagnosticArray, cfg.topics.diagnostics.name,
                                         qos_profile(cfg.topics.diagnostics))
        self.inputs = {getattr(cfg.topics, n).name: getattr(cfg.topics, n) for n in INPUTS.get(node_name, ())}
        now = time.monotonic()
        self.seen = {name: _Seen(0, now) for name in self.inputs}
        self.last_warning = -1e9
        self.prev_events: dict[str, int] = {}
        self.prev_drops: dict[str, int] = {}
        self.prev_time = now

    def stalled(self, fields: dict, now: float) -> list[str]:
        """The input topics with no new message for ``input_timeout`` s."""
        out = []
        for name, count in input_counts(self.name, fields, self.cfg).items():
            seen = self.seen[name]
            if count != seen.count:
                self.seen[name] = _Seen(count, now)
            elif now - seen.since >= self.cfg.input_timeout:
                out.append(name)
        return out

    def _warn(self, stalled: list[str], now: float) -> None:
        if now - self.last_warning < self.cfg.input_timeout:
            return
        self.last_warning = now
        waits = "; ".join(f"{name} ({describe_qos(self.inputs[name])}, {self.node.count_publishers(name)} "
                          f"publisher(s))" for name in stalled)
        self.node.get_logger().warning(
            f"did not receive data for {self.cfg.input_timeout:.1f} s on topics: {waits}. Check that they are "
            "published, with a compatible QoS (a reliable subscriber does not match a best-effort publisher) and "
            "on the same ROS_DOMAIN_ID")

    def update(self, fields: dict) -> None:
        """Publish the DiagnosticArray of these status fields; run the watchdog."""
        now = time.monotonic()
        stalled = self.stalled(fields, now)
        if stalled:
            self._warn(stalled, now)
        events = {k: int(v) for k, v in fields.get("events", {}).items()}
        drops = {k: int(v) for k, v in fields.get("drops", {}).items()}
        dt = max(now - self.prev_time, 1e-6)
        rates = {f"rate_hz.{k}": f"{(v - self.prev_events.get(k, 0)) / dt:.3f}" for k, v in events.items()}
        new_drops = {k: v - self.prev_drops.get(k, 0) for k, v in drops.items() if v > self.prev_drops.get(k, 0)}
        self.prev_events, self.prev_drops, self.prev_time = events, drops, now
        level, message = DiagnosticStatus.OK, "ok"
        problems = []
        if stalled:
            problems.append(f"no input for {self.cfg.input_timeout:.0f} s on {', '.join(stalled)}")
        if fields.get("tracking_state") == "lost":
            problems.append("tracking lost")
        if new_drops:
            problems.append("dropped " + ", ".join(f"{n} {k}" for k, n in sorted(new_drops.items())))
        if problems:
            level, message = DiagnosticStatus.WARN, "; ".join(problems)
        if "internal_error" in new_drops:
            level = DiagnosticStatus.ERROR
        values = flatten_fields(fields) | rates
        status = DiagnosticStatus(level=level, name=f"nis_slam/{self.name}", message=message,
                                  hardware_id=self.node.get_fully_qualified_name(),
                                  values=[KeyValue(key=k, value=v) for k, v in sorted(values.items())])
        self.pub.publish(DiagnosticArray(header=cv.make_header(self.node.get_clock().now().nanoseconds),
                                         status=[status]))
