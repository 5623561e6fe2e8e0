"""Memory of observe_stats sweeps: the peak bytes per lane, and a sweep larger than the device.

1. Peak memory per lane (one lane = one 7-joint gain set on one trajectory), per observer,
   path (scan; fused kernel on a GPU) and T: on a GPU ``memory_stats()['peak_bytes_in_use']``
   minus the bytes in use before the data exist, in a fresh process per case (the peak
   cannot be reset), divided by the lanes; on the CPU ``memory_analysis()`` of the compiled
   call (arguments + outputs + temporaries). Next to it, ``momobs_jax._memory``'s estimate.
2. A sweep whose unchunked footprint is ``--over`` times the free memory (B chosen from the
   estimate and ``bytes_limit - bytes_in_use``; on the CPU ``--free-bytes`` pretends the
   device has that little): observe_stats splits it, the number of chunks and its
   lane-steps/s against the unchunked rate of a sweep that fits, in the same run. On a GPU
   the same sweep forced unchunked (``chunk_lanes=B``) shows what it would have done.

    python benchmarks/memory.py --kinds FO,SOSML --T 1000,10000 --out FILE      (GPU)
    python benchmarks/memory.py --T 200,1000 --B 2048 --free-bytes 5e7 --out FILE  (CPU)
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import emit, header
from observer_throughput import DT, THRESHOLD, gain_arrays, problem, to_gains

import momobs_jax as mo
from momobs_jax.observers import memory as _memory


def signals(T, S=1):
    """One trajectory (``S = 1``, ``(T, n)``) or ``S`` noise seeds' (``(S, T, n)``)."""
    runs = [problem(T, seed=s) for s in range(S)]
    stack = lambda i: jnp.asarray(  # noqa: E731
        runs[0][i] if S == 1 else np.stack([r[i] for r in runs]), jnp.float32
    )
    track, quiet, onset = (jnp.asarray(x, jnp.float32) for x in runs[0][4:])
    return dict(inputs=mo.ObserverInput(stack(0), stack(1), stack(2)), truth=stack(3),
                track=track, quiet=quiet, onset=onset)  # fmt: skip


def call(g, sig, **kw):
    return mo.observe_stats(g, sig["inputs"], sig["truth"], sig["track"], sig["quiet"], DT,
                            onset=sig["onset"], threshold=THRESHOLD, **kw)  # fmt: skip


def device_gains(kind, B, seed=0):
    """``B`` gain sets made on the device (a host array of 1e8 lanes would take long)."""

    @jax.jit
    def make(key):
        k = jax.random.split(key, 3)
        u = lambda k, lo, hi: jax.random.uniform(k, (B, 7), jnp.float32, lo, hi)  # noqa: E731
        if kind == "FO":
            return mo.FirstOrderGains(u(k[0], 10.0, 100.0))
        S1 = u(k[0], 20.0, 200.0)
        return mo.SOSMLGains(S1, 1.8 * jnp.sqrt(S1), u(k[1], 100.0, 2000.0), u(k[2], 10.0, 90.0))

    return make(jax.random.PRNGKey(seed))


def estimate(kind, T, fused, S=1):
    """``momobs_jax._memory``'s footprint of the call (traced only, for a 1-byte device)."""
    sig, g = signals(T, S), to_gains(kind, gain_arrays(kind, 8), jnp.float32)
    old, _memory.free_bytes = _memory.free_bytes, lambda device=None: 1
    try:
        jax.eval_shape(lambda g: call(g, sig, fused=fused), g)
    except MemoryError:
        pass
    finally:
        _memory.free_bytes = old
    return _memory.last_plan.footprint


def peak_child(kind, path, T, B):
    """(In a fresh process.) Peak bytes of one call on a GPU, from the bytes in use before."""
    dev = jax.devices()[0]
    before = dev.memory_stats()["bytes_in_use"]
    sig, g = signals(T), device_gains(kind, B)
    f = jax.jit(lambda g: call(g, sig, fused=path == "fused", chunk_lanes=B))
    jax.block_until_ready(f(g))
    stats = dev.memory_stats()
    print(json.dumps({"peak": stats["peak_bytes_in_use"] - before}))


def peak_per_lane(kind, path, T, B, gpu):
    if gpu:
        cmd = [sys.executable, __file__, "--peak-child", f"{kind},{path},{T},{B}"]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
        if out.returncode:
            return f"failed: {out.stderr.strip().splitlines()[-1][:200]}"
        return json.loads(out.stdout.strip().splitlines()[-1])["peak"] / B
    sig, g = signals(T), to_gains(kind, gain_arrays(kind, B), jnp.float32)
    fn = lambda g, sig: call(g, sig, fused=False, chunk_lanes=B)  # noqa: E731
    return _memory.compiled_bytes(fn, g, sig) / B


