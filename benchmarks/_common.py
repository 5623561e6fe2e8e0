"""What every benchmark shares: timing with compile and run apart, the header line, and the
kernel shapes' names."""

from __future__ import annotations

import datetime
import os
import platform
import time

import jax


def timed(fn, *args, repeat=3):
    """``(compile s, run s)``: the first call minus the best of ``repeat`` later calls, and
    that best call (``block_until_ready`` on every result)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return max(first - min(runs), 0.0), min(runs)


def header(dtype_name: str, command: str) -> str:
    """One line: the date, the device, the host, versions, the dtype and the command."""
    dev = jax.devices()[0]
    return (
        f"date {datetime.date.today()}, device {dev.device_kind} ({jax.default_backend()}), "
        f"host {platform.machine()} {os.cpu_count()} cores, jax {jax.__version__}, "
        f"{dtype_name}; command: {command}"
    )


def emit(table: str, out: str | None) -> None:
    """Print the table, and write it to ``out`` when given."""
    print(table)
    if out:
        with open(out, "w") as f:
            f.write(table)


def kernel_shape_spec(spec: str):
    """``"BxW"`` (gain sets x warps per program), then ``p`` (the next rows loaded ahead),
    e.g. ``"8x1p"``, as a ``KernelShape``. (The ``s`` flag, one program per tangent
    direction, was measured and dropped on 2026-12-21: benchmarks/RESULTS.md.)"""
    from momobs_jax.observers.stats import KernelShape

    flags = spec.lstrip("0123456789x")
    if flags not in ("", "p"):
        raise SystemExit(f"kernel shape {spec!r}: give BxW or BxWp (e.g. 8x1p)")
    blk, nw = (int(x) for x in spec[: len(spec) - len(flags)].split("x"))
    return KernelShape(blk, nw, flags == "p")


def kernel_shape_name(shape) -> str:
    """The :func:`kernel_shape_spec` name of a ``KernelShape``."""
    return f"{shape.block}x{shape.num_warps}" + ("p" if shape.prefetch else "")


def rounds(fns, repeat):
    """Best time of each function over ``repeat`` rounds, one call of each per round (after a
    warm-up call each), so that a load spike on a shared machine hits them alike."""
    for fn in fns.values():
        fn()  # warm-up
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best
