"""Observer throughput (lane-steps per second) and the CPU latency of one observer step.

One lane = one 7-joint observer, one step = one sample. B gain sets observe one trajectory
(inputs computed once, shared), statistics (tracking SSE, quiet-window sums, first
detection, false alarms) accumulated in the loop, no (B, T, n) array. Paths, timed in the
same run (compile and run separately, block_until_ready, best of 3 runs):

- numpy: vectorised over lanes, a Python loop over time, the same statistics (what a
  careful researcher writes);
- scan: ``observe_stats(..., fused=False)``, ``jit(vmap(lax.scan))`` (the reference path);
- fused: ``observe_stats(..., fused=True)``, one Pallas (Triton) kernel (GPU, float32).

``--subset rmse`` adds the statistics-subset case: the same paths accumulating only the
named statistics (a tracking-only sweep) against all five sums, at the largest B and T, in
the same run (the kept sums checked bit-identical to the full call's).

    python benchmarks/observer_throughput.py --B 1000,10000 --T 1000 [--x64] [--out FILE]

Prints a markdown table (and writes it to --out if given).
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import emit, header, timed

import momobs_jax as mo

N = 7
DT = 1e-3
THRESHOLD = 3.0


def problem(T, seed=0):
    """A synthetic 7-joint trajectory: random tau, beta; a step of tau_e at 0.1 s."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    tau_e = np.where(t[:, None] > 0.1, 5.0 * (np.arange(N) + 1) / N, 0.0)
    tau, beta = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    p = np.concatenate([np.zeros((1, N)), np.cumsum((tau + beta + tau_e)[:-1], axis=0) * DT])
    weights = [(t > 0.3), (t < 0.1), (t >= 0.1) & (t < 0.2)]  # track, quiet, onset
    return (tau, beta, p, tau_e, *[w.astype(float) for w in weights])


def gain_arrays(kind, B, seed=1):
    rng = np.random.default_rng(seed)
    if kind == "FO":
        return (rng.uniform(10, 100, (B, N)),)
    if kind == "FFO":  # the FO's range, a low-pass 2-10x faster
        K = rng.uniform(10, 100, (B, N))
        return K, K * rng.uniform(2, 10, (B, N))
    if kind == "MO2":
        return rng.uniform(40, 200, (B, N)), rng.uniform(10, 50, (B, N))
    if kind == "ESO":
        return (rng.uniform(20, 150, (B, N)),)
    if kind == "DOB":
        return (rng.uniform(10, 100, (B, N)),)
    if kind in ("KF", "KFSS"):  # noise levels around the default's (50 rad/s)
        R = np.full((B, N), 1e-6)
        Q = 50.0**4 * R * DT * np.exp(rng.uniform(-3, 3, (B, N)))
        return (Q, R) if kind == "KF" else tuple(mo.steady_kalman_gains(Q, R, DT))
    S1 = rng.uniform(20, 200, (B, N))  # SOSML and SOSMLi: the same gains
    if kind == "SOSM":
        return S1, 1.8 * np.sqrt(S1), np.zeros((B, N)), np.zeros((B, N))
    return S1, 1.8 * np.sqrt(S1), rng.uniform(100, 2000, (B, N)), rng.uniform(10, 90, (B, N))


def to_gains(kind, arrays, dtype):
    a = [jnp.asarray(x, dtype) for x in arrays]
    simple = {"FO": mo.FirstOrderGains, "FFO": mo.FilteredFOGains, "MO2": mo.SecondOrderGains,
              "ESO": mo.ESOGains, "DOB": mo.DOBGains, "KF": mo.KalmanGains,
              "KFSS": mo.SteadyKalmanGains}  # fmt: skip
    if kind in simple:
        return simple[kind](*a)
    return mo.SOSMGains(a[0], a[1]) if kind == "SOSM" else mo.SOSMLGains(*a)


def discretization(kind):
    """``SOSMLi``: the implicit (backward-Euler) SOSML on the SOSML's gains."""
    return "implicit" if kind == "SOSMLi" else "explicit"


