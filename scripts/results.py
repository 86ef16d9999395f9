#!/usr/bin/env python3
"""Render docs/results.md, its plots and the README's headline table from results/*.jsonl.

    .venv/bin/python scripts/results.py           # rewrite the page, its plots, the README block(s)
    .venv/bin/python scripts/results.py --check   # exit 1 (saying what) when any of them is stale

Every benchmark appends one record per run to ``results/<bench>.jsonl``
(``benchmarks/results_file.py`` documents a record's keys). The page shows, per benchmark, the
newest record of each configuration (``config``: the arguments that differed from the
benchmark's defaults), standard runs ("default") before lab runs ("lab"), each with its commit,
date, machine and load. The headline table holds one row per benchmark: its newest default
record, or where it has none its newest run at the benchmark's own defaults (lab for a reduction the
benchmark makes itself), else its newest lab record. It is written between the markers
``<!-- results:begin -->`` and ``<!-- results:end -->`` of every file in ``--readme`` that has
them (files without them are left alone), its links relative to the repository root (``--link``). Plots are PNGs named after a digest of the figures
they draw, so a stale plot shows as a changed page. Nothing here reads the clock: the same
records give the same page.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- results:begin", "<!-- results:end -->"
BLOCK_RE = re.compile(re.escape(BEGIN) + r".*?" + re.escape(END), re.S)
PLOT_DIR = "results_plots"  # beside the page


class ResultsError(ValueError):
    """A results file that cannot be read as records."""


@dataclass(frozen=True)
class Machine:
    cores: int | None
    cpu: str
    memory_gib: float | None
    cpu_id: str = ""  # family / model / vector instructions; records before it was kept lack it

    def describe(self) -> str:
        memory = f", {self.memory_gib:g} GiB" if self.memory_gib else ""
        cpu_id = f" ({self.cpu_id})" if self.cpu_id else ""
        return f"{self.cores} cores, {self.cpu}{cpu_id}{memory}"


@dataclass(frozen=True)
class Record:
    """One benchmark run as ``benchmarks/results_file.py`` wrote it."""

    bench: str
    config: str
    label: str
    lab_reasons: tuple[str, ...]
    commit: str | None
    uncommitted_changes: bool
    date: str  # UTC, ISO 8601 ("2026-12-19T00:40:00Z"): sorts as text
    machine: Machine
    load_average: tuple[float, ...]
    figures: dict
    order: int  # line number in its file: breaks ties between equal dates

    @property
    def when(self) -> str:
        return self.date.replace("T", " ").replace("Z", " UTC")

    @property
    def code(self) -> str:
        c = (self.commit or "unknown")[:7]
        return c + " (uncommitted changes)" if self.uncommitted_changes else c


def parse_record(line: str, where: str, order: int) -> Record:
    try:
        d = json.loads(line)
        m = d["machine"]
        return Record(bench=str(d["bench"]), config=str(d["config"]), label=str(d["label"]),
                      lab_reasons=tuple(d.get("lab_reasons", ())), commit=d.get("commit"),
                      uncommitted_changes=bool(d.get("uncommitted_changes")), date=str(d["date"]),
                      machine=Machine(m.get("cores"), str(m.get("cpu", "unknown")), m.get("memory_gib"),
                                      str(m.get("cpu_id", ""))),
                      load_average=tuple(m.get("load_average", ())), figures=dict(d["figures"]), order=order)
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as exc:
        raise ResultsError(f"{where}: not a results record ({exc.__class__.__name__}: {exc})") from None


def load_records(results_dir: Path) -> dict[str, list[Record]]:
    """bench -> its records, oldest first, from every ``*.jsonl`` in ``results_dir``."""
    out: dict[str, list[Record]] = {}
    for path in sorted(results_dir.glob("*.jsonl")):
        recs = []
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.strip():
                rec = parse_record(line, f"{path}:{n}", n)
                if rec.bench != path.stem:
                    raise ResultsError(f"{path}:{n}: record of benchmark {rec.bench!r} in {path.name}")
                recs.append(rec)
        if recs:
            out[path.stem] = sorted(recs, key=lambda r: (r.date, r.order))
    return out


def newest_per_config(records: Sequence[Record]) -> list[Record]:
    """The newest record of each config: default runs first, then lab runs, newest first."""
    newest: dict[str, Record] = {}
    for r in records:  # oldest first: later ones replace earlier ones
        newest[r.config] = r
    newest_first = sorted(newest.values(), key=lambda r: (r.date, r.order), reverse=True)
    return sorted(newest_first, key=lambda r: r.label != "default")  # stable: keeps newest first


def headline_record(records: Sequence[Record]) -> Record:
    """The newest default record; where none is default, the newest run of the benchmark's own
    command (config "defaults", lab for a reduction the benchmark itself makes), else the newest."""
    default = [r for r in records if r.label == "default"]
    own = [r for r in records if r.config == "defaults"]
    return (default or own or list(records))[-1]


# ---- formatting -------------------------------------------------------------------------------

def fmt(value: object, digits: int = 2) -> str:
    """A figure as table text: '-' for missing, fixed decimals for floats."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return "inf" if math.isinf(value) else f"{value:.{digits}f}"
    if isinstance(value, (list, tuple)):
        return ", ".join(fmt(v, digits) for v in value)
    if isinstance(value, dict):
        return "-"  # a nested table: shown by the benchmark's own view, if at all
    return str(value)


