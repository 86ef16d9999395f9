"""/diagnostics and the no-input watchdog over real DDS, between real processes.

The tracking and mapping nodes run with no camera driver (``input_timeout`` 1 s): a probe
process (this file run as a script: ``python test_diagnostics.py probe ...``) receives a
``diagnostic_msgs/DiagnosticArray`` from each, at WARN naming the silent inputs, and each
node's log says which topics it waits for, with their QoS and publisher counts. Plus the
pure part: status fields -> key/values and input counts.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
for path in (REPO, HERE):  # the probe script runs outside pytest
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

import test_nodes as helpers  # noqa: E402


def test_diagnostics_and_watchdog_of_idle_nodes(tmp_path):
    prefix = f"/nis_test_{os.getpid()}_diag"
    params = helpers.write_params(tmp_path / "params.yaml", prefix, segmentation=None, queue=4,
                                  tracking={"input_timeout": 1.0}, mapping={"input_timeout": 1.0})
    events = tmp_path / "events.jsonl"
    with helpers.Children(tmp_path, helpers.env_for(helpers.domain_id(22))) as kids:
        kids.start("probe", [sys.executable, str(Path(__file__).resolve()), "probe", "--events", str(events),
                             "--timeout", "120"])
        kids.start("tracking", helpers.node_cmd("tracking_node", params))
        kids.start("mapping", helpers.node_cmd("mapping_node", params))

        def warned():
            found = {}
            for e in helpers.read_events(events):
                if e["type"] == "diagnostics" and e["level"] == 1:
                    found[e["name"]] = e
            return found if len(found) == 2 else None

        diag = helpers.wait_for("WARN diagnostics of both nodes", warned, 90, kids)
        assert kids.stop("tracking") == 0 and kids.stop("mapping") == 0, kids.logs()
        assert kids.stop("probe") == 0
        logs = {n: kids.log(n) for n in ("tracking", "mapping")}
    trk, mp = diag["nis_slam/tracking_node"], diag["nis_slam/mapping_node"]
    assert "no input for 1 s on /camera/color/image_raw, /camera/depth/image_raw, /camera/color/camera_info" \
        in trk["message"], trk
    assert f"no input for 1 s on {prefix}/keyframe" in mp["message"], mp
    assert trk["values"]["tracking_state"] == "waiting" and trk["values"]["tf_mode"] == "base"
    assert "queued" in mp["values"] and "rate_hz.received" not in mp["values"]  # no event yet
    assert ("did not receive data for 1.0 s on topics: /camera/color/image_raw (reliable, volatile, depth 50, 0 "
            "publisher(s)); /camera/depth/image_raw") in logs["tracking"], logs["tracking"]
    assert f"did not receive data for 1.0 s on topics: {prefix}/keyframe (reliable, transient_local, depth 20" \
        in logs["mapping"], logs["mapping"]


def test_status_fields_to_key_values():
    from nis_slam_ros.diagnostics import flatten_fields, input_counts
    from nis_slam_ros.node_config import MappingNodeConfig, TrackingNodeConfig

    fields = {"events": {"poses": 3}, "drops": {}, "sync": {"received": {"/camera/color/image_raw": 4}},
              "latency": {"n": 2, "mean_ms": 1.5}, "resumed_from": None}
    flat = flatten_fields(fields)
    assert flat == {"events.poses": "3", "sync.received./camera/color/image_raw": "4", "latency.n": "2",
                    "latency.mean_ms": "1.5", "resumed_from": "None"}
    assert input_counts("tracking_node", fields, TrackingNodeConfig()) == {
        "/camera/color/image_raw": 4, "/camera/depth/image_raw": 0, "/camera/color/camera_info": 0}
    assert input_counts("mapping_node", {"events": {"received": 7}}, MappingNodeConfig()) == {"/nis_slam/keyframe": 7}


# --------------------------------------------------------------------------- probe process


def _probe(argv: list[str]) -> int:
    """Record /diagnostics as JSON lines until SIGINT or --timeout."""
    return helpers.run_probe(argv, "nis_slam_test_diag_probe", _subscribe)


def _subscribe(node, emit, args) -> None:
    """The probe's subscriptions; ``emit(kind, **fields)`` writes one event."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for s in msg.status:
            emit("diagnostics", name=s.name, message=s.message, hardware_id=s.hardware_id,
                 level=int.from_bytes(s.level, "little") if isinstance(s.level, bytes) else int(s.level),
                 values={kv.key: kv.value for kv in s.values})

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics,
                             QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))


if __name__ == "__main__":
    if sys.argv[1:2] == ["probe"]:
        sys.exit(_probe(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} probe --events FILE --timeout S")
