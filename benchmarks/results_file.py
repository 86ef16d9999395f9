"""Results files: every benchmark appends its final figures to ``results/<bench>.jsonl``.

A benchmark prints its figures last as one JSON line and hands the same dict to
:func:`record_result`, which appends one record (one JSON object per line) to
``results/<bench>.jsonl`` in the repository (``NIS_SLAM_RESULTS_DIR`` points elsewhere, e.g.
for tests). ``scripts/results.py`` renders ``docs/results.md`` and the README's headline table
from these files, so a figure in the docs is always one a benchmark run wrote.

A record's keys:

- ``bench``: the benchmark's name (``bench_<name>.py``);
- ``config``: a short label of what was run: ``"defaults"``, or the arguments that differ from
  the benchmark's defaults (``"--frames 90 --width 160"``); ``scripts/results.py`` shows the
  newest record per (bench, config);
- ``label``: ``"default"`` when the run is the benchmark's standard setting on the shipped
  configuration, ``"lab"`` when it is not (a demo config, a small image, deep queues, a short
  run, a non-default argument); ``lab_reasons`` says why;
- ``args``: every argument as parsed (JSON-able values);
- ``commit``, ``uncommitted_changes``: the checked-out commit and whether tracked files under
  the code folders differed from it;
- ``date``: UTC, ISO 8601, when the record was written; ``wall_s``: the process's age then;
- ``machine``: ``cores`` (usable by this process), ``cpu`` (model name), ``memory_gib``,
  ``load_average`` (1, 5, 15 minutes, when the record was written: the machine may be shared);
- ``figures``: the benchmark's JSON figures, unchanged.

Appends are atomic: under an exclusive lock on the results folder the file is rewritten to a
temporary file beside it and renamed over the old one, so a reader never sees half a record and
two benchmarks finishing together both land.
"""

from __future__ import annotations

import argparse
import datetime as dt
import fcntl
import json
import os
import subprocess
import tempfile
import time
from collections.abc import Iterable, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CODE_DIRS = ("nis_slam_core", "nis_slam_ros", "benchmarks", "configs", "launch_scripts", "models")
# Arguments that say where files go, not what is measured: left out of the config label.
NEUTRAL_ARGS = frozenset({"work", "out", "scenes_dir", "data", "timeout", "ar_demo"})


def results_dir() -> Path:
    """Where the results files live: ``$NIS_SLAM_RESULTS_DIR`` or ``<repo>/results``."""
    return Path(os.environ.get("NIS_SLAM_RESULTS_DIR") or ROOT / "results")


def _jsonable(value: object) -> object:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def _flag(name: str, value: object) -> str:
    flag = "--" + name.replace("_", "-")
    if value is True:
        return flag
    if isinstance(value, list):
        return " ".join(f"{flag} {v}" for v in value) if name == "set" else f"{flag} {','.join(map(str, value))}"
    return f"{flag} {value}"


def changed_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict[str, object]:
    """The arguments whose value differs from the parser's default, paths left out."""
    return {k: v for k, v in vars(args).items()
            if k not in NEUTRAL_ARGS and v != parser.get_default(k)}


def config_label(changed: Mapping[str, object]) -> str:
    """``"defaults"`` or the changed arguments as flags, e.g. ``"--frames 90 --set seed=1"``."""
    return " ".join(_flag(k, _jsonable(v)) for k, v in sorted(changed.items())) or "defaults"


def code_version() -> tuple[str | None, bool]:
    """(short commit of HEAD, whether tracked code/config files differ from it)."""
    git = ["git", "-C", str(ROOT)]
    try:
        commit = subprocess.run(git + ["rev-parse", "--short=10", "HEAD"], capture_output=True, text=True,
                                timeout=30).stdout.strip()
        dirty = subprocess.run(git + ["status", "--porcelain", "--untracked-files=no", "--", *CODE_DIRS],
                               capture_output=True, text=True, timeout=30).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return None, False
    return commit or None, bool(dirty)


def machine() -> dict[str, object]:
    """Cores usable by this process, CPU model, its family / model numbers and widest vector
    instructions (``cpu_id``: virtual machines of one model name differ, several times in
    speed), memory (GiB) and the 1/5/15-min load averages."""
    cpu, info = "unknown", {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "cpu family", "model", "flags") and key not in info:
                info[key] = " ".join(value.split())
            if key == "flags":
                break
    except OSError:
        pass
    cpu = info.get("model name", cpu)
    flags = set(info.get("flags", "").split())
    isa = next((f for f in ("avx512f", "avx2", "avx", "sse4_2", "neon", "asimd") if f in flags), "")
    cpu_id = ", ".join(part for part in (f"family {info['cpu family']} model {info['model']}"
                                         if "cpu family" in info and "model" in info else "", isa) if part)
    memory = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                memory = round(int(line.split()[1]) / 2**20, 1)
                break
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cores": cores, "cpu": cpu, "cpu_id": cpu_id, "memory_gib": memory,
            "load_average": [round(v, 2) for v in os.getloadavg()]}


def process_age_s() -> float | None:
    """Seconds since this process started (Linux ``/proc``), or None where unknown."""
    try:
        start_ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return round(uptime_s - start_ticks / os.sysconf("SC_CLK_TCK"), 1)


def append_record(path: Path, record: Mapping[str, object]) -> None:
    """Append ``record`` as one JSON line to ``path``, atomically (lock, temp file, rename)."""
    line = json.dumps(record)  # keys in the benchmark's order: tables follow it
    if "\n" in line:
        raise ValueError("a record must serialise to one line")
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = os.open(path.parent, os.O_RDONLY)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        old = path.read_bytes() if path.exists() else b""
        if old and not old.endswith(b"\n"):
            old += b"\n"  # a file cut short by hand: keep its lines, start ours on a fresh one
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(old + line.encode() + b"\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    finally:
        os.close(lock)  # releases the lock


def record_result(bench: str, figures: Mapping[str, object], parser: argparse.ArgumentParser,
                  args: argparse.Namespace, lab: Iterable[str] = ()) -> Path:
    """Append this run's record to ``results/<bench>.jsonl``; returns the file's path.

    ``lab``: reasons this benchmark's run is a lab result whatever its arguments (e.g. "demo
    params, 160x120 images"); any argument changed from its default adds one more.
    """
    if not bench.isidentifier():
        raise ValueError(f"benchmark name must be an identifier, got {bench!r}")
    changed = changed_args(parser, args)
    reasons = list(lab)
    if changed:
        reasons.append("non-default arguments")
    commit, dirty = code_version()
    record = {
        "bench": bench, "config": config_label(changed), "label": "lab" if reasons else "default",
        "lab_reasons": reasons, "args": {k: _jsonable(v) for k, v in sorted(vars(args).items())},
        "commit": commit, "uncommitted_changes": dirty,
        "date": dt.datetime.fromtimestamp(time.time(), dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "wall_s": process_age_s(), "machine": machine(), "figures": dict(figures),
    }
    path = results_dir() / f"{bench}.jsonl"
    append_record(path, record)
    return path


def small_image(width: int, height: int) -> list[str]:
    """A lab reason when the images are smaller than a 640x480 camera's, else none."""
    return [f"{width}x{height} images"] if width * height < 640 * 480 else []