def get(figures: dict, path: str) -> object:
    """figures['a']['b'] for path 'a.b'; None where any part is missing."""
    value: object = figures
    for part in path.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def pct(value: object, digits: int = 1) -> str:
    return "-" if value is None else f"{100 * float(value):.{digits}f}"


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    def cell(text: str) -> str:
        return str(text).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


# ---- per-benchmark views ----------------------------------------------------------------------

Column = tuple[str, Callable[[dict], str]]


@dataclass(frozen=True)
class Plot:
    """A picture of one record's figures: ``draw(figures, path)`` writes a PNG."""

    title: str
    data: Callable[[dict], object]  # what is drawn (JSON-able): names the file by its digest
    draw: Callable[[object, Path], None]


@dataclass(frozen=True)
class View:
    """How docs/results.md shows one benchmark."""

    script: str
    about: str
    headline: Callable[[dict], str]
    columns: Sequence[Column] = ()  # one row per record ...
    detail: Callable[[dict], tuple[Sequence[str], list[list[str]]]] | None = None  # ... or a table per record
    plot: Plot | None = None
    notes: str = ""


def c(header: str, path: str, digits: int = 2, scale: float = 1.0) -> Column:
    def read(f: dict) -> str:
        v = get(f, path)
        return fmt(v * scale if isinstance(v, (int, float)) and not isinstance(v, bool) and scale != 1.0 else v,
                   digits)
    return header, read


OPEN3D = ("open3d", "open3d-hybrid")  # bench_tracking's Open3D methods: point-to-plane, and with intensity


def tracking_detail(f: dict) -> tuple[list[str], list[list[str]]]:
    modes = f.get("modes", [])
    first = modes[:1]
    header = ["sequence", "frames"] + [f"{m} ATE cm / ms" for m in OPEN3D] + [f"{m} ATE cm / ms" for m in modes] + \
        [f"{m} degenerate (whole / depth alone)" for m in first] + [f"{m} map ms per keyframe" for m in first] + \
        [f"{m} wall / duration" for m in first]
    rows = []
    for name, row in f.get("sequences", {}).items():
        cells = [name, fmt(row.get("frames"))]
        cells += [f"{fmt(get(row, f'{m}.ate_cm'))} / {fmt(get(row, f'{m}.ms_per_frame'), 1)}" for m in OPEN3D]
        for m in modes:
            e = row.get(m, {})
            runs = [v for v in e.get("ate_cm_runs") or [] if v is not None]
            spread = f" [{fmt(min(runs))}-{fmt(max(runs))}]" if len(runs) > 1 else ""
            cells.append(f"{fmt(e.get('ate_cm'))}{spread} / {fmt(e.get('track_ms_per_frame'), 1)}"
                         + (f" ({e['frames']} frames)" if e.get("frames") != row.get("frames") else ""))
        if modes:
            e = row.get(modes[0], {})
            share = (lambda v: "-" if v is None else f"{100 * v:.0f} %")
            cells += [f"{share(e.get('degenerate'))} / {share(e.get('geometry_degenerate'))}",
                      fmt(e.get("mapping_ms_per_keyframe"), 0), fmt(e.get("wall_over_duration"), 1)]
        rows.append(cells)
    return header, rows


def tracking_headline(f: dict) -> str:
    seqs = f.get("sequences", {})
    mode = "sdf" if "sdf" in f.get("modes", []) else (f.get("modes") or [None])[0]
    parts = []
    for name, row in seqs.items():
        e = row.get(mode, {})
        o3d = [get(row, f"{m}.ate_cm") for m in OPEN3D]
        best = min((v for v in o3d if isinstance(v, (int, float))), default=None)
        parts.append(f"{name} {fmt(e.get('ate_cm'))} cm / {fmt(e.get('track_ms_per_frame'), 1)} ms "
                     f"(Open3D best {fmt(best)})")
    return f"ATE / tracking per frame, {mode}: " + "; ".join(parts)


def tracking_plot_data(f: dict) -> dict:
    modes = [m for m in f.get("modes", []) if m != "render"]  # 'render' runs fewer frames: not comparable
    return {name: {o: [get(row, f"{o}.ate_cm"), get(row, f"{o}.ms_per_frame")] for o in OPEN3D}
            | {m: [get(row, f"{m}.ate_cm"), get(row, f"{m}.track_ms_per_frame")] for m in modes}
            for name, row in f.get("sequences", {}).items()}


