"""segmentation_node: colour images -> ONNX segmentation (onnxruntime) -> /nis_slam/segmentation.

    segmentation_node --ros-args --params-file params.yaml      (or python -m nis_slam_ros.segmentation_node)

On the exact schedule it subscribes to ``topics.color`` (sensor_msgs/Image: rgb8, bgr8,
rgba8, bgra8, mono8) and segments every image; on ``slam.schedule: live`` it subscribes to
``topics.keyframe`` instead and segments only the keyframes and fusion views the tracking node
sends (the frames whose semantics are used), never in tracking's way. The callback only
queues the image (:class:`~nis_slam_core.keyframe_first_queue.KeyframeFirstQueue`: at most
``queue_size``, a full queue drops the oldest fusion view first, and keyframes alone may fill
``queue_size`` + ``slam.live.max_deferred_keyframes``, the burst of deferred keyframes sent
when the input ends; every drop counted); a worker thread
runs the model and publishes a nis_slam_msgs/Segmentation with the image's stamp and frame
id. Labels, confidence and class probabilities are all at the semantic resolution, 1 /
``slam.semantic.downsample`` of the camera's (a fusion view arrives at it already).
Images it cannot read are dropped with a counted log line; the node never stops on an input.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import Image

from nis_slam_core.keyframe_first_queue import KeyframeFirstQueue
from nis_slam_core.segmentation import (
    LabelMap,
    OnnxSegmenter,
    SegmentationError,
    SegmentationResult,
    SegmenterConfig,
    load_label_map,
)

from . import conversions as cv
from .node_config import DEFAULT_MODEL, SegmentationNodeConfig, declare_node_config, node_options, qos_profile
from .node_runtime import DropCounter, Latency, StatusReporter, Worker, lower_priority, run_node

NODE_NAME = "segmentation_node"


def model_files(cfg: SegmentationNodeConfig) -> tuple[Path, Path | None]:
    """(model path, label map path or None): ``model`` or the shipped default, ``label_map``
    or ``<model stem>.labels.yaml`` beside the model when that exists."""
    model = Path(cfg.model) if cfg.model else DEFAULT_MODEL
    if cfg.label_map:
        return model, Path(cfg.label_map)
    beside = model.with_name(model.stem + ".labels.yaml")
    return model, beside if beside.is_file() else None


def downsampled(result: SegmentationResult) -> SegmentationResult:
    """Labels and confidence recomputed at the probabilities' (reduced) resolution."""
    probs = result.probabilities
    if probs is None or probs.shape[:2] == result.labels.shape:
        return result
    return SegmentationResult(probs.argmax(-1).astype(np.uint16), probs.max(-1).astype(np.float32), probs)