def numpy_stats(kind, g, tau, beta, p, truth, track, quiet, onset, dtype):
    """The careful researcher's numpy: vectorised over lanes, a loop over time."""
    g = [x.astype(dtype) for x in g]
    dt, T = dtype(DT), p.shape[0]
    shape = g[0].shape
    sse, qs, qq, alarms = (np.zeros(shape, dtype) for _ in range(4))
    first = np.full(shape, T, dtype)
    if kind in ("FO", "FFO", "MO2"):
        integral, z = np.zeros(shape, dtype), np.zeros(shape, dtype)
    else:
        S1, T1, S2, T2 = g
        p_hat, sigma = np.broadcast_to(p[0], shape).astype(dtype), np.zeros(shape, dtype)
        drive = np.zeros(shape, dtype)
    for k in range(T):
        if kind in ("FO", "FFO"):
            r = g[0] * (p[k] - p[0] - integral)
            integral += dt * (tau[k] + beta[k] + r)
            est = r if kind == "FO" else z + g[1] * dt * (r - z)
            z = est
        elif kind == "MO2":
            e = p[k] - p[0] - integral
            integral += dt * (tau[k] + beta[k] + z)
            z = z + dt * (g[0] * (g[1] * e - z))
            est = z
        elif kind == "SOSMLi":  # backward Euler, the step solved in closed form
            w = p_hat + dt * (drive + sigma) - p[k]
            a, b, c = 1 + dt * T2 + dt * (dt * S2), dt * T1, dt * (dt * S1)
            excess = np.maximum(np.abs(w) - c, 0)
            r = 2 * excess / (b + np.sqrt(b * b + 4 * a * excess))
            e = np.where(np.abs(w) <= c, 0, np.sign(w) * r * r)
            s = np.where(np.abs(w) <= c, w / c, np.sign(w))
            sigma = sigma - dt * (S1 * s + S2 * e)
            p_hat, drive, est = p[k] + e, tau[k] + beta[k] + 0 * sigma, sigma
        else:
            est = sigma.copy()
            e = p_hat - p[k]
            s = np.sign(e)
            p_hat += dt * (tau[k] + beta[k] - T1 * s * np.sqrt(np.abs(e)) - T2 * e + sigma)
            sigma -= dt * (S1 * s + S2 * e)
        over = np.abs(est) > THRESHOLD
        sse += track[k] * (est - truth[k]) ** 2
        qs += quiet[k] * est
        qq += quiet[k] * est**2
        alarms += quiet[k] * over
        if onset[k]:
            first = np.where(over & (first == T), k, first)
    return sse