def draw_tracking(data: dict, path: Path) -> None:
    plt = _pyplot()
    names = list(data)
    methods = list(next(iter(data.values()))) if data else []
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    width = 0.8 / max(len(methods), 1)
    for k, (ax, what) in enumerate(zip(axes, ("ATE RMSE (cm)", "tracking ms per frame"))):
        for j, m in enumerate(methods):
            ys = [float("nan") if data[n][m][k] is None else data[n][m][k] for n in names]
            ax.bar([i + j * width for i in range(len(names))], ys, width, label=m)
        ax.set_xticks([i + width * (len(methods) - 1) / 2 for i in range(len(names))], names, rotation=20,
                      ha="right", fontsize=8)
        ax.set_ylabel(what)
    axes[0].set_yscale("log")  # a sliding estimate is metres off where the others are millimetres
    axes[0].legend(fontsize=8)
    _save(fig, path)


def robustness_detail(f: dict) -> tuple[list[str], list[list[str]]]:
    header = ["scenario", "frames fed", "dropped", "lost", "re-localised", "ATE cm", "largest error cm", "derailed"]
    rows = [[name, fmt(s.get("frames_fed")), fmt(s.get("dropped")), fmt(s.get("lost")), fmt(s.get("relocalised")),
             fmt(s.get("ate_cm")), fmt(s.get("max_error_cm")), fmt(s.get("derailed"))]
            for name, s in f.get("scenarios", {}).items()]
    return header, rows


def robustness_headline(f: dict) -> str:
    s = f.get("scenarios", {})
    derailed = [n for n, v in s.items() if v.get("derailed")]
    worst = max(s.items(), key=lambda kv: kv[1].get("ate_cm") or 0.0, default=(None, {}))
    return (f"ATE {fmt(get(s, 'baseline.ate_cm'))} cm on every frame; worst scenario {worst[0]} "
            f"{fmt(worst[1].get('ate_cm'))} cm; derailed: {', '.join(derailed) or 'none'}")


SEMANTIC_ROWS = (("2d", "2-D input"), ("3d_no_fusion", "3-D field, no fusion"), ("3d_fusion", "3-D field, fusion"),
                 ("3d_uniform_weights", "3-D field, fusion, uniform weights"),
                 ("3d_gt_labels", "3-D field from ground-truth labels"))


def semantic_detail(f: dict) -> tuple[list[str], list[list[str]]]:
    header = ["labels", "mIoU %", "pixel accuracy %", "mean class accuracy %", "fwIoU %"]
    rows = [[label, pct(f.get(f"miou_{k}")), pct(f.get(f"acc_{k}")), pct(f.get(f"class_acc_{k}")),
             pct(f.get(f"fwiou_{k}"))] for k, label in SEMANTIC_ROWS]
    return header, rows


def draw_semantic(data: dict, path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.2))
    labels = [label for _, label in SEMANTIC_ROWS]
    ax.barh(labels[::-1], [100 * (data[k] or 0.0) for k, _ in SEMANTIC_ROWS][::-1], color="tab:blue")
    ax.set_xlabel("mIoU (%)")
    ax.tick_params(axis="y", labelsize=8)
    _save(fig, path)


def nodes_headline(f: dict) -> str:
    return (f"{fmt(f.get('poses_out'))} poses for {fmt(f.get('frames_in'))} frames; ATE nodes "
            f"{fmt(f.get('ate_nodes_cm'))} vs offline {fmt(f.get('ate_offline_cm'))} cm (ratio "
            f"{fmt(f.get('ate_ratio'))}); image-to-pose latency median {fmt(f.get('latency_ms_median'), 0)} ms")


def fault_drill_headline(f: dict) -> str:
    u, d = f.get("undisturbed") or {}, f.get("drill") or {}
    um, dm = u.get("mesh") or {}, d.get("mesh") or {}
    return (f"mapping and tracking nodes SIGKILLed once each: exit {fmt(d.get('exit'))}, {fmt(d.get('poses'))}/"
            f"{fmt(d.get('frames'))} frames posed, ATE {fmt(d.get('ate_rmse_cm'))} cm (undisturbed "
            f"{fmt(u.get('ate_rmse_cm'))}), mesh Acc / Comp {fmt(dm.get('accuracy_cm'))} / {fmt(dm.get('completion_cm'))} "
            f"cm (undisturbed {fmt(um.get('accuracy_cm'))} / {fmt(um.get('completion_cm'))})")


def live_headline(f: dict) -> str:
    parts = []
    for name, r in (f.get("sequences") or {}).items():
        n = r.get("nodes") or {}
        missed = [k for k, ok in (r.get("checks") or {}).items() if not ok]
        parts.append(f"{name}: {pct(n.get('pose_fraction'))} % of frames posed, latency p50/p95 "
                     f"{fmt(n.get('latency_p50_ms'), 0)}/{fmt(n.get('latency_p95_ms'), 0)} ms, ATE as published "
                     f"{fmt(n.get('ate_published_cm'))} cm (exact {fmt((r.get('exact') or {}).get('ate_saved_cm'))})"
                     + (f", missed: {', '.join(missed)}" if missed else ""))
    return "; ".join(parts)


