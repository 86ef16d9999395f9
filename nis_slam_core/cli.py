"""The ``nis-slam`` command line: run NIS-SLAM offline on a dataset folder, evaluate results.

    nis-slam run PATH --out DIR [--overwrite] [--strict] [--dataset KIND] [--config FILE]
                 [--intrinsics fx,fy,cx,cy | --default-intrinsics]
                 [--depth-scale S] [--max-frames N] [--gt-poses] [--no-undistort]
                 [--labels-dir DIR [--confidence-dir DIR] --classes FILE | --segmenter MODEL.onnx [--classes FILE]
                  | --noisy-labels]
                 [--semantic-eval-frames N] [--live [--rate R]]
    nis-slam eval --out DIR [--trajectory FILE --gt-trajectory FILE] [--mesh FILE --gt-mesh FILE]
    nis-slam render CHECKPOINT --poses FILE --out DIR [--intrinsics fx,fy,cx,cy] [--size WxH]
                 [--tile N] [--prepass F] [--device DEV]
    nis-slam ar CHECKPOINT --frame N --object MESH --at x,y,z [--object MESH --at x,y,z ...]
                 [--scale S ...] [--color r,g,b] [--sequence PATH [--dataset KIND]]
                 [--trajectory FILE] --out FILE.png [--tile N] [--device DEV]

Exit status: 0 done; 1 the run could not produce a result (no usable frame, ``--strict`` stop,
an output that could not be written); 2 bad arguments or input (a clear message, no
traceback); 130 interrupted (the results so far are written). ``run`` writes into a new or
empty ``--out`` folder (``--overwrite`` first removes a previous run's outputs there), each
file atomically (temporary file + rename), so a crash or a full disk leaves either the
previous complete file or none. A frame whose images cannot be read is a logged, counted drop
(``unreadable`` in metrics.json) unless ``--strict``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from .config import ConfigError, SlamConfig, load_config, save_config
from .datasets import DatasetError, open_sequence, undistorted
from .datasets.base import RGBDSequence, read_label_image
from .eval.ate import Trajectory, evaluate_ate, read_tum_trajectory, write_tum_trajectory
from .fileio import atomic_path, atomic_write_text
from .geometry import Intrinsics
from .map_folder import write_map_files, write_mesh_files
from .mesh import default_palette, read_ply
from .segmentation import LabelMap, OnnxSegmenter, SegmentationError, SegmenterConfig
from .segmentation import label_map_from_names, load_label_map
from .segmentation.noisy import NoiseConfig, NoisySegmenter
from .semantics2d import Semantics2D
from .live import LiveSlam, replay
from .slam import Slam

log = logging.getLogger("nis_slam")
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
RUN_OUTPUTS = ("config.yaml", "trajectory.txt", "map.npz", "mesh.ply", "semantic_mesh.ply", "metrics.json",
               "trajectory.png", "semantic_views.png")
"""The files ``nis-slam run`` writes into ``--out`` (what ``--overwrite`` removes first)."""
MAX_RENDER_SIDE = 8192  # pixels per image side of ``render`` / ``ar``
MAX_RENDER_PIXELS = 4096 * 4096  # pixels per rendered image (a float RGB image of 200 MB)


def _positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _input_file(path: str, flag: str) -> Path:
    """``path`` as an existing regular file, else a clear error naming ``flag``."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{flag} {p}: is a folder, expected a file")
    if not p.is_file():
        raise FileNotFoundError(f"{flag} {p}: no such file")
    return p


