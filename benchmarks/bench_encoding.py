"""Encoding speed: pure-PyTorch reference vs compiled CPU kernels, forward + backward.

    python benchmarks/bench_encoding.py [--points 65536] [--threads 2] [--repeats 9]

Per encoding (permutohedral lattice, cube hash grid; paper defaults: 16 levels x 2 features,
2^16 entries per level, 2 cm finest, 1 m coarsest) and backend: the median wall time of a
forward pass and of forward + backward with gradients to the table and the positions, after
warm-up, on uniform random points in a 4 m cube (the least cache-friendly case). Prints a
table, then the figures as one JSON line (last line):

- ``points``, ``threads``, ``reference_ms``, ``compiled_ms``, ``speedup``: permutohedral
  forward + backward (grads to table and positions);
- ``reference_forward_ms``, ``compiled_forward_ms``, ``compiled_fwd_bwd_positions_ms``
  (frozen table, the tracking case), ``compiled_cpu_ms`` (process CPU time of the compiled
  forward + backward, all threads: about threads x wall when nothing else competes);
- the same under ``hashgrid_*`` keys, and ``load_average`` (the machine is shared: compare
  runs at similar load);
- ``map_bytes_room`` / ``map_bytes_room_uniform``: parameters of the paper's map
  (``ImplicitMap.size_bytes()``, 11 classes) of a 7 x 6 x 3 m room with 0.5 m margins, with
  scene-sized level tables (the default) and with every level at 2^16 entries.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable

import torch

from nis_slam_core.config import SlamConfig
from nis_slam_core.encoding import HashGridEncoding, PermutohedralEncoding
from nis_slam_core.encoding._kernels import BUILD_HINT, load_extension
from nis_slam_core.model import ImplicitMap
from results_file import record_result

ROOM_BOUNDS = torch.tensor([[-4.0, -3.5, -2.0], [4.0, 3.5, 2.0]])  # 7 x 6 x 3 m + 0.5 m margins


def room_map_bytes(table_sizing: str) -> int:
    """Parameter bytes of the default map of ROOM_BOUNDS with the given table sizing."""
    cfg = SlamConfig()
    cfg.encoding.table_sizing = table_sizing
    return ImplicitMap(cfg, ROOM_BOUNDS, n_classes=11).size_bytes()


def median_ms(fn: Callable[[], object], repeats: int, warmup: int) -> tuple[float, float]:
    """Median wall and process-CPU milliseconds of fn (CPU: all threads, this process only)."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def measure(enc: torch.nn.Module, x: torch.Tensor, repeats: int, warmup: int) -> dict[str, float]:
    """Median ms of forward, forward + backward (table and positions; also its CPU time),
    forward + backward (positions only, the frozen-map tracking case)."""
    xg = x.clone().requires_grad_(True)
    grad = torch.randn(x.shape[0], enc.out_dim, generator=torch.Generator().manual_seed(1))

    def forward() -> None:
        with torch.no_grad():
            enc(x)

    def both() -> None:
        torch.autograd.grad(enc(xg), (xg, enc.table), grad)

    def positions() -> None:
        enc.table.requires_grad_(False)
        try:
            torch.autograd.grad(enc(xg), (xg,), grad)
        finally:
            enc.table.requires_grad_(True)

    fwd_bwd, fwd_bwd_cpu = median_ms(both, repeats, warmup)
    return {
        "forward_ms": median_ms(forward, repeats, warmup)[0],
        "fwd_bwd_ms": fwd_bwd,
        "fwd_bwd_cpu_ms": fwd_bwd_cpu,
        "fwd_bwd_positions_ms": median_ms(positions, repeats, warmup)[0],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=65536)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=9, help="timed runs (compiled)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed runs first (compiled)")
    parser.add_argument("--reference-repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if load_extension() is None:
        raise SystemExit(f"compiled kernels missing: run {BUILD_HINT}")
    x = (torch.rand(args.points, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1) * 2.0

    figures: dict[str, float | int] = {"points": args.points, "threads": args.threads}
    print(f"{args.points} points, {args.threads} threads, load average {os.getloadavg()[0]:.2f}")
    header = f"{'forward':>9}{'fwd+bwd':>9}{'(cpu)':>9}{'fwd+bwd(x)':>12}  ms"
    print(f"{'encoding':<15}{'backend':<11}{header}")
    for name, cls, prefix in (
        ("permutohedral", PermutohedralEncoding, ""),
        ("hashgrid", HashGridEncoding, "hashgrid_"),
    ):
        res = {}
        for backend in ("reference", "compiled"):
            enc = cls(backend=backend)
            if backend == "reference":
                res[backend] = measure(enc, x, args.reference_repeats, 1)
            else:
                res[backend] = measure(enc, x, args.repeats, args.warmup)
            r = res[backend]
            print(
                f"{name:<15}{backend:<11}{r['forward_ms']:>9.1f}{r['fwd_bwd_ms']:>9.1f}"
                f"{r['fwd_bwd_cpu_ms']:>9.1f}{r['fwd_bwd_positions_ms']:>12.1f}"
            )
        ref, comp = res["reference"], res["compiled"]
        figures.update(
            {
                f"{prefix}reference_ms": round(ref["fwd_bwd_ms"], 2),
                f"{prefix}compiled_ms": round(comp["fwd_bwd_ms"], 2),
                f"{prefix}speedup": round(ref["fwd_bwd_ms"] / comp["fwd_bwd_ms"], 1),
                f"{prefix}reference_forward_ms": round(ref["forward_ms"], 2),
                f"{prefix}compiled_forward_ms": round(comp["forward_ms"], 2),
                f"{prefix}compiled_fwd_bwd_positions_ms": round(comp["fwd_bwd_positions_ms"], 2),
                f"{prefix}compiled_cpu_ms": round(comp["fwd_bwd_cpu_ms"], 2),
            }
        )
    figures["map_bytes_room"] = room_map_bytes("scene")
    figures["map_bytes_room_uniform"] = room_map_bytes("uniform")
    print(f"map of a 7 x 6 x 3 m room: {figures['map_bytes_room'] / 1e6:.2f} MB scene-sized tables, "
          f"{figures['map_bytes_room_uniform'] / 1e6:.2f} MB uniform")
    figures["load_average"] = round(os.getloadavg()[0], 2)
    print(json.dumps(figures))
    record_result("encoding", figures, parser, args)


if __name__ == "__main__":
    main()