def live_detail(f: dict) -> tuple[list[str], list[list[str]]]:
    header = ["sequence", "frames", "posed %", "latency p50 / p95 ms", "ATE published cm", "ATE saved cm",
              "ATE exact cm", "final map s", "mesh Acc / Comp cm (exact)", "CPU % trk / map / seg",
              "peak RSS MiB trk / map", "targets missed"]
    rows = []
    for name, r in (f.get("sequences") or {}).items():
        n, e = r.get("nodes") or {}, r.get("exact") or {}
        m, me, p = n.get("mesh") or {}, e.get("mesh") or {}, n.get("processes") or {}
        cpu = " / ".join(fmt((p.get(k) or {}).get("cpu_percent"), 0) for k in ("tracking_node", "mapping_node",
                                                                             "segmentation_node"))
        rss = " / ".join(fmt((p.get(k) or {}).get("rss_mib"), 0) for k in ("tracking_node", "mapping_node"))
        mesh = (f"{fmt(m.get('accuracy_cm'))} / {fmt(m.get('completion_cm'))}"
                + (f" ({fmt(me.get('accuracy_cm'))} / {fmt(me.get('completion_cm'))})" if me else "")) if m else "-"
        missed = ", ".join(k for k, ok in (r.get("checks") or {}).items() if not ok) or "none"
        rows.append([name, fmt(r.get("frames")), pct(n.get("pose_fraction")),
                     f"{fmt(n.get('latency_p50_ms'), 0)} / {fmt(n.get('latency_p95_ms'), 0)}",
                     fmt(n.get("ate_published_cm"), 3), fmt(n.get("ate_saved_cm"), 3), fmt(e.get("ate_saved_cm"), 3),
                     fmt(n.get("final_map_s"), 1), mesh, cpu, rss, missed])
    for name, r in (f.get("sequences") or {}).items():
        cli = r.get("cli_live")
        if not cli:
            continue
        rows.append([f"{name}, nis-slam run --live (one process)", "", pct(cli.get("pose_fraction")),
                     f"{fmt(cli.get('latency_p50_ms'), 0)} / {fmt(cli.get('latency_p95_ms'), 0)}",
                     fmt(cli.get("ate_published_cm"), 3), fmt(cli.get("ate_saved_cm"), 3), "", fmt(cli.get("final_map_s"), 1),
                     f"{fmt((cli.get('mesh') or {}).get('accuracy_cm'))} / {fmt((cli.get('mesh') or {}).get('completion_cm'))}",
                     "", "", ""])
    return header, rows


MAPPING_STAGES = ("batch", "sample", "smoothness", "forward", "backward", "step")


def mapping_step_detail(f: dict) -> tuple[list[str], list[list[str]]]:
    """A mapping_step record: one row per path (ms per iteration, by stage), or for a
    ``--first-map`` run one row per step of the first keyframe's iterations."""
    if "steps" in f:
        header = ["iterations", "s", "residual mm", "pose error cm", "tracked", "usable"]
        return header, [[fmt(s.get("iterations")), fmt(s.get("seconds")), fmt(s.get("residual_mm")),
                         fmt(s.get("pose_error_cm"), 3), fmt(s.get("ok")), fmt(s.get("usable"))]
                        for s in f.get("steps", [])]
    header = (["path", "ms per iteration", "median block ms per iteration", "CPU ms per iteration"]
              + [f"{s} ms" for s in MAPPING_STAGES])
    rows = [[path, fmt(total, 1), fmt(get(f, f"median_block_ms.{path}"), 1),
             fmt(get(f, f"cpu_ms_per_iteration.{path}"), 1)]
            + [fmt(get(f, f"stages_ms.{path}.{s}"), 1) for s in MAPPING_STAGES]
            for path, total in (f.get("ms_per_iteration") or {}).items()]
    return header, rows


def mapping_step_headline(f: dict) -> str:
    if "steps" in f:
        return (f"first usable map after {fmt(f.get('usable_after_s'))} s ({fmt(f.get('usable_after_iterations'))} "
                f"iterations), {fmt(f.get('threads'))} threads")
    return (f"fused {fmt(get(f, 'ms_per_iteration.fused'), 1)} ms vs reference "
            f"{fmt(get(f, 'ms_per_iteration.reference'), 1)} ms per iteration (CPU "
            f"{fmt(get(f, 'cpu_ms_per_iteration.fused'), 1)} / {fmt(get(f, 'cpu_ms_per_iteration.reference'), 1)} ms), "
            f"{fmt(f.get('rays'))} rays at {fmt(f.get('size'))}, {fmt(f.get('samples_per_ray'))} samples per ray, "
            f"{fmt(f.get('threads'))} threads"
            + (f"; {fmt(f.get('median_speedup_vs_baseline'), 2)}x the former 43-sample reference (median block)"
               if f.get("median_speedup_vs_baseline") is not None else ""))


