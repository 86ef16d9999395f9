"""Loading the compiled C++ CPU kernels of the encodings (built ahead of time by ``_build``).

Importing never compiles anything: ``load_extension`` imports the installed binary only when
the build id embedded in it matches the current sources, torch and flags, and otherwise
returns None (the encodings then fall back to their pure-PyTorch reference, with a warning
logged once per process).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import logging
import sysconfig
from importlib import metadata
from pathlib import Path
from types import ModuleType

import torch

_LOG = logging.getLogger(__name__)

EXT_NAME = "_encoding_ext"
PACKAGE_DIR = Path(__file__).resolve().parent
SOURCE_DIR = PACKAGE_DIR / "csrc"
# -ffp-contract=off: no fused multiply-adds, so the float results match the PyTorch reference
# (same rounding) and the discrete lattice decisions agree exactly. -fno-trapping-math lets
# the vectoriser if-convert selects; it does not change any value.
CFLAGS = ("-O3", "-fopenmp", "-ffp-contract=off", "-fno-trapping-math")
LDFLAGS = ("-fopenmp",)
_MARKER = b"NIS_ENC_BUILD_ID="
BUILD_HINT = "python -m nis_slam_core.encoding._build"


def extension_path() -> Path:
    """Where the built extension lives (inside the package, importable as a submodule)."""
    return PACKAGE_DIR / (EXT_NAME + sysconfig.get_config_var("EXT_SUFFIX"))


def sources() -> list[Path]:
    """The kernel sources (.cpp and .h), sorted."""
    return sorted(p for p in SOURCE_DIR.iterdir() if p.suffix in (".cpp", ".h"))


def build_id() -> str:
    """Hash of the kernel sources, flags, torch and Python ABI: changes force a rebuild."""
    h = hashlib.sha256()
    for path in sources():
        h.update(path.name.encode())
        h.update(path.read_bytes())
    h.update(" ".join(CFLAGS + LDFLAGS).encode())
    h.update(metadata.version("torch").encode())
    h.update(sysconfig.get_config_var("EXT_SUFFIX").encode())
    return h.hexdigest()[:20]


def installed_build_id(path: Path | None = None) -> str | None:
    """The build id embedded in a built binary, read from its bytes (no import)."""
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
    """Whether the installed binary was built from the current sources, flags and torch."""
    return installed_build_id() == build_id()


@functools.cache
def load_extension() -> ModuleType | None:
    """The compiled kernels, or None (logged once per process) when missing or stale."""
    bid = installed_build_id()
    if bid is None:
        _LOG.warning(
            "nis_slam_core encoding kernels are not built (%s missing); using the slow "
            "pure-PyTorch reference. Build them with: %s",
            extension_path().name,
            BUILD_HINT,
        )
        return None
    if SOURCE_DIR.is_dir() and bid != build_id():
        _LOG.warning(
            "nis_slam_core encoding kernels are stale (built from other sources or another "
            "torch); using the slow pure-PyTorch reference. Rebuild with: %s",
            BUILD_HINT,
        )
        return None
    try:
        return importlib.import_module(f"{__package__}.{EXT_NAME}")
    except ImportError as exc:
        _LOG.warning("cannot import the encoding kernels (%s); using the reference", exc)
        return None


def resolve_backend(backend: str) -> str:
    """The backend an encoding uses: "compiled" or "reference".

    "auto": compiled when the kernels load, else reference (with a one-time warning);
    "compiled": compiled, or RuntimeError when the kernels are missing; "reference": reference.
    """
    if backend == "reference":
        return "reference"
    if backend == "auto":
        return "reference" if load_extension() is None else "compiled"
    if backend == "compiled":
        if load_extension() is None:
            raise RuntimeError(
                "backend='compiled' but the encoding kernels are not built or stale; "
                f"run {BUILD_HINT}"
            )
        return "compiled"
    raise ValueError(f"backend must be 'auto', 'compiled' or 'reference', got {backend!r}")


def kernel_applies(x: torch.Tensor, table: torch.Tensor) -> bool:
    """Whether the CPU float32 kernels take these tensors (else the reference runs: CUDA or
    other devices, float64, ...)."""
    return (
        x.device.type == "cpu"
        and table.device.type == "cpu"
        and x.dtype == torch.float32
        and table.dtype == torch.float32
    )