def rate(fn, g, lanes, T):
    """(compile + first run s, best of two runs s, lane-steps/s)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(g))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(2):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(g))
        runs.append(time.perf_counter() - t0)
    return first, min(runs), lanes * T / min(runs)


def sweep(kind, T, S, fused, over, free_override, gpu):
    """The sweep larger than the device: rows of the second table. With ``S`` seeds a lane's
    gains are a small part of its bytes (its results, ``S`` of them, dominate): the gains,
    allocated before the call, are in use and counted again in the call's ``kept`` bytes."""
    if free_override:
        _memory.free_bytes = lambda device=None: int(free_override)
    free = _memory.free_bytes()
    fp = estimate(kind, T, fused, S)
    # chunks keep every lane's results and gains (fp.kept): past SAFETY work/kept times the
    # memory no chunking fits, so the sweep is at most 95% of that
    over = min(over, 0.95 * _memory.SAFETY * fp.work / fp.kept)
    big = math.ceil((over * free - fp.fixed) / fp.work)
    fit = max(1, int(0.4 * _memory.SAFETY * free - fp.fixed) // fp.work)
    sig = signals(T, S)
    f = jax.jit(lambda g: call(g, sig, fused=fused))
    g_fit = device_gains(kind, fit)
    c_fit, r_fit, rate_fit = rate(f, g_fit, fit * S, T)
    plan_fit = _memory.last_plan
    del g_fit
    g_big = device_gains(kind, big, seed=1)
    c_big, r_big, rate_big = rate(f, g_big, big * S, T)
    plan_big = _memory.last_plan
    path = "fused" if fused else "scan"
    rows = [
        f"| {kind} | {path} | {T} | {S} | {fit} | {fp.total(fit) / free:.2f} | {plan_fit.chunks} | "
        f"{rate_fit:.3g} ({c_fit:.1f}) | 1 |",
        f"| {kind} | {path} | {T} | {S} | {big} | {fp.total(big) / free:.2f} | {plan_big.chunks} "
        f"(of {plan_big.chunk}) | {rate_big:.3g} ({c_big:.1f}) | {rate_big / rate_fit:.2f} |",
    ]
    forced = "-"
    if gpu and not free_override:  # what the whole call at once does
        try:
            whole = jax.jit(lambda g: call(g, sig, fused=fused, chunk_lanes=big))
            jax.block_until_ready(whole(g_big))
            forced = "completed"
        except Exception as err:  # RESOURCE_EXHAUSTED expected
            forced = f"{type(err).__name__}: {str(err).splitlines()[0][:160]}"
    return rows, free, over, forced


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", default="FO,SOSML")
    ap.add_argument("--T", default="1000,10000")
    ap.add_argument("--B", type=int, default=1 << 20, help="lanes for the peak per lane")
    ap.add_argument("--sweep-T", type=int, default=1000)
    ap.add_argument("--seeds", type=int, default=64, help="noise seeds of the large sweep")
    ap.add_argument("--over", type=float, default=1.5, help="the sweep's footprint / free")
    ap.add_argument("--free-bytes", type=float, default=0, help="pretend free bytes (CPU)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--peak-child", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.peak_child:
        kind, path, T, B = args.peak_child.split(",")
        return peak_child(kind, path, int(T), int(B))
    gpu = jax.default_backend() == "gpu"
    paths = ("scan", "fused") if gpu else ("scan",)
    lines = [
        header("float32", "python benchmarks/memory.py " + " ".join(sys.argv[1:])),
        "",
        f"Peak memory per lane (bytes; one lane = one 7-joint gain set, one trajectory, all "
        f"five statistics), B = {args.B} lanes, "
        + ("peak_bytes_in_use, one process per case" if gpu else "memory_analysis()")
        + "; estimate = momobs_jax._memory's bytes per lane (work) and fixed bytes:",
        "",
        "| observer | path | T | measured bytes/lane | estimated bytes/lane | estimated fixed "
        "bytes | kept bytes/lane in chunks |",
        "|---|---|---|---|---|---|---|",
    ]
    for kind in args.kinds.split(","):
        for path in paths:
            for T in map(int, args.T.split(",")):
                fp = estimate(kind, T, path == "fused")
                got = peak_per_lane(kind, path, T, args.B, gpu)
                cell = f"{got:.0f}" if isinstance(got, float) else got
                lines.append(f"| {kind} | {path} | {T} | {cell} | {fp.work} | {fp.fixed} | "
                             f"{fp.kept} |")  # fmt: skip
                print(lines[-1], flush=True)
    kind = args.kinds.split(",")[-1]
    rows, free, over, forced = sweep(kind, args.sweep_T, args.seeds, gpu, args.over,
                                     args.free_bytes, gpu)  # fmt: skip
    lines += [
        "",
        f"A sweep larger than the device: {free / 2**30:.3g} GiB free"
        + (" (pretended: --free-bytes)" if args.free_bytes else " (bytes_limit - bytes_in_use)")
        + f", the sweep's unchunked footprint {over:.2f}x that; lane-steps/s against a sweep "
        "that fits, same run (automatic chunking, chunk_lanes=None):",
        "",
        "| observer | path | T | seeds S | B gain sets | unchunked footprint / free | chunks | "
        "lane-steps/s (lane = gain set x seed; compile + first run s) | rate / fitting rate |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"The large sweep forced unchunked (chunk_lanes=B): {forced}",
        "",
    ]
    emit("\n".join(lines), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