VIEWS: dict[str, View] = {
    "live": View(
        "bench_live.py",
        "Live operation: each sequence's bag played at 1x (30 Hz, 640x480) into the three nodes with "
        "`launch_scripts/params.yaml` (live schedule), probed from a separate process: frames that got a pose, "
        "image-to-pose latency, ATE of the poses as published, seconds from the last image to the saved map, "
        "per-node CPU and peak RSS; next to `nis-slam run` on the exact schedule with the same core config.",
        live_headline, detail=live_detail),
    "encoding": View(
        "bench_encoding.py",
        "Encoding forward + backward (gradients to the table and the positions) on random points in a 4 m cube: "
        "compiled CPU kernels vs the pure-PyTorch reference, median wall ms (CPU ms: all threads); map size of a "
        "7 x 6 x 3 m room.",
        lambda f: (f"permutohedral forward + backward {fmt(f.get('compiled_ms'), 1)} ms compiled vs "
                   f"{fmt(f.get('reference_ms'), 0)} ms reference ({fmt(f.get('speedup'), 1)}x), "
                   f"{fmt(f.get('points'))} points, {fmt(f.get('threads'))} threads"),
        columns=[c("points", "points"), c("threads", "threads"),
                 c("lattice compiled ms", "compiled_ms", 1), c("lattice reference ms", "reference_ms", 0),
                 c("lattice speedup", "speedup", 1), c("lattice compiled CPU ms", "compiled_cpu_ms", 1),
                 c("lattice positions-only ms", "compiled_fwd_bwd_positions_ms", 1),
                 c("hash grid compiled ms", "hashgrid_compiled_ms", 1),
                 c("hash grid reference ms", "hashgrid_reference_ms", 0), c("hash grid speedup", "hashgrid_speedup", 1),
                 c("room map MB", "map_bytes_room", 2, 1e-6), c("room map MB, uniform tables", "map_bytes_room_uniform", 2, 1e-6)]),
    "mapping_step": View(
        "bench_mapping_step.py",
        "One mapping (bundle-adjustment) iteration of a map over four keyframes of a synthetic room at the shipped "
        "config: wall ms per iteration by stage and process CPU ms (all threads), the torch reference path, the "
        "fused CPU kernels and the reference at the former 43 samples per ray, timed in interleaved blocks in one "
        "run. `--first-map`: seconds of first-keyframe iterations until the next frame tracks to within 1 cm.",
        mapping_step_headline, detail=mapping_step_detail),
    "tracking": View(
        "bench_tracking.py",
        "Full SLAM per tracking mode vs Open3D's RGB-D odometry on the same frames: ATE RMSE (cm, after "
        "Horn alignment; NIS-SLAM's the mean of its runs with config seeds 0, 1, ..., their range in brackets) "
        "and tracking ms per frame, mapping ms per keyframe, whole run over the sequence's duration.",
        tracking_headline, detail=tracking_detail,
        plot=Plot("ATE and tracking time per sequence", tracking_plot_data, draw_tracking)),
    "mapping": View(
        "bench_mapping.py",
        "Mapping a synthetic room with ground-truth poses: mesh Accuracy / Completion (cm) / Completion ratio (%) "
        "after frustum and occlusion culling, map size, time, peak RSS.",
        lambda f: (f"Accuracy {fmt(f.get('accuracy_cm'))} cm, Completion {fmt(f.get('completion_cm'))} cm, "
                   f"ratio {fmt(f.get('completion_ratio_percent'))} % ({fmt(f.get('frames'))} frames, "
                   f"{fmt(f.get('size'))}); map {fmt((f.get('map_bytes') or 0) / 1e6)} MB"
                   + (f"; {f['kernels']} path, {fmt(f.get('samples_per_ray'))} samples per ray, mapping "
                      f"{fmt(f.get('mapping_s'), 0)} s on {fmt(f.get('threads'))} thread(s)" if f.get("kernels") else "")),
        columns=[c("frames", "frames"), c("size", "size"), c("keyframes", "keyframes"), c("path", "kernels"),
                 c("samples per ray", "samples_per_ray"),
                 c("Accuracy cm", "accuracy_cm"), c("Completion cm", "completion_cm"),
                 c("Completion ratio %", "completion_ratio_percent"), c("map MB", "map_bytes", 2, 1e-6),
                 c("mapping s", "mapping_s", 0), c("ms per keyframe", "ms_per_keyframe", 0), c("mesh s", "mesh_s", 1),
                 c("peak RSS MiB", "peak_rss_mib", 0)]),
    "render": View(
        "bench_render.py",
        "Novel views: held-out frames of a mapped synthetic room rendered from the map and compared with ground "
        "truth (depth error, label accuracy, mIoU, colour PSNR), seconds per view.",
        lambda f: (f"held-out views: depth error {fmt(f.get('depth_mae_cm'))} cm (median "
                   f"{fmt(f.get('depth_median_cm'))}), mIoU {fmt(f.get('miou_percent'), 1)} %, PSNR "
                   f"{fmt(f.get('color_psnr_db'), 1)} dB, {fmt(f.get('s_per_view'), 1)} s per "
                   f"{fmt(f.get('render_size'))} view"),
        columns=[c("frames", "frames"), c("size", "size"), c("views", "held_out_views"),
                 c("depth MAE cm", "depth_mae_cm"), c("depth median cm", "depth_median_cm"),
                 c("surface hit %", "surface_hit_percent"), c("label accuracy %", "label_accuracy_percent"),
                 c("mIoU %", "miou_percent"), c("PSNR dB", "color_psnr_db"),
                 c("s per view", "s_per_view"), c("CPU s per view", "cpu_s_per_view")]),
    "robustness": View(
        "bench_robustness.py",
        "Full SLAM on a synthetic room under bad input: unusable frames, a 1-s gap, a sudden 20 cm jump.",
        robustness_headline, detail=robustness_detail),
    "sdf_bias": View(
        "bench_sdf_bias.py",
        "The learnt SDF at observed surface points after mapping with ground-truth poses (mm; 0 on exact depth): "
        "the offset the SDF tracker aligns to.",
        lambda f: (f"SDF at observed surface points: mean {fmt(_mm(get(f, 'all.mean_m')))} mm, median "
                   f"{fmt(_mm(get(f, 'all.median_m')))} mm, mean |.| {fmt(_mm(get(f, 'all.mean_abs_m')))} mm"),
        columns=[c("sequence", "sequence"), c("frames", "frames"), c("mean mm", "all.mean_m", 2, 1e3), c("median mm", "all.median_m", 2, 1e3),
                 c("mean abs mm", "all.mean_abs_m", 2, 1e3), c("online mean mm", "online.mean_m", 2, 1e3),
                 c("keyframe drift max mm", "keyframe_drift_max_m", 2, 1e3)]),
    "segmentation": View(
        "bench_segmentation.py",
        "The shipped ONNX segmenter on held-out synthetic rooms: mIoU, pixel accuracy, the weakest class over "
        "chance, and latency per frame (pre-processing, network, post-processing; median wall ms, and CPU ms "
        "summed over threads, which a shared machine stretches less).",
        lambda f: (f"held-out mIoU {fmt(f.get('miou'), 3)}, pixel accuracy {fmt(f.get('pixel_accuracy'), 3)}; "
                   f"{fmt(f.get('latency_ms_320x240'), 1)} ms per 320x240 frame, "
                   f"{fmt(f.get('latency_ms_640x480'), 1)} ms per 640x480 frame, {fmt(f.get('threads'))} threads"),
        columns=[c("mIoU", "miou", 3), c("pixel accuracy", "pixel_accuracy", 3),
                 c("weakest class / chance", "min_iou_over_chance", 1), c("ms 320x240", "latency_ms_320x240", 1),
                 c("CPU ms 320x240", "latency.320x240.cpu_ms", 1), c("ms 640x480", "latency_ms_640x480", 1),
                 c("ms 640x480, network at 640x480", "latency.640x480_network_at_640x480.median_ms", 1),
                 c("threads", "threads"), c("model MB", "model_bytes", 1, 1e-6)]),
    "semantic_slam": View(
        "bench_semantic_slam.py",
        "Semantics of full offline runs (ground-truth poses) from a noisy 2-D input: the 2-D labels against the "
        "3-D field rendered at the same pixels, without and with multi-view fusion.",
        lambda f: (f"mIoU {pct(f.get('miou_2d'))} % (2-D input: {f.get('input')}) -> "
                   f"{pct(f.get('miou_3d_fusion'))} % (3-D field, fusion)"),
        detail=semantic_detail,
        plot=Plot("mIoU per label source", lambda f: {k: f.get(f"miou_{k}") for k, _ in SEMANTIC_ROWS}, draw_semantic)),
    "fault_drill": View(
        "bench_fault_drill.py",
        "Fault drill: the node system on a 300-frame synthetic room (demo params), once undisturbed and once with "
        "the mapping node SIGKILLed at a third of the keyframes and the tracking node at two thirds; the launcher "
        "restarts both (resume from the checkpoint, re-join, replay).",
        fault_drill_headline,
        columns=[c("drill exit", "drill.exit", 0), c("poses", "drill.poses", 0), c("frames", "drill.frames", 0),
                 c("ATE cm", "drill.ate_rmse_cm"), c("ATE undisturbed cm", "undisturbed.ate_rmse_cm"),
                 c("accuracy cm", "drill.mesh.accuracy_cm"), c("completion cm", "drill.mesh.completion_cm"),
                 c("accuracy undisturbed cm", "undisturbed.mesh.accuracy_cm"),
                 c("completion undisturbed cm", "undisturbed.mesh.completion_cm")]),
    "nodes": View(
        "bench_nodes.py",
        "The ROS 2 node system (segmentation, tracking, mapping nodes and the bag player as separate processes) "
        "on a bag at its recorded rate, next to `nis-slam run` on the same data and config.",
        nodes_headline,
        columns=[c("frames in", "frames_in"), c("poses out", "poses_out"), c("pose rate Hz", "pose_rate_hz", 1),
                 c("latency median ms", "latency_ms_median", 0), c("latency p95 ms", "latency_ms_p95", 0),
                 c("ATE nodes cm", "ate_nodes_cm", 3), c("ATE offline cm", "ate_offline_cm", 3),
                 c("ratio", "ate_ratio"), c("tracking step ms", "tracking_step_ms_mean", 1),
                 c("mapping step ms", "mapping_step_ms_mean", 0), c("segmentation ms", "segmentation_ms_mean", 1),
                 ("seeds", lambda f: ",".join(str(s.get("seed")) for s in f.get("seeds", [])))]),
    "occupancy": View(
        "bench_occupancy.py",
        "The mapping node's occupancy grid (the SDF in the robot's height band, 2-D) of a synthetic room mapped at "
        "ground-truth poses, against the room's floor plan: IoU of the free and the occupied cells where the grid "
        "observed; picture: docs/occupancy.png.",
        lambda f: (f"free / occupied cells IoU {fmt(f.get('free_iou'))} / {fmt(f.get('occupied_iou'))} against the "
                   f"floor plan, {pct(f.get('coverage'), 0)} % of it observed, {fmt(f.get('keyframes'))} keyframes"),
        columns=[c("free IoU", "free_iou", 3), c("occupied IoU", "occupied_iou", 3), c("coverage", "coverage"),
                 c("keyframes", "keyframes", 0), c("grid s", "grid_s"), c("mapping s", "mapping_s", 1)]),
}


