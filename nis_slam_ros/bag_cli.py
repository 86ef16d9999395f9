"""``nis-slam-bag``: convert datasets to rosbag2, play, record and summarise bags.

    nis-slam-bag convert SRC BAG [--storage sqlite3|mcap] [--intrinsics fx,fy,cx,cy]
                         [--depth-scale S] [--depth-encoding 16UC1|32FC1] [--max-frames N]
                         [--dataset KIND] [--undistort] [--frame-id F]
    nis-slam-bag play BAG [--rate R] [--start-offset S] [--loop] [--topics T ...]
                          [--wait-for-subscribers N] [--wait-timeout S] [--delay S]
                          [--ack-timeout S]
    nis-slam-bag record BAG --topics T1 T2 ... [--duration S] [--max-messages N]
                            [--storage sqlite3|mcap]
    nis-slam-bag info BAG

Each command logs to stderr and prints its report as one JSON line on stdout; exit status 0
on success, 1 on a bad input or bag, 130 when play was stopped by SIGINT/SIGTERM. ``play``
and ``record`` use the project's Fast DDS profile and ``ROS_DOMAIN_ID`` from the environment.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import threading

from rosbags.rosbag2 import ReaderError, WriterError

from . import bag
from .node_runtime import exit_with_parent

log = logging.getLogger("nis_slam_bag")


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")


def _parser() -> argparse.ArgumentParser:
    from nis_slam_core.datasets.open import READERS

    parser = argparse.ArgumentParser(prog="nis-slam-bag", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("convert", help="dataset folder -> rosbag2")
    p.add_argument("src", help="TUM / Replica / ScanNet / 7-Scenes / synthetic folder")
    p.add_argument("bag", help="output bag folder (must not exist)")
    p.add_argument("--storage", choices=sorted(bag.STORAGES), default="sqlite3")
    p.add_argument("--intrinsics", type=_floats, metavar="FX,FY,CX,CY",
                   help="override the dataset's calibration (pixels, no distortion)")
    p.add_argument("--undistort", action="store_true",
                   help="undistort the images (TUM only) and publish the pinhole camera info")
    p.add_argument("--depth-scale", type=float, help="raw depth units per metre (override)")
    p.add_argument("--depth-encoding", choices=["16UC1", "32FC1"], default="16UC1",
                   help="16UC1: millimetres (default), 32FC1: metres")
    p.add_argument("--max-frames", type=int, help="convert only the first N frames")
    p.add_argument("--dataset", choices=sorted(READERS), help="dataset kind (default: inferred)")
    p.add_argument("--frame-id", default=bag.CAMERA_FRAME, help="camera frame id")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = sub.add_parser("play", help="publish a bag's messages on their recorded schedule")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    p.add_argument("--start-offset", type=float, default=0.0, help="skip the first S seconds")
    p.add_argument("--duration", type=float, help="play only the next S seconds of the bag")
    p.add_argument("--loop", action="store_true", help="play again and again until stopped")
    p.add_argument("--topics", nargs="+", help="only these topics")
    p.add_argument("--wait-for-subscribers", type=int, default=0, metavar="N",
                   help="first wait until every topic has N subscribers")
    p.add_argument("--wait-timeout", type=float, default=10.0, metavar="S",
                   help="give up waiting for subscribers after S seconds (default 10)")
    p.add_argument("--delay", type=float, default=0.0, metavar="S",
                   help="sleep S seconds before the first message")
    p.add_argument("--ack-timeout", type=float, default=bag.ACK_TIMEOUT_S, metavar="S",
                   help="at the end, wait up to S seconds for reliable subscribers to "
                        f"acknowledge everything (default {bag.ACK_TIMEOUT_S})")

    p = sub.add_parser("record", help="record topics (raw) into a new bag")
    p.add_argument("bag")
    p.add_argument("--topics", nargs="+", required=True)
    p.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument("--max-messages", type=int, help="stop after N messages in all")
    p.add_argument("--storage", choices=sorted(bag.STORAGES), default="sqlite3")

    p = sub.add_parser("info", help="summarise a bag")
    p.add_argument("bag")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
                        stream=sys.stderr)
    stop = threading.Event()
    try:
        if args.command == "convert":
            report = bag.convert_sequence(
                args.src, args.bag, storage=args.storage, intrinsics=args.intrinsics,
                depth_scale=args.depth_scale, max_frames=args.max_frames, kind=args.dataset,
                depth_encoding=args.depth_encoding, undistort=args.undistort,
                frame_id=args.frame_id,
                progress=not args.no_progress)
            log.info("wrote %d frames to %s in %.2f s (%.1f frames/s)", report.frames,
                     report.bag, report.seconds, report.frames_per_second)
        elif args.command == "play":
            bag.stop_on_signals(stop)
            exit_with_parent()
            report = bag.play_bag(args.bag, rate=args.rate, start_offset=args.start_offset, duration=args.duration,
                                  loop=args.loop, topics=args.topics,
                                  wait_for_subscribers=args.wait_for_subscribers,
                                  wait_timeout=args.wait_timeout, delay=args.delay,
                                  ack_timeout=args.ack_timeout, stop=stop)
            log.info("published %s in %.2f s (%d loop(s)); lateness mean %.2f ms, max %.2f ms",
                     report.published, report.seconds, report.loops, report.lateness_ms_mean,
                     report.lateness_ms_max)
        elif args.command == "record":
            bag.stop_on_signals(stop)
            exit_with_parent()
            report = bag.record_bag(
                args.bag, args.topics, duration=args.duration, storage=args.storage,
                max_messages=args.max_messages, stop=stop,
                on_ready=lambda: log.info("recording %s into %s", args.topics, args.bag))
            log.info("recorded %s into %s (%s)", report.messages, report.bag, report.stopped_by)
        else:
            report = bag.bag_info(args.bag)
    except (bag.BagError, ReaderError, WriterError, ValueError, FileNotFoundError) as e:
        log.error("%s", e)
        return 1
    out = report if isinstance(report, dict) else dataclasses.asdict(report)
    print(json.dumps(out), flush=True)
    if args.command == "play" and out["stopped"]:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
