"""One side of the two-process DDS test of nis_slam_msgs (run by test_msgs_dds.py).

    python dds_peer.py echo   --seed S --prefix P --timeout T
    python dds_peer.py driver --seed S --prefix P --timeout T --repeats R

echo:   subscribes to <P>/<sample>/ping for every sample of msg_samples, checks each received
        message field by field against its own copy of the samples, publishes it back on
        <P>/<sample>/pong, serves the nis_slam_msgs services, and exits when a message
        arrives on <P>/done, printing a JSON report.
driver: publishes every sample, waits for its echo and compares it with what it sent (the
        map update `repeats` times, for its round-trip time), calls the services, sends
        <P>/done and prints a JSON report.

The environment must already hold the project's DDS settings (nis_slam_ros.dds.dds_environ);
every wait has a deadline; the exit status is 0 only if everything matched.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import rclpy
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

import msg_samples

QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)


def _shm_segment_bytes() -> int:
    """Size of the largest Fast DDS shared-memory segment this process maps, bytes."""
    largest = 0
    for line in Path("/proc/self/maps").read_text().splitlines():
        fields = line.split()
        if len(fields) >= 6 and fields[5].startswith("/dev/shm/fastrtps_"):
            start, end = (int(x, 16) for x in fields[0].split("-"))
            largest = max(largest, end - start)
    return largest


def _spin_until(executor: SingleThreadedExecutor, done, deadline: float) -> bool:
    while not done():
        if time.monotonic() > deadline:
            return False
        executor.spin_once(timeout_sec=0.02)
    return True


def _environment_report() -> dict:
    return {
        "rmw": rclpy.get_rmw_implementation_identifier(),
        "profile": os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", ""),
        "domain_id": os.environ.get("ROS_DOMAIN_ID", ""),
        "shm_segment_bytes": _shm_segment_bytes(),
    }


def run_echo(args, node, executor) -> dict:
    expected = msg_samples.build_samples(args.seed)
    report = {"received": {}, "mismatches": {}, "service_calls": []}
    done = []
    keep = []

    def make_callback(name, pub):
        def callback(msg):
            report["received"][name] = report["received"].get(name, 0) + 1
            diffs = msg_samples.field_differences(expected[name], msg)
            if diffs:
                report["mismatches"][name] = diffs[:20]
            pub.publish(msg)
        return callback

    for name, msg_type in msg_samples.SAMPLE_TYPES.items():
        pub = node.create_publisher(msg_type, f"{args.prefix}/{name}/pong", QOS)
        keep.append(node.create_subscription(
            msg_type, f"{args.prefix}/{name}/ping", make_callback(name, pub), QOS))

    def make_server(name):
        def serve(request, response):
            report["service_calls"].append(name)
            return msg_samples.service_response(name, request)
        return serve

    for name, (srv_type, _) in msg_samples.service_requests(args.seed).items():
        keep.append(node.create_service(srv_type, f"{args.prefix}/{name}", make_server(name)))
    keep.append(node.create_subscription(
        String, f"{args.prefix}/done", lambda msg: done.append(msg.data), QOS))

    report["ready"] = True
    finished = _spin_until(executor, lambda: bool(done), time.monotonic() + args.timeout)
    report["done_received"] = finished
    report["ok"] = (finished and not report["mismatches"]
                    and set(report["received"]) == set(msg_samples.SAMPLE_TYPES))
    return report


def run_driver(args, node, executor) -> dict:
    samples = msg_samples.build_samples(args.seed)
    deadline = time.monotonic() + args.timeout
    report = {"samples": {}, "services": {}}
    received = {}
    pubs, subs = {}, {}
    for name, msg_type in msg_samples.SAMPLE_TYPES.items():
        pubs[name] = node.create_publisher(msg_type, f"{args.prefix}/{name}/ping", QOS)
        subs[name] = node.create_subscription(
            msg_type, f"{args.prefix}/{name}/pong",
            lambda msg, name=name: received.setdefault(name, []).append(
                (time.perf_counter(), msg)), QOS)
    done_pub = node.create_publisher(String, f"{args.prefix}/done", QOS)
    clients = {name: (node.create_client(srv_type, f"{args.prefix}/{name}"), request)
               for name, (srv_type, request) in msg_samples.service_requests(args.seed).items()}

    t0 = time.perf_counter()
    matched = _spin_until(executor, lambda: (
        all(p.get_subscription_count() >= 1 for p in pubs.values())
        and all(s.get_publisher_count() >= 1 for s in subs.values())
        and done_pub.get_subscription_count() >= 1
        and all(c.service_is_ready() for c, _ in clients.values())), deadline)
    report["discovery_s"] = time.perf_counter() - t0
    if not matched:
        report["error"] = "peers not matched before the deadline"
        report["ok"] = False
        return report

    for name, msg in samples.items():
        rounds = args.repeats if name == "map_update" else 1
        times, diffs = [], []
        for _ in range(rounds):
            received.pop(name, None)
            sent = time.perf_counter()
            pubs[name].publish(msg)
            if not _spin_until(executor, lambda: name in received, deadline):
                diffs.append("no echo before the deadline")
                break
            arrived, echo = received[name][0]
            times.append(arrived - sent)
            diffs += msg_samples.field_differences(msg, echo)
        report["samples"][name] = {
            "type": type(msg).__name__,
            "payload_bytes": msg_samples.payload_bytes(msg),
            "round_trips": len(times),
            "rtt_median_s": statistics.median(times) if times else None,
            "rtt_min_s": min(times) if times else None,
            "mismatches": diffs[:20],
        }
        if hasattr(msg, "color"):
            report["samples"][name]["color_size"] = [msg.color.width, msg.color.height]

    for name, (client, request) in clients.items():
        future = client.call_async(request)
        if not _spin_until(executor, future.done, deadline):
            report["services"][name] = ["no response before the deadline"]
            continue
        expected = msg_samples.service_response(name, request)
        report["services"][name] = msg_samples.field_differences(expected, future.result())

    done_pub.publish(String(data="done"))
    # Give the reliable writer a moment to deliver "done" before this participant goes away.
    _spin_until(executor, lambda: done_pub.wait_for_all_acked(
        Duration(seconds=0.05)), deadline)
    report["ok"] = (
        all(s["round_trips"] == (args.repeats if n == "map_update" else 1) and not s["mismatches"]
            for n, s in report["samples"].items())
        and len(report["services"]) == len(clients)
        and not any(report["services"].values()))
    return report


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("role", choices=["echo", "driver"])
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--prefix", required=True, help="topic/service name prefix")
    parser.add_argument("--timeout", type=float, required=True, help="overall deadline, s")
    parser.add_argument("--repeats", type=int, default=5, help="map update round trips")
    args = parser.parse_args()

    rclpy.init()
    node = rclpy.create_node(f"nis_slam_dds_test_{args.role}")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        run = run_echo if args.role == "echo" else run_driver
        report = run(args, node, executor)
        report["environment"] = _environment_report()
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.shutdown()
    print(json.dumps(report), flush=True)
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