def _mm(metres: object) -> float | None:
    return None if metres is None else 1e3 * float(metres)


def generic_view(bench: str) -> View:
    """A benchmark without its own view: its top-level scalar figures, one row per record."""
    return View(f"bench_{bench}.py", "", lambda f: ", ".join(f"{k} {v}" for k, v in scalar_items(f)[:6]))


def scalar_items(f: dict) -> list[tuple[str, str]]:
    return [(k, fmt(v)) for k, v in f.items() if isinstance(v, (int, float, bool, str)) and len(str(v)) <= 40]


# ---- plots ------------------------------------------------------------------------------------

def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=100, format="png", metadata={"Software": None})
    _pyplot().close(fig)
    os.replace(tmp, path)


def digest(data: object) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]


# ---- the page ---------------------------------------------------------------------------------

@dataclass
class Page:
    """The rendered page, the plots it links (file name -> what to draw) and the headline rows."""

    text: str
    plots: dict[str, tuple[Plot, object]] = field(default_factory=dict)
    headline: list[tuple[str, Record, str]] = field(default_factory=list)  # (bench, record, text)


def machine_ids(records: dict[str, list[Record]]) -> dict[Machine, str]:
    ids: dict[Machine, str] = {}
    for r in sorted((r for rs in records.values() for r in rs), key=lambda r: (r.date, r.bench, r.order)):
        ids.setdefault(r.machine, f"M{len(ids) + 1}")
    return ids


