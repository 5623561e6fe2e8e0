"""Where the fused kernel's time goes: the same kernel with fewer statistics accumulated.

Variants, each timed like ``observer_throughput.py`` (SOSML, 7 joints padded to 8, float32):
``full`` (what the library runs: SSE, quiet sums, first detection, false alarms),
``sse`` (tracking SSE only), ``none`` (the observer recursion alone: the last estimate is
written out). The variants swap the kernel's accumulation function for this run only
(profiling, not a library option). GPU only.

    python benchmarks/profile_kernel.py --B 1048576 --T 1000
"""

from __future__ import annotations

import argparse

import jax
import numpy as np
from _common import emit
from observer_throughput import measure, problem

import momobs_jax.observers.stats as fused

FULL = fused._accumulate


def sse_only(keep, acc, est, k, r, thr, never):
    """The SSE alone; the other sums pass through (the library's own tracking-only option,
    ``statistics=("rmse",)``, is timed by ``observer_throughput.py --subset``)."""
    return (*FULL(keep[:1], acc[:1], est, k, r, thr, never), *acc[1:])


def nothing(keep, acc, est, k, r, thr, never):
    return (est, *acc[1:])  # keeps the recursion alive, adds no work


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--B", type=int, default=1 << 20)
    ap.add_argument("--T", type=int, default=1000)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if jax.default_backend() != "gpu":
        raise SystemExit("profile_kernel.py needs a GPU (the fused kernel)")
    data = problem(args.T)
    lines = [
        f"Fused SOSML kernel, B = {args.B}, T = {args.T}, {jax.devices()[0].device_kind}:",
        "",
        "| statistics accumulated | lane-steps/s | element-steps/s (8 padded joints) |",
        "|---|---|---|",
    ]
    for name, fn in (("full", FULL), ("sse", sse_only), ("none", nothing)):
        fused._accumulate = fn
        r = measure("SOSML", args.T, args.B, data, np.float32, True, 0, (128, 4))
        rate = args.T * args.B / r["fused_run"]
        lines.append(f"| {name} | {rate:.3g} | {8 * rate:.3g} |")
        print(lines[-1], flush=True)
    fused._accumulate = FULL
    table = "\n".join(lines) + "\n"
    emit(table, args.out)


if __name__ == "__main__":
    main()