def _output_file(path: str, flag: str) -> Path:
    """``path`` as a file to write: not an existing folder, in an existing folder."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{flag} {p}: is a folder, expected a file name")
    if not p.parent.is_dir():
        raise FileNotFoundError(f"{flag} {p}: folder {p.parent} does not exist")
    return p


def prepare_run_folder(path: str, overwrite: bool) -> Path:
    """The ``run`` output folder, created: a new or empty folder; with ``overwrite``, a
    previous run's outputs (:data:`RUN_OUTPUTS`) in it are removed first, so no old map is
    left beside a new config. A file, or a non-empty folder without ``overwrite``, is an error."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, expected a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise ValueError(f"--out {out}: the folder is not empty; give a new folder or --overwrite "
                             "(removes a previous run's outputs there)")
        for name in RUN_OUTPUTS:
            (out / name).unlink(missing_ok=True)
        log.warning("--overwrite: removed the previous run's outputs in %s", out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def _floats(text: str, n: int, name: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n:
        raise argparse.ArgumentTypeError(f"{name}: expected {n} comma-separated numbers, got {text!r}")
    return values


def read_classes(path: Path) -> list[str]:
    """Class names from a YAML file: a list of names, or a mapping with ``classes`` / ``names``
    (entries may be names or ``{name: ...}`` mappings)."""
    data = yaml.safe_load(Path(path).read_text())
    if isinstance(data, dict):
        data = data.get("classes", data.get("names"))
    if not isinstance(data, list) or not data:
        raise ValueError(f"{path}: expected a list of class names (or a 'classes' list)")
    return [str(c["name"]) if isinstance(c, dict) else str(c) for c in data]


def _config_for(kind: str, path: str | None) -> SlamConfig:
    """configs/<kind>.yaml (the paper's per-dataset defaults) under an optional user file."""
    cfg = SlamConfig()
    default = CONFIG_DIR / f"{kind}.yaml"
    if default.is_file():
        cfg = load_config(default, cfg)
    if path:
        cfg = load_config(path, cfg)
    return cfg


def _segmenter_label_map(model: Path, classes: str | None) -> LabelMap | None:
    """The segmenter's classes: --classes FILE (a label map, or a plain list of names), else
    ``<model>.labels.yaml``, else ``labels.yaml`` next to the model; None: the model file's own
    class names (its metadata)."""
    if classes:
        data = yaml.safe_load(Path(classes).read_text())
        return label_map_from_names(read_classes(Path(classes))) if isinstance(data, list) else load_label_map(classes)
    for path in (model.with_suffix(".labels.yaml"), model.parent / "labels.yaml"):
        if path.is_file():
            return load_label_map(path)
    return None


def _open_segmenter(args, seq, cfg: SlamConfig) -> OnnxSegmenter:
    """The --segmenter model on onnxruntime (cfg.threads threads), probabilities at the
    semantic resolution; its classes must be the dataset's ground-truth classes, if any."""
    model = Path(args.segmenter)
    seg = OnnxSegmenter(model, _segmenter_label_map(model, args.classes),
                        SegmenterConfig(num_threads=cfg.threads, probabilities_downsample=cfg.semantic.downsample))
    if seg.label_map is None:
        raise ValueError(f"{model}: the model names no classes; give --classes FILE or put "
                         f"{model.with_suffix('.labels.yaml').name} next to it")
    names = list(seg.label_map.names)
    gt = list(getattr(seq, "class_names", None) or [])
    if gt and names != gt:
        raise ValueError(f"the segmenter's classes {names} are not the dataset's ground-truth classes {gt}; "
                         "give --classes with a label map whose model_classes map the model's classes onto them")
    return seg


def _frame_semantics(args, seq, frame, n_classes: int, segmenter: OnnxSegmenter | NoisySegmenter | None
                     ) -> tuple[Semantics2D | None, np.ndarray | None]:
    """(the frame's 2-D semantics, its label map [H,W] at full resolution), or (None, None)."""
    if isinstance(segmenter, NoisySegmenter):
        if frame.labels_gt is None:
            raise DatasetError(f"--noisy-labels: frame {frame.index} has no ground-truth labels")
        res = segmenter.segment(frame.labels_gt, frame.index)
        return Semantics2D(res.probabilities, res.confidence), res.labels
    if segmenter is not None:
        res = segmenter.segment(frame.color)
        return Semantics2D(res.probabilities, res.confidence), res.labels
    if not args.labels_dir:
        return None, None
    stem = seq.frame_files(frame.index)[0].stem
    labels = read_label_image(Path(args.labels_dir) / f"{stem}.png")
    conf = None
    if args.confidence_dir:
        conf = read_label_image(Path(args.confidence_dir) / f"{stem}.png").astype(np.float32) / 255.0
    return Semantics2D.from_labels(labels, n_classes, conf), labels


def _semantic_evaluation(args, seq, classes: list[str], n: int):
    """A :class:`~.eval.semantic_views.SemanticEvaluation` when the run has 2-D semantics and
    the sequence has ground-truth labels of the same classes; else None."""
    from .eval.semantic_views import SemanticEvaluation

    given = bool(args.segmenter or args.labels_dir or args.noisy_labels)
    if not given or args.semantic_eval_frames <= 0 or n == 0 or seq[0].labels_gt is None:
        return None
    gt = list(getattr(seq, "class_names", None) or [])
    if gt and classes != gt:
        log.warning("classes %s differ from the ground truth's %s: no semantic evaluation", classes, gt)
        return None
    return SemanticEvaluation(seq.intrinsics, classes, n, args.semantic_eval_frames)


def _plot_trajectory(out: Path, est: Trajectory, gt: Trajectory | None, errors: np.ndarray | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2 if errors is not None else 1, figsize=(11 if errors is not None else 6, 5))
    ax = axes[0] if errors is not None else axes
    p = est.positions
    ax.plot(p[:, 0], p[:, 1], label="NIS-SLAM", lw=1.5)
    if gt is not None:
        ax.plot(gt.positions[:, 0], gt.positions[:, 1], "--", label="ground truth", lw=1.0)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("trajectory (top view)")
    ax.axis("equal")
    ax.legend()
    if errors is not None:
        axes[1].plot(errors * 100)
        axes[1].set_xlabel("frame")
        axes[1].set_ylabel("position error [cm]")
        axes[1].set_title("ATE over time")
    fig.tight_layout()
    with atomic_path(out / "trajectory.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def open_input(args) -> RGBDSequence:
    """The ``run`` input sequence. ``--intrinsics fx,fy,cx,cy`` are for the images' size; a TUM
    folder naming no camera needs them, a camera file (camera.yaml / intrinsics.txt, see
    :func:`~.datasets.base.read_camera_file`) or ``--default-intrinsics``. Distorted TUM
    (Freiburg 1 / 2) images are undistorted with the published coefficients unless
    ``--no-undistort``, as the tracking node does with a distorted CameraInfo: the core's
    camera is a pinhole (the Freiburg lenses' distortion otherwise costs accuracy)."""
    intr = _floats(args.intrinsics, 4, "--intrinsics") if args.intrinsics else None
    if intr is not None and args.default_intrinsics:
        raise ValueError("--intrinsics and --default-intrinsics exclude each other")
    seq = open_sequence(args.path, kind=args.dataset, intrinsics=intr, depth_scale=args.depth_scale,
                        default_intrinsics=args.default_intrinsics)
    if seq.intrinsics.has_distortion and not args.no_undistort:
        log.info("undistorting the images (distortion %s)", list(seq.intrinsics.distortion))
        seq = undistorted(seq)
    return seq


def _run_live(args, seq, cfg: SlamConfig, n_classes: int, segmenter, bounds, n: int):
    """The live schedule on the first ``n`` frames, replayed at ``args.rate`` x their
    recorded pace (frames decoded into memory first, as a camera driver would deliver them):
    (LiveSlam, unreadable frames, interrupted)."""
    from tqdm import tqdm

    frames, unreadable = [], []
    for i in tqdm(range(n), desc=f"loading {seq.name}", unit="frame"):
        try:
            f = seq[i]
        except (DatasetError, OSError) as exc:  # a corrupt / missing image: this frame only
            unreadable.append(i)
            log.warning("frame %d dropped (unreadable): %s", i, exc)
            continue
        frames.append((i, float(f.timestamp), f.color, f.depth))

    def semantics(index: int) -> Semantics2D | None:
        return _frame_semantics(args, seq, seq[index], n_classes, segmenter)[0]

    wants = segmenter is not None or bool(args.labels_dir)
    slam = LiveSlam(cfg, seq.intrinsics, n_classes, bounds=bounds, initial_pose=seq.poses_gt[0] if n else None,
                    semantics=semantics if wants else None)
    interrupted = False
    bar = tqdm(total=n, desc=f"NIS-SLAM live {seq.name} x{args.rate:g}", unit="frame")
    try:
        replay(slam, iter(frames), rate=args.rate, progress=lambda k: bar.update(k - bar.n))
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted: finishing the map and writing what was computed so far")
    finally:
        bar.close()
    t0 = time.perf_counter()
    slam.finish()
    slam.stats.finish_s = time.perf_counter() - t0
    return slam, unreadable, interrupted


def _live_metrics(slam: LiveSlam, seq, n: int, out: Path) -> dict:
    """Live figures: frames with a pose, skipped, latency, tracking states, and the ATE of the
    poses as they were produced (written to ``trajectory_live.txt``)."""
    st = slam.stats
    lat = np.array(st.latencies) * 1e3
    ids, poses = slam.as_published()
    live = Trajectory(np.array([float(seq.timestamps[i]) for i in ids]), poses)
    write_tum_trajectory(out / "trajectory_live.txt", live)
    report = {"offered": st.offered, "with_pose": len(ids), "pose_fraction": round(len(ids) / max(st.offered, 1), 4),
              "skipped": st.skipped, "dropped": st.dropped, "states": st.states, "keyframes": st.keyframes,
              "map_versions": st.map_versions, "first_map_s": st.first_map_s, "finish_s": round(st.finish_s, 2),
              "latency_ms_p50": round(float(np.percentile(lat, 50)), 1) if len(lat) else None,
              "latency_ms_p95": round(float(np.percentile(lat, 95)), 1) if len(lat) else None}
    gt_poses = [seq.poses_gt[i] for i in ids]
    if len(ids) >= 3 and all(p is not None for p in gt_poses):
        report["ate_as_published"] = evaluate_ate(live, Trajectory(live.timestamps, np.stack(gt_poses))).as_report()
    return report


def cmd_run(args) -> int:
    from tqdm import tqdm

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, expected a folder")
    seq = open_input(args)
    cfg = _config_for(seq.kind, args.config)
    if args.gt_poses:
        cfg.mapping.optimize_poses = False
    if args.live and args.gt_poses:
        raise ValueError("--live tracks the camera: it cannot take --gt-poses")
    if args.rate <= 0:
        raise ValueError(f"--rate must be > 0, got {args.rate}")
    cfg.schedule = "live" if args.live else "exact"
    if args.semantic_eval_frames < 0:
        raise ValueError(f"--semantic-eval-frames must be >= 0 (0 = off), got {args.semantic_eval_frames}")
    if sum(bool(a) for a in (args.segmenter, args.labels_dir or args.confidence_dir, args.noisy_labels)) > 1:
        raise ValueError("--segmenter, --labels-dir/--confidence-dir and --noisy-labels are mutually exclusive: "
                         "take the 2-D semantics from one source")
    segmenter = _open_segmenter(args, seq, cfg) if args.segmenter else None
    if segmenter is not None:
        classes = list(segmenter.label_map.names)
    elif args.noisy_labels:
        classes = list(getattr(seq, "class_names", None) or [])
        if not classes or seq[0].labels_gt is None:
            raise ValueError("--noisy-labels needs a dataset with ground-truth labels and class names (synthetic)")
        segmenter = NoisySegmenter(len(classes), NoiseConfig(seed=cfg.seed), cfg.semantic.downsample)
    else:
        classes = read_classes(args.classes) if args.classes else list(getattr(seq, "class_names", None) or [])
    if args.labels_dir and not classes:
        raise ValueError("--labels-dir needs --classes FILE")
    n_classes = len(classes) if classes else cfg.semantic.n_classes
    cfg.semantic.n_classes = n_classes
    import torch

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = prepare_run_folder(args.out, args.overwrite)
    save_config(cfg, out / "config.yaml")
    cam: Intrinsics = seq.intrinsics
    room = getattr(seq, "room_bounds", None)  # synthetic scenes know their extent
    bounds = None if room is None else np.stack([room[0] - 0.5, room[1] + 0.5])
    n = len(seq) if args.max_frames is None else min(len(seq), args.max_frames)
    sem_eval = _semantic_evaluation(args, seq, classes, n)
    viewer = _run_viewer(args, cam, bounds, seq.poses_gt[0] if len(seq) else None)  # --viewer
    unreadable: list[int] = []
    stopped: str | None = None
    t0 = time.perf_counter()
    interrupted = False
    # Ctrl-C / SIGINT ends the run with its results written, also where SIGINT came ignored (a
    # background job of a non-interactive shell inherits SIG_IGN, and Python keeps it).
    previous_handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    if args.live:
        torch.set_num_threads(1)  # tracking and mapping threads: one core each
        slam, unreadable, interrupted = _run_live(args, seq, cfg, n_classes, segmenter, bounds, n)
        if sem_eval is not None:
            for i in filter(sem_eval.wants, range(n)):
                if i in unreadable:
                    continue
                frame = seq[i]
                if frame.pose_gt is not None:
                    sem_eval.add(i, frame.color, frame.depth, frame.labels_gt,
                                 _frame_semantics(args, seq, frame, n_classes, segmenter)[1], frame.pose_gt)
    else:
        slam = Slam(cfg, cam, n_classes, bounds=bounds, use_gt_poses=args.gt_poses,
                    initial_pose=seq.poses_gt[0] if len(seq) else None)
    try:
        for i in (tqdm(range(n), desc=f"NIS-SLAM {seq.name}", unit="frame") if not args.live else ()):
            try:
                frame = seq[i]
                sem, labels_2d = _frame_semantics(args, seq, frame, n_classes, segmenter)
            except (DatasetError, OSError) as exc:  # a corrupt / missing image: this frame only
                if args.strict:
                    stopped = f"frame {i}: {exc}"
                    log.error("--strict: stopping at unreadable %s; writing the results so far", stopped)
                    break
                unreadable.append(i)
                log.warning("frame %d dropped (unreadable): %s", i, exc)
                continue
            if sem_eval is not None and sem_eval.wants(i) and frame.pose_gt is not None:
                sem_eval.add(i, frame.color, frame.depth, frame.labels_gt, labels_2d, frame.pose_gt)
            res = slam.process(i, frame.color, frame.depth, sem, frame.pose_gt)
            if viewer is not None:
                viewer.frame(frame, res, slam)
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted: writing what was computed so far")
    # the results are written whatever further Ctrl-Cs come meanwhile
    signal.signal(signal.SIGINT, lambda *_: log.warning("still writing the results; Ctrl-C is ignored until done"))
    try:
        code = _write_results(args, out, seq, cfg, slam, segmenter, sem_eval, classes, n_classes, n, unreadable, stopped, interrupted, time.perf_counter() - t0)
    finally:
        signal.signal(signal.SIGINT, previous_handler)
    if viewer is not None and slam.mapper is not None and slam.mapper.model is not None:
        _finish_viewer(viewer, slam, slam.mesh(class_names=classes or None), n, args.viewer_hold)
    return code


def _write_results(args, out: Path, seq, cfg: SlamConfig, slam: Slam | LiveSlam, segmenter, sem_eval, classes: list[str],
                   n_classes: int, n: int, unreadable: list[int], stopped: str | None,
                   interrupted: bool, wall: float) -> int:
    """Write the run's outputs into ``out``, each atomically, metrics.json last; the exit code."""
    cam: Intrinsics = seq.intrinsics
    if slam.mapper is None or slam.mapper.model is None:
        log.error("no frame could be used (%d unreadable); nothing written but config.yaml", len(unreadable))
        return 1
    # the stamps of the trajectory's own frames: an interrupt may come between a frame's pose
    # and anything the loop does after it
    ids, poses = slam.trajectory()
    stamps = [float(seq.timestamps[i]) for i in ids]
    est = Trajectory(np.asarray(stamps), poses)
    with atomic_path(out / "trajectory.txt") as tmp:
        write_tum_trajectory(tmp, est)
    # the map folder (nis_slam_core/map_folder.py): the mapping node's load_map goes on from it
    keyframe_stamps = {int(i): round(float(seq.timestamps[i]) * 1e9) for i in slam.mapper.frame_indices}
    write_map_files(out, slam.mapper, keyframe_stamps, classes)
    mesh = slam.mesh(class_names=classes or None)
    write_mesh_files(out, mesh)
    metrics: dict = {"schedule": cfg.schedule, "frames": len(stamps), "dropped": slam.dropped, "lost": slam.lost,
                     "unreadable": len(unreadable), "unreadable_frames": unreadable[:100], "wall_s": wall,
                     "map_bytes": slam.mapper.model.size_bytes(), "interrupted": interrupted}
    if stopped is not None:
        metrics["stopped"] = stopped
    if args.live:
        metrics["live"] = _live_metrics(slam, seq, n, out)
    gt = None
    gt_poses = [p for p in seq.poses_gt[: n]]
    if not args.gt_poses and all(p is not None for p in gt_poses) and len(stamps) >= 3:
        gt = Trajectory(np.asarray(seq.timestamps[: n], dtype=np.float64), np.stack(gt_poses))
        ate = evaluate_ate(est, gt)
        metrics["ate"] = ate.as_report()
        _plot_trajectory(out, est, gt, ate.errors)
    else:
        _plot_trajectory(out, est, None, None)
    gt_mesh = getattr(seq, "mesh_path", None)
    if gt_mesh is not None and Path(gt_mesh).is_file() and not mesh.is_empty:
        from .eval.mesh_metrics import cull_reconstruction, mesh_metrics

        gt_poses_used = np.stack([seq.poses_gt[i] for i in range(0, n, max(1, n // 50))])
        gt_m = cull_reconstruction(read_ply(gt_mesh), gt_poses_used, cam, max_depth=cfg.render.far)
        metrics["mesh"] = mesh_metrics(mesh, gt_m).as_report()
    if sem_eval is not None and sem_eval.views:
        sem_eval.render(slam.mapper.model)
        metrics["semantic"] = sem = sem_eval.report()
        colors = getattr(seq, "class_colors", None)
        if colors is None or len(colors) != n_classes:
            colors = segmenter.label_map.colors if isinstance(segmenter, OnnxSegmenter) else default_palette(n_classes)
        _write_image(out / "semantic_views.png", sem_eval.picture(colors))
        log.info("semantics on %d frames at %s: 2-D input mIoU %.4f, 3-D field mIoU %.4f", len(sem["frames"]),
                 sem["resolution"], sem["input_2d"]["miou"], sem["field_3d"]["miou"])
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
    print(json.dumps({k: v for k, v in metrics.items() if not isinstance(v, (dict, list))} | {"out": str(out)}))
    return 130 if interrupted else 1 if stopped is not None else 0


def _run_viewer(args, camera: Intrinsics, bounds: np.ndarray | None, first_pose: np.ndarray | None):
    """The live web viewer of ``--viewer`` (nis_slam_core/viewer.py) looking at the map box
    (or the first camera), or None."""
    if not args.viewer:
        return None
    from .viewer import LiveViewer, RunViewer

    if bounds is not None:
        look_at, extent = bounds.mean(axis=0), float(np.max(bounds[1] - bounds[0]))
    else:
        look_at, extent = (np.zeros(3) if first_pose is None else first_pose[:3, 3]), 4.0
    live = LiveViewer(web_port=args.viewer_port, grpc_port=args.viewer_port + 1, look_at=look_at, extent=extent)
    log.info("live viewer: open %s", live.url)
    print(json.dumps({"viewer": live.url}), flush=True)
    return RunViewer(live, camera)


def _finish_viewer(viewer, slam, mesh, index: int, hold: float) -> None:
    """Show the final trajectory and mesh, then keep serving them ``hold`` s (Ctrl-C ends it)."""
    viewer.finish(slam, mesh, index)
    if hold > 0:
        log.info("viewer: serving the finished run for %.0f s (Ctrl-C to stop)", hold)
        try:
            time.sleep(hold)
        except KeyboardInterrupt:
            pass


def cmd_eval(args) -> int:
    result: dict = {}
    out = _output_file(args.out, "--out") if args.out else None
    if args.trajectory:
        if not args.gt_trajectory:
            raise ValueError("--trajectory needs --gt-trajectory")
        result["ate"] = evaluate_ate(read_tum_trajectory(_input_file(args.trajectory, "--trajectory")),
                                     read_tum_trajectory(_input_file(args.gt_trajectory, "--gt-trajectory"))).as_report()
    if args.mesh:
        if not args.gt_mesh:
            raise ValueError("--mesh needs --gt-mesh")
        from .eval.mesh_metrics import mesh_metrics

        result["mesh"] = mesh_metrics(read_ply(_input_file(args.mesh, "--mesh")),
                                      read_ply(_input_file(args.gt_mesh, "--gt-mesh"))).as_report()
    if not result:
        raise ValueError("nothing to evaluate: give --trajectory/--gt-trajectory and/or --mesh/--gt-mesh")
    text = json.dumps(result, indent=2)
    if out is not None:
        atomic_write_text(out, text)
    print(text)
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size: expected WxH, e.g. 640x480, got {text!r}") from None
    return w, h


def _check_render_size(cam: Intrinsics, source: str) -> Intrinsics:
    """``cam`` if its image is within :data:`MAX_RENDER_SIDE` / :data:`MAX_RENDER_PIXELS`."""
    if max(cam.width, cam.height) > MAX_RENDER_SIDE or cam.width * cam.height > MAX_RENDER_PIXELS:
        raise ValueError(f"{source}: a {cam.width}x{cam.height} image is too large to render (at most "
                         f"{MAX_RENDER_SIDE} pixels a side and {MAX_RENDER_PIXELS} in all, e.g. 4096x4096)")
    return cam


def _render_camera(meta: dict, intrinsics: str | None, size: str | None) -> Intrinsics:
    """The camera of ``render``/``ar``: --intrinsics/--size over the checkpoint's stored ones
    (--size alone rescales the stored intrinsics)."""
    stored = (meta.get("extra") or {}).get("intrinsics")
    wh = _size(size) if size else None
    if wh is not None:
        _check_render_size(Intrinsics(1.0, 1.0, 0.0, 0.0, *wh), f"--size {size}")
    if stored is not None and (not isinstance(stored, list) or len(stored) != 6):
        raise ValueError(f"the checkpoint's intrinsics are not [fx, fy, cx, cy, width, height]: {stored!r}")
    if intrinsics:
        fx, fy, cx, cy = _floats(intrinsics, 4, "--intrinsics")
        if wh is None and not stored:
            raise ValueError("--intrinsics needs --size WxH: the checkpoint stores no image size")
        return _check_render_size(Intrinsics(fx, fy, cx, cy, *(wh or (int(stored[4]), int(stored[5])))), "--intrinsics")
    if not stored:
        raise ValueError("the checkpoint stores no intrinsics: give --intrinsics fx,fy,cx,cy --size WxH")
    cam = _check_render_size(Intrinsics(*stored[:4], int(stored[4]), int(stored[5])), "the checkpoint's camera")
    return cam.resized(*wh) if wh else cam


def _write_image(path: Path, image: np.ndarray) -> None:
    import cv2

    if image.ndim == 3:
        image = image[..., ::-1]  # OpenCV writes BGR
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(image)):
            raise OSError(f"could not write {path}")


def cmd_render(args) -> int:
    import torch

    from .model import load_checkpoint
    from .view_render import IGNORE_LABEL, ViewRenderOptions, contact_sheet, render_view, sheet_rows, view_images

    if args.tile < 1 or args.prepass < 1:
        raise ValueError(f"--tile and --prepass must be >= 1, got {args.tile} and {args.prepass}")
    model, meta = load_checkpoint(_input_file(args.checkpoint, "checkpoint"), device=args.device)
    torch.set_num_threads(model.cfg.threads)
    cam = _render_camera(meta, args.intrinsics, args.size)
    poses = read_tum_trajectory(_input_file(args.poses, "--poses")).poses
    if len(poses) == 0:
        raise ValueError(f"{args.poses}: no poses")
    ignore = IGNORE_LABEL if model.n_classes < IGNORE_LABEL else 65535
    opts = ViewRenderOptions(tile_pixels=args.tile, prepass=args.prepass, ignore_label=ignore)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, expected a folder")
    out.mkdir(parents=True, exist_ok=True)
    on_sheet = set(sheet_rows(len(poses)))
    sheet, hits = [], []  # only the contact sheet's views stay in memory
    t0 = time.perf_counter()
    for i, pose in enumerate(poses):
        view = render_view(model, pose, cam, opts)
        for name, image in view_images(view).items():
            _write_image(out / f"{name}_{i:06d}.png", image)
        hits.append(float(view.hit.mean()))
        if i in on_sheet:
            sheet.append(view)
    seconds = time.perf_counter() - t0
    _write_image(out / "contact_sheet.png", contact_sheet(sheet, model.n_classes))
    print(json.dumps({"views": len(poses), "size": f"{cam.width}x{cam.height}",
                      "s_per_view": round(seconds / len(poses), 3),
                      "hit_fraction": round(float(np.mean(hits)), 4), "out": str(out)}))
    return 0


def _ar_pose(args, seq, frame_index: int) -> tuple[np.ndarray, str]:
    """(pose [4,4], source): --trajectory, else the run's trajectory.txt next to the
    checkpoint, else the sequence's ground truth. With a sequence, the trajectory entry is the
    one with the frame's timestamp (within 1 ms); without, row ``frame_index``."""
    traj_path = Path(args.trajectory) if args.trajectory else Path(args.checkpoint).parent / "trajectory.txt"
    if args.trajectory or traj_path.is_file():
        traj = read_tum_trajectory(traj_path)
        if seq is None:
            if not 0 <= frame_index < len(traj):
                raise ValueError(f"--frame {frame_index}: {traj_path} has {len(traj)} poses")
            return traj.poses[frame_index], str(traj_path)
        stamp = float(seq.timestamps[frame_index])
        k = int(np.argmin(np.abs(traj.timestamps - stamp))) if len(traj) else -1
        if k < 0 or abs(traj.timestamps[k] - stamp) > 1e-3:
            raise ValueError(f"{traj_path}: no pose for frame {frame_index} (timestamp {stamp:.6f})")
        return traj.poses[k], str(traj_path)
    if seq is None:
        raise ValueError("ar needs --sequence or a trajectory (--trajectory, or trajectory.txt next to the checkpoint)")
    pose = seq.poses_gt[frame_index]
    if pose is None:
        raise ValueError(f"frame {frame_index} has no ground-truth pose; give --trajectory")
    return pose, "ground truth"


def cmd_ar(args) -> int:
    import torch

    from .ar import composite, load_virtual_object
    from .model import load_checkpoint
    from .view_render import ViewRenderOptions, render_view

    if len(args.at) != len(args.object):
        raise ValueError(f"give one --at per --object ({len(args.object)} objects, {len(args.at)} positions)")
    scales = args.scale or [1.0]
    if len(scales) not in (1, len(args.object)):
        raise ValueError("give one --scale for all objects or one per --object")
    scales = scales * len(args.object) if len(scales) == 1 else scales
    color = tuple(int(c) for c in _floats(args.color, 3, "--color")) if args.color else None
    objects = [load_virtual_object(path, color).placed(_floats(at, 3, "--at"), s)
               for path, at, s in zip(args.object, args.at, scales)]
    model, meta = load_checkpoint(args.checkpoint, device=args.device)
    torch.set_num_threads(model.cfg.threads)
    opts = ViewRenderOptions(tile_pixels=args.tile)
    seq = open_sequence(args.sequence, kind=args.dataset) if args.sequence else None
    if seq is not None and not 0 <= args.frame < len(seq):
        raise ValueError(f"--frame {args.frame}: the sequence has {len(seq)} frames")
    pose, source = _ar_pose(args, seq, args.frame)
    if seq is not None:
        cam, background = seq.intrinsics, seq[args.frame].color
    else:  # no real frame: composite into the map's own rendering of the view
        cam = _render_camera(meta, None, None)
        view = render_view(model, pose, cam, ViewRenderOptions(tile_pixels=args.tile, semantics=False))
        background = np.clip(np.round(view.color * 255), 0, 255).astype(np.uint8)
    result = composite(model, pose, cam, background, objects, opts)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _write_image(out, result.image)
    print(json.dumps({"frame": args.frame, "pose": source, "background": "sequence" if seq is not None else "map",
                      **result.as_report(), "out": str(out)}))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nis-slam", description="NIS-SLAM: neural implicit semantic RGB-D SLAM")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run SLAM on a dataset folder")
    r.add_argument("path")
    r.add_argument("--out", required=True, help="output folder: new or empty (see --overwrite)")
    r.add_argument("--overwrite", action="store_true",
                   help="--out may hold a previous run: its outputs there are removed first")
    r.add_argument("--strict", action="store_true",
                   help="stop at the first unreadable frame (results so far written, exit 1) instead of "
                   "dropping it")
    r.add_argument("--dataset", choices=["tum", "replica", "scannet", "7scenes", "synthetic"])
    r.add_argument("--config")
    r.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels, for the images' size")
    r.add_argument("--default-intrinsics", action="store_true",
                   help="TUM folder naming no camera (no fr1/fr2/fr3, no camera.yaml / intrinsics.txt): use the "
                   "ROS default Kinect camera 525,525,319.5,239.5 instead of refusing")
    r.add_argument("--depth-scale", type=float, help="raw depth units per metre")
    r.add_argument("--max-frames", type=_positive_int)
    r.add_argument("--gt-poses", action="store_true", help="map with the ground-truth poses (no tracking)")
    r.add_argument("--no-undistort", action="store_true",
                   help="TUM: keep the distorted Freiburg images (default: undistort them with the calibration)")
    r.add_argument("--labels-dir", help="one label PNG per frame, named like the colour image")
    r.add_argument("--confidence-dir", help="8-bit confidence PNGs (255 = 1.0), named like the colour image")
    r.add_argument("--classes", help="YAML file with the class names (with --segmenter: a label map, "
                   "default MODEL.labels.yaml or labels.yaml next to the model)")
    r.add_argument("--segmenter", help="ONNX segmentation model run on every frame (onnxruntime, CPU) "
                   "instead of --labels-dir")
    r.add_argument("--noisy-labels", action="store_true",
                   help="2-D semantics made from the dataset's ground-truth labels with boundary errors, per-view "
                   "class confusions and low edge confidence (segmentation.noisy; synthetic scenes)")
    r.add_argument("--live", action="store_true",
                   help="replay the sequence in real time on the live schedule (tracking never waits for mapping; "
                        "frames it cannot keep up with are skipped); writes trajectory_live.txt, the poses as produced")
    r.add_argument("--rate", type=float, default=1.0, help="--live: playback speed factor (default 1 = recorded pace)")
    r.add_argument("--viewer", action="store_true", help="stream the run to a local web viewer (Rerun, in the "
                   "browser at http://127.0.0.1:PORT)")
    r.add_argument("--viewer-port", type=int, default=9090, help="web viewer port (PORT + 1: its data stream)")
    r.add_argument("--viewer-hold", type=float, default=0.0, help="seconds the viewer keeps serving after the run")
    r.add_argument("--semantic-eval-frames", type=int, default=10,
                   help="frames, spread over the run, on which the 2-D input and the 3-D field's rendered "
                   "labels are scored against ground-truth labels where the dataset has them (0 = off)")
    r.set_defaults(func=cmd_run)
    e = sub.add_parser("eval", help="metrics of a trajectory and/or mesh against ground truth")
    e.add_argument("--trajectory")
    e.add_argument("--gt-trajectory")
    e.add_argument("--mesh")
    e.add_argument("--gt-mesh")
    e.add_argument("--out", help="write the metrics JSON here too")
    e.set_defaults(func=cmd_eval)
    v = sub.add_parser("render", help="render colour, depth, labels and confidence from a map at given poses")
    v.add_argument("checkpoint", help="map.npz written by nis-slam run")
    v.add_argument("--poses", required=True, help="TUM trajectory file: one camera-to-world pose per view")
    v.add_argument("--out", required=True)
    v.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels (default: the checkpoint's)")
    v.add_argument("--size", help="WxH image size (default: the checkpoint's; alone it rescales its intrinsics)")
    v.add_argument("--tile", type=int, default=4096, help="rays rendered at once (bounds memory)")
    v.add_argument("--prepass", type=int, default=4, help="free-space-skipping pre-pass resolution divisor (1 = off)")
    v.add_argument("--device", default="cpu")
    v.set_defaults(func=cmd_render)
    sub.add_parser("view", add_help=False, help="web viewer of running ROS nodes (nis-slam-view; "
                   "'nis-slam view --help' for its options)")
    a = sub.add_parser("ar", help="composite virtual meshes into a frame, occluded by the map's rendered depth")
    a.add_argument("checkpoint", help="map.npz written by nis-slam run")
    a.add_argument("--frame", type=int, required=True, help="frame index in the sequence (or trajectory row)")
    a.add_argument("--object", action="append", required=True, help="mesh file (PLY, OBJ, ...); repeatable")
    a.add_argument("--at", action="append", required=True, help="x,y,z world metres of the object's box centre, one per --object "
                   "(write --at=-1,2,0.5 when the first value is negative)")
    a.add_argument("--scale", action="append", type=float, help="uniform scale (one, or one per --object)")
    a.add_argument("--color", help="r,g,b 0..255 for all objects (default: the file's colours)")
    a.add_argument("--sequence", help="dataset folder the map was made from (its frame is the background)")
    a.add_argument("--dataset", choices=["tum", "replica", "scannet", "7scenes", "synthetic"])
    a.add_argument("--trajectory", help="TUM poses (default: trajectory.txt next to the checkpoint, else ground truth)")
    a.add_argument("--out", required=True, help="PNG to write")
    a.add_argument("--tile", type=int, default=4096, help="rays rendered at once (bounds memory)")
    a.add_argument("--device", default="cpu")
    a.set_defaults(func=cmd_ar)
    return p


def _view(argv: list[str]) -> int:
    """``nis-slam view ARGS``: the web viewer of running nodes, ``nis-slam-view ARGS`` (the ROS
    package's, started as its own program: this package never imports ROS)."""
    import importlib.util

    if importlib.util.find_spec("nis_slam_ros") is None:
        log.error("nis-slam view watches the ROS nodes and needs the nis_slam_ros package (not installed)")
        return 2
    os.execv(sys.executable, [sys.executable, "-m", "nis_slam_ros.viewer", *argv])
    return 1  # not reached: execv replaces this process or raises OSError


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["view"]:  # every further argument is the viewer's
        return _view(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, DatasetError, FileNotFoundError, ValueError, SegmentationError) as exc:
        log.error("%s", exc)
        return 2
    except OSError as exc:  # e.g. a full disk or a folder without write permission
        log.error("%s", exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