def load_text(r: Record) -> str:
    return " / ".join(f"{v:.1f}" for v in r.load_average) or "-"


def render_page(records: dict[str, list[Record]]) -> Page:
    ids = machine_ids(records)
    out = ["# Results", "",
           "Generated by `scripts/results.py` from `results/*.jsonl`; do not edit by hand. Each benchmark in "
           "`benchmarks/` appends a record to its results file when it finishes; `.venv/bin/python "
           "scripts/results.py` then rewrites this page and the README's headline table "
           "(`tests/test_results_page.py` fails while they are stale).", "",
           "Per benchmark: the newest record of each configuration (`config`: the arguments that differed from "
           "the benchmark's defaults). **default**: the benchmark's standard run on the shipped configuration; "
           "**lab**: anything else (a demo config, small images, a reduced mapping budget, a short run), with "
           "the reasons. Load: the machine's 1 / 5 / 15-minute load averages when the run ended; the "
           "development machine is shared, so wall-clock figures at a high load are pessimistic.", "",
           "## Machines", "", md_table(["id", "machine"], [[i, m.describe()] for m, i in ids.items()]), ""]
    page = Page("")
    for bench, recs in sorted(records.items()):
        view = VIEWS.get(bench) or generic_view(bench)
        shown = newest_per_config(recs)
        out += [f"## {bench}", "", f"`benchmarks/{view.script}`" + (f": {view.about}" if view.about else ""), ""]
        meta = [("config", lambda r: f"`{r.config}`"),
                ("label", lambda r: r.label + (f" ({'; '.join(r.lab_reasons)})" if r.lab_reasons else "")),
                ("date", lambda r: r.when), ("commit", lambda r: r.code),
                ("machine", lambda r: ids[r.machine]), ("load", load_text)]
        if view.detail is None:
            columns = list(view.columns)
            if not columns:  # generic: the union of every shown record's scalar keys
                keys = list(dict.fromkeys(k for r in shown for k, _ in scalar_items(r.figures)))
                columns = [(k, (lambda key: lambda f: fmt(f.get(key)))(k)) for k in keys]
            out.append(md_table([h for h, _ in meta] + [h for h, _ in columns],
                                [[g(r) for _, g in meta] + [g(r.figures) for _, g in columns] for r in shown]))
            out.append("")
        else:
            for r in shown:
                out += [f"### `{r.config}`", "",
                        "; ".join(f"{h}: {g(r)}" for h, g in meta[1:]), ""]
                header, rows = view.detail(r.figures)
                out += [md_table(header, rows), ""]
        if view.plot is not None:
            r = headline_record(recs)
            data = view.plot.data(r.figures)
            name = f"{bench}_{digest(data)}.png"
            page.plots[name] = (view.plot, data)
            out += [f"![{view.plot.title}]({PLOT_DIR}/{name})", "",
                    f"{view.plot.title}: config `{r.config}`, {r.when}, commit {r.code}.", ""]
        older = len(recs) - len(shown)
        if older:
            out += [f"{older} older record(s) in `results/{bench}.jsonl`.", ""]
        r = headline_record(recs)
        page.headline.append((bench, r, view.headline(r.figures)))
    page.text = "\n".join(out).rstrip() + "\n"
    return page


