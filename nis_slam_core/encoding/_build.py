"""Ahead-of-time build and loading of the C++ CPU kernels of the encodings.

Build (from the project setup, once; idempotent, returns at once when up to date):

    python -m nis_slam_core.encoding._build

It compiles ``csrc/*.cpp`` with g++ -O3 -fopenmp through ``torch.utils.cpp_extension`` (needs
g++ and ninja) and installs ``_encoding_ext<EXT_SUFFIX>`` next to this file. Importing the
encodings never compiles anything: ``load_extension`` imports the installed binary only when
the build id embedded in it matches the current sources, torch and flags, and otherwise
returns None (the encodings then fall back to their pure-PyTorch reference).
"""

from __future__ import annotations

import argparse
import fcntl
import functools
import hashlib
import importlib
import logging
import os
import shutil
import sys
import sysconfig
import tempfile
from importlib import metadata
from pathlib import Path
from types import ModuleType

import torch

_LOG = logging.getLogger(__name__)

EXT_NAME = "_encoding_ext"
PACKAGE_DIR = Path(__file__).resolve().parent
SOURCE_DIR = PACKAGE_DIR / "csrc"
BUILD_DIR = PACKAGE_DIR / "build"
# -ffp-contract=off: no fused multiply-adds, so the float results match the PyTorch reference
# (same rounding) and the discrete lattice decisions agree exactly. -fno-trapping-math lets
# the vectoriser if-convert selects; it does not change any value.
CFLAGS = ("-O3", "-fopenmp", "-ffp-contract=off", "-fno-trapping-math")
LDFLAGS = ("-fopenmp",)
_MARKER = b"NIS_ENC_BUILD_ID="


def extension_path() -> Path:
    """Where the built extension lives (inside the package, importable as a submodule)."""
    return PACKAGE_DIR / (EXT_NAME + sysconfig.get_config_var("EXT_SUFFIX"))


def _sources() -> list[Path]:
    return sorted(p for p in SOURCE_DIR.iterdir() if p.suffix in (".cpp", ".h"))


def build_id() -> str:
    """Hash of the kernel sources, flags, torch and Python ABI: changes force a rebuild.

    Cheap: reads the sources and the torch distribution metadata.
    """
    h = hashlib.sha256()
    for path in _sources():
        h.update(path.name.encode())
        h.update(path.read_bytes())
    h.update(" ".join(CFLAGS + LDFLAGS).encode())
    h.update(metadata.version("torch").encode())
    h.update(sysconfig.get_config_var("EXT_SUFFIX").encode())
    return h.hexdigest()[:20]


def installed_build_id(path: Path | None = None) -> str | None:
    """The build id embedded in an installed binary, read from its bytes (no import)."""
    path = extension_path() if path is None else path
    try:
        data = path.read_bytes()
    except OSError:
        return None
    start = data.find(_MARKER)
    if start < 0:
        return None
    start += len(_MARKER)
    end = data.find(b";", start)
    return data[start:end].decode("ascii", "replace") if end > start else None


def is_up_to_date() -> bool:
    return installed_build_id() == build_id()


def build(verbose: bool = False) -> Path:
    """Compile and install the extension unless it is up to date; returns its path.

    Safe to run concurrently (a file lock serialises builders; installation is an atomic
    rename, so a process importing meanwhile sees the old or the new binary, never a partial).
    """
    target = extension_path()
    if is_up_to_date():
        return target
    from torch.utils import cpp_extension

    BUILD_DIR.mkdir(parents=True, exist_ok=True)
    with open(BUILD_DIR / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if is_up_to_date():
            return target
        bid = build_id()
        cpp_extension.load(
            name=EXT_NAME,
            sources=[str(p) for p in _sources() if p.suffix == ".cpp"],
            extra_cflags=[*CFLAGS, f"-DNIS_ENC_BUILD_ID={bid}"],
            extra_ldflags=list(LDFLAGS),
            build_directory=str(BUILD_DIR),
            verbose=verbose,
        )
        built = BUILD_DIR / f"{EXT_NAME}.so"
        if installed_build_id(built) != bid:
            raise RuntimeError(f"built {built} does not carry build id {bid}")
        fd, tmp = tempfile.mkstemp(dir=PACKAGE_DIR, prefix=f".{EXT_NAME}.", suffix=".tmp")
        os.close(fd)
        shutil.copyfile(built, tmp)
        os.chmod(tmp, 0o755)
        os.replace(tmp, target)
    return target


@functools.cache
def load_extension() -> ModuleType | None:
    """The compiled kernels, or None (logged once per process) when missing or stale."""
    bid = installed_build_id()
    if bid is None:
        _LOG.warning(
            "nis_slam_core encoding kernels are not built (%s missing); using the slow "
            "pure-PyTorch reference. Build them with: python -m nis_slam_core.encoding._build",
            extension_path().name,
        )
        return None
    if SOURCE_DIR.is_dir() and bid != build_id():
        _LOG.warning(
            "nis_slam_core encoding kernels are stale (built from other sources or another "
            "torch); using the slow pure-PyTorch reference. Rebuild with: "
            "python -m nis_slam_core.encoding._build"
        )
        return None
    try:
        return importlib.import_module(f"{__package__}.{EXT_NAME}")
    except ImportError as exc:
        _LOG.warning("cannot import the encoding kernels (%s); using the reference", exc)
        return None


def resolve_backend(backend: str) -> ModuleType | None:
    """Map a backend name to the kernel module (compiled) or None (reference).

    "auto": compiled when it loads, else reference (with a one-time warning);
    "compiled": the kernels, or RuntimeError; "reference": None.
    """
    if backend == "reference":
        return None
    if backend == "auto":
        return load_extension()
    if backend == "compiled":
        ext = load_extension()
        if ext is None:
            raise RuntimeError(
                "backend='compiled' but the encoding kernels are not built or stale; run "
                "python -m nis_slam_core.encoding._build"
            )
        return ext
    raise ValueError(f"backend must be 'auto', 'compiled' or 'reference', got {backend!r}")


def kernel_applies(x: torch.Tensor, table: torch.Tensor) -> bool:
    """Whether the CPU float32 kernels can take these tensors (else use the reference)."""
    return (
        x.device.type == "cpu"
        and table.device.type == "cpu"
        and x.dtype == table.dtype == torch.float32
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--verbose", action="store_true", help="show the compiler commands")
    parser.add_argument("--check", action="store_true", help="only report whether up to date")
    args = parser.parse_args(argv)
    if args.check:
        ok = is_up_to_date()
        print(f"{extension_path()}: {'up to date' if ok else 'missing or stale'}")
        return 0 if ok else 1
    print(build(verbose=args.verbose))
    return 0


if __name__ == "__main__":
    sys.exit(main())