def compare(a, b):
    """``bit-identical``, or the largest difference relative to the largest value and the
    relative difference of the mean over lanes (sign decisions at round-off level |p~| send
    chattering trajectories apart: a change of rounding changes them, not their statistics)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if np.array_equal(a, b):
        return "bit-identical"
    scale = max(np.max(np.abs(a)), 1e-30)
    mean = abs(np.mean(a) - np.mean(b)) / max(abs(np.mean(a)), 1e-30)
    return f"max diff/max {np.max(np.abs(a - b)) / scale:.0e}, mean {mean:.0e}"


def measure(kind, T, B, data, dtype, gpu, numpy_max_work, fused_config):
    tau, beta, p, tau_e, track, quiet, onset = data
    inp = mo.ObserverInput(*(jnp.asarray(x, dtype) for x in (tau, beta, p)))
    truth, tr, qu, on = (jnp.asarray(x, dtype) for x in (tau_e, track, quiet, onset))
    arrays = gain_arrays(kind, B)
    g = to_gains(kind, arrays, dtype)
    row = {"kind": kind, "T": T, "B": B}

    def path(fused, **kw):
        return jax.jit(
            lambda g: observe_stats_all(
                g, inp, truth, tr, qu, on, fused=fused, discretization=discretization(kind), **kw
            )
        )

    scan = path(False)
    row["scan_compile"], row["scan_run"] = timed(scan, g)
    # blocked: an unfinished reference would be charged to the next row's first call
    ref = jax.block_until_ready(scan(g))
    if gpu and dtype == np.float32:
        block, warps = fused_config
        try:
            fused = path(True, block=block, num_warps=warps)
            row["fused_compile"], row["fused_run"] = timed(fused, g)
            got = fused(g)
            row["fused_equal"] = "; ".join(
                f"{name} {compare(a, b)}" for name, a, b in zip(ref._fields, ref, got, strict=True)
                if name in ("sse", "first")
            )  # fmt: skip
        except Exception as err:  # report it and go on with the other paths
            row["fused_equal"] = f"failed: {type(err).__name__}: {str(err)[:300]}"
            print(row["fused_equal"], file=sys.stderr, flush=True)
    if T * B <= numpy_max_work and kind not in ("ESO", "DOB", "KF", "KFSS"):  # (no numpy reference)
        t0 = time.perf_counter()
        sse = numpy_stats(kind, arrays, tau.astype(dtype), beta.astype(dtype), p.astype(dtype),
                          tau_e.astype(dtype), track, quiet, onset, dtype)  # fmt: skip
        row["numpy_run"] = time.perf_counter() - t0
        row["numpy_equal"] = compare(sse, ref.sse)
    return row


def measure_subset(kind, T, B, data, dtype, gpu, statistics, fused_config):
    """All five sums against ``statistics`` only, scan (and kernel on a GPU): one row each."""
    tau, beta, p, tau_e, track, quiet, onset = data
    inp = mo.ObserverInput(*(jnp.asarray(x, dtype) for x in (tau, beta, p)))
    truth, tr, qu, on = (jnp.asarray(x, dtype) for x in (tau_e, track, quiet, onset))
    g = to_gains(kind, gain_arrays(kind, B), dtype)
    paths = [("scan", dict(fused=False))]
    if gpu and dtype == np.float32:
        block, warps = fused_config
        paths.append(("fused", dict(fused=True, block=block, num_warps=warps)))
    rows = []
    for name, kw in paths:
        kw = dict(kw, discretization=discretization(kind))
        full = jax.jit(lambda g, kw=kw: observe_stats_all(g, inp, truth, tr, qu, on, **kw))
        part = jax.jit(lambda g, kw=kw: observe_stats_all(g, inp, truth, tr, qu, on,
                                                           statistics=statistics, **kw))  # fmt: skip
        _, t_full = timed(full, g)
        c_part, t_part = timed(part, g)
        a, b = full(g), part(g)
        same = "; ".join(f"{f} {compare(getattr(a, f), getattr(b, f))}"
                         for f in b._fields if getattr(b, f) is not None)  # fmt: skip
        rows.append(f"| {kind} | {name} | {T} | {B:.0e} | {T * B / t_full:.3g} | "
                    f"{T * B / t_part:.3g} ({c_part:.1f}) | {t_full / t_part:.2f}x | {same} |")  # fmt: skip
        print(rows[-1], flush=True)
    return rows


def observe_stats_all(g, inp, truth, tr, qu, on, **kw):
    return mo.observe_stats(g, inp, truth, tr, qu, DT, onset=on, threshold=THRESHOLD, **kw)


def latency_cpu(dtype, n_calls=20000):
    """One jitted 7-joint SOSML step on the CPU, called from Python (a 1 kHz loop)."""
    cpu = jax.devices("cpu")[0]
    put = lambda x: jax.device_put(jnp.asarray(x, dtype), cpu)  # noqa: E731
    g1 = mo.SOSMLGains(*(put(np.full(N, v)) for v in (80.0, 17.9, 1600.0, 80.0)))
    x1 = mo.ObserverInput(*(put(np.zeros(N)) for _ in range(3)))
    state = mo.SLIDING_MODE.init(g1, x1)
    step = jax.jit(lambda s, x: mo.SLIDING_MODE.step(g1, s, x, DT))
    jax.block_until_ready(step(state, x1))
    t0 = time.perf_counter()
    for _ in range(n_calls):
        state, out = step(state, x1)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / n_calls


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--B", default="1000,10000")
    ap.add_argument("--T", default="1000")
    ap.add_argument("--kinds", default="FO,SOSM,SOSML,SOSMLi", help="SOSMLi: implicit SOSML")
    ap.add_argument("--numpy-max-work", type=float, default=2e8, help="max T*B for numpy")
    ap.add_argument("--fused-config", default="128x4", help="gain sets per program x warps")
    ap.add_argument(
        "--sweep-configs",
        default="",
        help="e.g. 32x1,64x2,128x4: the kernel at the largest B and T, per config",
    )
    ap.add_argument(
        "--subset",
        default="",
        help="e.g. rmse: also time these statistics only against all five (largest B, T)",
    )
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    dtype = np.float64 if args.x64 else np.float32
    gpu = jax.default_backend() == "gpu"
    config = tuple(int(v) for v in args.fused_config.split("x"))
    rows = []
    for T in map(int, args.T.split(",")):
        data = problem(T)
        for kind in args.kinds.split(","):
            for B in map(int, args.B.split(",")):
                rows.append(measure(kind, T, B, data, dtype, gpu, args.numpy_max_work, config))
                print(rows[-1], flush=True)
    table = report(rows, latency_cpu(dtype), dtype, args)
    if args.sweep_configs and gpu:
        T, B = max(map(int, args.T.split(","))), max(map(int, args.B.split(",")))
        data = problem(T)
        table += f"\nKernel configurations, SOSML, T = {T}, B = {B}:\n\n"
        table += "| gain sets per program x warps | lane-steps/s | compile s |\n|---|---|---|\n"
        for c in args.sweep_configs.split(","):
            cfg = tuple(int(v) for v in c.split("x"))
            r = measure("SOSML", T, B, data, dtype, gpu, 0, cfg)
            rate = f"{T * B / r['fused_run']:.3g}" if "fused_run" in r else r["fused_equal"]
            table += f"| {c} | {rate} | {r.get('fused_compile', float('nan')):.1f} |\n"
            print(table.splitlines()[-1], flush=True)
    if args.subset:
        T, B = max(map(int, args.T.split(","))), max(map(int, args.B.split(",")))
        data, stats = problem(T), tuple(args.subset.split(","))
        table += (f"\nStatistics subset: statistics={stats} against all five sums, same run:\n\n"
                  "| observer | path | T | B lanes | all five lane-steps/s | subset lane-steps/s "
                  "(compile s) | subset / all | kept sums vs the full call |\n"
                  "|---|---|---|---|---|---|---|---|\n")  # fmt: skip
        for kind in args.kinds.split(","):
            rows_s = measure_subset(kind, T, B, data, dtype, gpu, stats, config)
            table += "\n".join(rows_s) + "\n"
    emit(table, args.out)


def report(rows, latency, dtype, args):
    lines = [
        header(
            np.dtype(dtype).name,
            f"python benchmarks/observer_throughput.py --B {args.B} --T {args.T} --kinds "
            f"{args.kinds} --fused-config {args.fused_config}{' --x64' if args.x64 else ''}",
        ),
        "",
        "| observer | T | B lanes | numpy lane-steps/s | scan lane-steps/s (compile s) | fused lane-steps/s (compile s) | fused / scan | scan / numpy | fused / numpy | numpy vs scan | fused vs scan |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    numpy_rate = {}
    for r in rows:
        if "numpy_run" in r:  # keeps the rate at the largest size numpy ran
            numpy_rate[r["kind"], r["T"]] = r["T"] * r["B"] / r["numpy_run"]
    for r in rows:
        work = r["T"] * r["B"]
        scan = work / r["scan_run"]
        fused = work / r["fused_run"] if "fused_run" in r else None
        base = work / r["numpy_run"] if "numpy_run" in r else numpy_rate.get((r["kind"], r["T"]))
        star = "" if "numpy_run" in r else "*"
        cells = [
            r["kind"], str(r["T"]), f"{r['B']:.0e}", f"{base:.2e}{star}" if base else "-",
            f"{scan:.2e} ({r['scan_compile']:.1f})",
            f"{fused:.2e} ({r['fused_compile']:.1f})" if fused else "-",
            f"{fused / scan:.1f}x" if fused else "-",
            f"{scan / base:.0f}x" if base else "-",
            f"{fused / base:.0f}x" if fused and base else "-",
            r.get("numpy_equal", "-"), r.get("fused_equal", "-"),
        ]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "\\* numpy not run at this size: its rate at the largest size it ran (lanes beyond the "
        "caches make it slower, not faster, as B grows).",
        "",
        f"One jitted SOSML step, one 7-joint robot, on the CPU, called from Python: "
        f"{1e6 * latency:.1f} us ({np.dtype(dtype).name}).",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