def headline_block(page: Page, records: dict[str, list[Record]], link: str) -> str:
    """The README's block; ``link``: the results page as the README links it."""
    ids = machine_ids(records)
    rows = [[f"[{bench}]({link}#{bench})", text,
             f"{r.label}, {r.when[:10]}, {r.code}, {r.machine.cores} cores ({ids[r.machine]}), load {load_text(r)}"]
            for bench, r, text in page.headline]
    return "\n".join([BEGIN + " generated by scripts/results.py from results/*.jsonl; do not edit -->", "",
                      md_table(["benchmark", "newest result", "run (label, date, commit, machine, load)"], rows),
                      "", END])


def with_block(text: str, block: str) -> str | None:
    """``text`` with its results block replaced by ``block``; None where it has no markers."""
    if not BLOCK_RE.search(text):
        return None
    return BLOCK_RE.sub(lambda _: block, text, count=1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 if anything is stale")
    p.add_argument("--results-dir", type=Path, default=ROOT / "results")
    p.add_argument("--page", type=Path, default=ROOT / "docs" / "results.md")
    p.add_argument("--readme", type=Path, action="append",
                   help="files with a results block (default: README.md)")
    p.add_argument("--link", default="docs/results.md",
                   help="the results page as the blocks link it (default: from the repository root, as README.md does)")
    a = p.parse_args(argv)
    readmes = a.readme or [ROOT / "README.md"]
    try:
        records = load_records(a.results_dir)
    except ResultsError as exc:
        print(f"results.py: {exc}", file=sys.stderr)
        return 2
    page = render_page(records)
    plot_dir = a.page.parent / PLOT_DIR
    stale: list[str] = []
    if not a.page.is_file() or a.page.read_text() != page.text:
        stale.append(str(a.page))
    missing = [n for n in page.plots if not (plot_dir / n).is_file()]
    stale += [str(plot_dir / n) for n in missing]
    blocks: dict[Path, str] = {}
    for readme in readmes:
        if readme.is_file():
            text = readme.read_text()
            new = with_block(text, headline_block(page, records, a.link))
            if new is not None and new != text:
                blocks[readme] = new
                stale.append(str(readme))
    if a.check:
        if stale:
            print("stale (run .venv/bin/python scripts/results.py): " + ", ".join(stale), file=sys.stderr)
            return 1
        return 0
    a.page.parent.mkdir(parents=True, exist_ok=True)
    _write(a.page, page.text)
    if page.plots or plot_dir.is_dir():
        plot_dir.mkdir(exist_ok=True)
        for name, (plot, data) in page.plots.items():
            if name in missing:
                plot.draw(data, plot_dir / name)
        for old in plot_dir.glob("*.png"):
            if old.name not in page.plots:
                old.unlink()
    for readme, text in blocks.items():
        _write(readme, text)
    print(f"wrote {a.page} ({sum(len(r) for r in records.values())} records, {len(records)} benchmarks)"
          + "".join(f", {r}" for r in blocks))
    return 0


def _write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


if __name__ == "__main__":
    sys.exit(main())
