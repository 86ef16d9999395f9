"""Ahead-of-time build of the C++ CPU kernels of the encodings (run by the project setup).

    python -m nis_slam_core.encoding._build [--check] [--verbose]

Compiles ``csrc/*.cpp`` with g++ -O3 -fopenmp through ``torch.utils.cpp_extension`` (needs a
C++ compiler and ninja) and installs ``_encoding_ext<EXT_SUFFIX>`` next to this file, with
object files kept in ``build/`` beside it for incremental rebuilds. Idempotent: returns at
once when the installed binary matches the sources (see ``_kernels.build_id``). Safe to run
concurrently: a file lock serialises builders and installation is an atomic rename, so a
process importing meanwhile sees the old or the new binary, never a partial one.
"""

from __future__ import annotations

import argparse
import fcntl
import os
import shutil
import sys
import tempfile
from pathlib import Path

from nis_slam_core.encoding._kernels import (
    CFLAGS,
    EXT_NAME,
    LDFLAGS,
    PACKAGE_DIR,
    build_id,
    extension_path,
    installed_build_id,
    is_up_to_date,
    sources,
)

BUILD_DIR = PACKAGE_DIR / "build"


def build(verbose: bool = False) -> Path:
    """Compile and install the extension unless it is up to date; returns its path."""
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
            sources=[str(p) for p in sources() if p.suffix == ".cpp"],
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
        try:
            shutil.copyfile(built, tmp)
            os.chmod(tmp, 0o755)
            os.replace(tmp, target)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Build the encodings' C++ CPU kernels.")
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