class SegmentationNode(Node):
    def __init__(self):
        super().__init__(NODE_NAME, **node_options())
        self.cfg, self.slam_cfg = declare_node_config(self, SegmentationNodeConfig)
        lower_priority(self.cfg.nice, self.get_logger())
        cfg = self.cfg
        model, label_file = model_files(cfg)
        label_map: LabelMap | None = load_label_map(label_file) if label_file is not None else None
        self.segmenter = OnnxSegmenter(model, label_map, SegmenterConfig(
            input_height=cfg.input_height or None, input_width=cfg.input_width or None,
            num_threads=cfg.threads, probabilities_downsample=self.slam_cfg.semantic.downsample))
        self.class_names: list[str] | None = (list(self.segmenter.label_map.names)
                                              if self.segmenter.label_map is not None else None)
        self.get_logger().info(
            f"model {model} ({self.segmenter.output_format}, {cfg.threads} thread(s), providers "
            f"{self.segmenter.providers}); classes {self.class_names or 'from the first output'}")
        self.counter = DropCounter(self.get_logger())
        self.latency = Latency()
        # (received, image, (h, w) out)
        self.queue: KeyframeFirstQueue[tuple[float, Image, tuple[int, int] | None]] = KeyframeFirstQueue(
            cfg.queue_size, cfg.queue_size + self.slam_cfg.live.max_deferred_keyframes)
        self.cond = threading.Condition()
        self.busy = False
        t = cfg.topics
        self.pub = self.create_publisher(cv.SegmentationMsg, t.segmentation.name, qos_profile(t.segmentation))
        self.status = StatusReporter(self, cfg, NODE_NAME)  # status topic, /diagnostics + watchdog, progress log
        self.worker = Worker("segmentation", self._step, self.get_logger(), self.counter)
        group = MutuallyExclusiveCallbackGroup()
        self.live = self.slam_cfg.schedule == "live"
        if self.live:
            self.create_subscription(cv.KeyframeMsg, t.keyframe.name, self._on_keyframe, qos_profile(t.keyframe),
                                     callback_group=group)
        else:
            self.create_subscription(Image, t.color.name, self._on_color, qos_profile(t.color), callback_group=group)
        self.create_timer(cfg.status_period, self._publish_status, callback_group=MutuallyExclusiveCallbackGroup())

    def start(self) -> None:
        self.worker.start()

    def shutdown(self) -> None:
        with self.cond:
            self.cond.notify_all()
        self.worker.stop()

    # ------------------------------------------------------------------ callbacks
    def _on_keyframe(self, msg) -> None:
        """A keyframe (full resolution: the semantic size from its intrinsics) or a fusion
        view (already at the semantic resolution)."""
        if msg.is_keyframe:
            w, h = msg.color.width, msg.color.height
            d = self.slam_cfg.semantic.downsample
            size = (max(1, h // d), max(1, w // d))
        else:
            size = (msg.color.height, msg.color.width)
        self._queue(msg.color, size, msg.is_keyframe)

    def _on_color(self, msg: Image) -> None:
        self._queue(msg, None, False)

    def _queue(self, msg: Image, size: tuple[int, int] | None, keyframe: bool) -> None:
        self.counter.count("received")
        with self.cond:
            dropped = self.queue.push((time.monotonic(), msg, size), keyframe)
            if dropped is not None:
                self.counter.drop("queue_overflow", f"segmentation busy, {len(self.queue)} image(s) queued: "
                                  f"{'a keyframe' if dropped.keyframe else 'a fusion view'} is dropped")
            self.cond.notify()

    def _step(self) -> None:
        with self.cond:
            if not self.queue:
                self.busy = False
                self.cond.wait(0.1)
                return
            received, msg, size = self.queue.pop().item
            self.busy = True
        stamp = cv.stamp_to_ns(msg.header.stamp)
        try:
            rgb = cv.image_to_rgb(msg)
        except cv.ConversionError as exc:
            self.counter.drop("bad_image", f"colour image at {stamp} ns: {exc}")
            return
        try:
            result = downsampled(self.segmenter.segment(rgb, size))
        except (SegmentationError, ValueError) as exc:
            self.counter.drop("inference_error", f"image at {stamp} ns: {exc}")
            return
        if self.class_names is None:
            self.class_names = [f"class_{i}" for i in range(result.n_classes)]
        self.pub.publish(cv.segmentation_to_msg(result, self.class_names, stamp, msg.header.frame_id))
        self.counter.count("published")
        self.latency.add(time.monotonic() - received)

    def _publish_status(self) -> None:
        with self.cond:
            queued, busy = len(self.queue), self.busy
        counts = self.counter.snapshot()
        fields = counts | {"queued": queued, "idle": not busy and not queued, "latency": self.latency.report(),
                           "connected": self.pub.get_subscription_count() > 0}
        self.status.report(fields, lambda: (
            f"segmented {counts['events'].get('published', 0)} of {counts['events'].get('received', 0)} images, "
            f"drops {counts['drops']}, latency {self.latency.report()}"))


def main(argv: list[str] | None = None) -> int:
    return run_node(SegmentationNode, argv)


if __name__ == "__main__":
    sys.exit(main())
