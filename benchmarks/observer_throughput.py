"""Observer throughput (lane-steps per second) and single-step latency.

One lane = one 7-joint observer, one step = one sample. Gain sweeps: B gain sets observe one
trajectory (inputs computed once, shared), metrics accumulated in the loop (no (B, T, n)
array). Paths, all timed in the same run (compile and run separately, block_until_ready):

- numpy: vectorised over lanes, a Python loop over time (what a careful researcher writes);
- scan: ``jit(vmap(lax.scan))`` (the reference path);
- fused: one Pallas kernel holding the whole time loop (GPU only).

    python benchmarks/observer_throughput.py --B 1000,10000,100000,1000000 --T 1000,10000

Prints a markdown table (and writes it to --out if given).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import momobs_jax as mo
from momobs_jax._fused import observe_stats, stats_fused

N = 7
DT = 1e-3


def problem(T, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    tau_e = np.stack([np.where(t > 0.1, 5.0 * (j + 1) / N, 0.0) for j in range(N)], axis=1)
    tau, beta = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    p = np.concatenate([np.zeros((1, N)), np.cumsum((tau + beta + tau_e)[:-1], axis=0) * DT])
    return tau, beta, p, tau_e, (t > 0.3).astype(float), (t < 0.1).astype(float)


def gains(B, seed=1):
    rng = np.random.default_rng(seed)
    S1 = rng.uniform(20, 200, (B, N))
    return S1, 1.8 * np.sqrt(S1), rng.uniform(100, 2000, (B, N)), rng.uniform(10, 90, (B, N))


def numpy_sosml(g, tau, beta, p, truth, track, dtype):
    S1, T1, S2, T2 = (x.astype(dtype) for x in g)
    p_hat = np.broadcast_to(p[0].astype(dtype), S1.shape).copy()
    sigma = np.zeros_like(S1)
    sse = np.zeros_like(S1)
    dt = dtype(DT)
    for k in range(p.shape[0]):
        e = p_hat - p[k]
        sse += track[k] * (sigma - truth[k]) ** 2
        s = np.sign(e)
        p_hat += dt * (tau[k] + beta[k] - T1 * s * np.sqrt(np.abs(e)) - T2 * e + sigma)
        sigma -= dt * (S1 * s + S2 * e)
    return sse


def timed(fn, *args, repeat=3):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return first - min(runs), min(runs)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--B", default="1000,10000,100000")
    ap.add_argument("--T", default="1000")
    ap.add_argument("--numpy-max-B", type=int, default=100_000)
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    dtype = np.float64 if args.x64 else np.float32
    gpu = jax.default_backend() == "gpu"
    rows = []
    for T in map(int, args.T.split(",")):
        tau, beta, p, tau_e, track, quiet = problem(T)
        inp = mo.ObserverInput(*(jnp.asarray(x, dtype) for x in (tau, beta, p)))
        truth, tr, qu = (jnp.asarray(x, dtype) for x in (tau_e, track, quiet))
        for B in map(int, args.B.split(",")):
            g = mo.SOSMLGains(*(jnp.asarray(x, dtype) for x in gains(B)))
            row = {"T": T, "B": B}
            scan = jax.jit(
                lambda g, x=inp, y=truth, a=tr, b=qu: observe_stats(g, x, y, a, b, DT, fused=False)
            )
            row["scan_compile"], row["scan_run"] = timed(scan, g)
            if gpu and dtype == np.float32:
                try:
                    fused = jax.jit(
                        lambda g, x=inp, y=truth, a=tr, b=qu: stats_fused(g, x, y, a, b, DT)
                    )
                    row["fused_compile"], row["fused_run"] = timed(fused, g)
                    a, b = np.asarray(scan(g).sse), np.asarray(fused(g).sse)
                    row["fused_equal"] = (
                        "bit-identical"
                        if np.array_equal(a, b)
                        else (f"max rel {np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-30)):.1e}")
                    )
                except Exception as err:  # report and go on with the other paths
                    row["fused_equal"] = f"failed: {type(err).__name__}: {str(err)[:200]}"
                    print(row["fused_equal"], flush=True)
            if B <= args.numpy_max_B and T * B <= 1e8:
                npg = tuple(x.astype(dtype) for x in gains(B))
                t0 = time.perf_counter()
                numpy_sosml(npg, tau.astype(dtype), beta.astype(dtype), p.astype(dtype),
                            tau_e.astype(dtype), track.astype(dtype), dtype)  # fmt: skip
                row["numpy_run"] = time.perf_counter() - t0
            rows.append(row)
            print(row, flush=True)
    # one jitted step of one 7-joint observer (the number that matters in a 1 kHz loop)
    g1 = mo.SOSMLGains(*(jnp.full(N, v, dtype) for v in (80.0, 17.9, 1600.0, 80.0)))
    x1 = mo.ObserverInput(*(jnp.zeros(N, dtype) for _ in range(3)))
    state = mo.SLIDING_MODE.init(g1, x1)
    step = jax.jit(lambda s, x: mo.SLIDING_MODE.step(g1, s, x, DT))
    jax.block_until_ready(step(state, x1))
    n_calls = 20000
    t0 = time.perf_counter()
    for _ in range(n_calls):
        state, out = step(state, x1)
    jax.block_until_ready(out)
    latency = (time.perf_counter() - t0) / n_calls
    table = report(rows, latency, dtype, args)
    print(table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table)


def report(rows, latency, dtype, args):
    dev = jax.devices()[0]
    lines = [
        f"date {datetime.date.today()}, device {dev.device_kind} ({jax.default_backend()}), "
        f"host {platform.machine()} {os.cpu_count()} cores, jax {jax.__version__}, "
        f"{np.dtype(dtype).name}; command: python benchmarks/observer_throughput.py "
        f"--B {args.B} --T {args.T}{' --x64' if args.x64 else ''}",
        "",
        "| T | B lanes | numpy lane-steps/s | scan lane-steps/s (compile s) | fused lane-steps/s (compile s) | fused / scan | scan / numpy | fused / numpy | fused vs scan |",
        "|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    numpy_rate = {}
    for r in rows:
        if "numpy_run" in r:
            numpy_rate[r["T"]] = r["T"] * r["B"] / r["numpy_run"]  # largest B measured
    for r in rows:
        work = r["T"] * r["B"]
        scan = work / r["scan_run"]
        fused = work / r["fused_run"] if "fused_run" in r else None
        base = work / r["numpy_run"] if "numpy_run" in r else numpy_rate.get(r["T"])
        star = "" if "numpy_run" in r else "*"
        cells = [
            str(r["T"]), f"{r['B']:.0e}", f"{base:.2e}{star}" if base else "-",
            f"{scan:.2e} ({r['scan_compile']:.1f})",
            f"{fused:.2e} ({r['fused_compile']:.1f})" if fused else "-",
            f"{fused / scan:.1f}x" if fused else "-",
            f"{scan / base:.0f}x" if base else "-",
            f"{fused / base:.0f}x" if fused and base else "-",
            r.get("fused_equal", "-"),
        ]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "\\* numpy not run at this size: its rate at the largest size it ran (it is flat in B).",
        "",
        f"One jitted SOSML step, one 7-joint robot, called from Python: {1e6 * latency:.1f} us.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
