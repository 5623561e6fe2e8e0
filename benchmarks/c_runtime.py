"""One 7-joint observer step: the C99 runtime against the Python step, in one run.

Paths, each timed here, float64, SOSML with per-joint thresholds unless --kind; the paths
are timed in turn, round after round (--repeat rounds, best of each), so that a load spike
on a shared machine hits them alike; the per-sample inputs are ``(n,)`` arrays made before
the clock starts:

- C, in C: ``momobs_rollout_d`` over T samples in one ctypes call, divided by T (what a
  C/C++ 1 kHz loop pays per step);
- the C path: ``OnlineObserver(..., backend="c").step_terms(tau, beta, p)`` per sample from
  Python, fresh output arrays each step (the goal: < 5 us per 7-joint step), and the same
  with a measured ``dt`` of its own;
- in place: the samples written into ``obs.inputs``, ``obs.step_inputs()`` (reused outputs);
- the bare C step through ctypes: the one-argument bound call alone (the floor of any
  Python path), and the two output copies ``step_terms`` makes (what returning reused
  buffers would save);
- numpy: ``OnlineObserver(..., backend="numpy").step_terms``;
- JAX: the library's step, jitted, called per sample from Python (the baseline "Python
  step": ``benchmarks/observer_throughput.py``'s latency).

    python benchmarks/c_runtime.py [--kind SOSML] [--T 100000] [--calls 20000] [--repeat 5]
                                   [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
from _common import emit, header, rounds

import momobs_jax as mo
from momobs_jax import _cbuild
from momobs_jax.export import OnlineObserver, c_rollout, load_deployment
from momobs_jax.export import runtime as rt
from momobs_jax.observers.gains import as_sosml

N, DT = 7, 1e-3
GAINS = {
    "FO": mo.FirstOrderGains(np.full(N, 25.0)),
    "SOSM": mo.SOSMGains(np.full(N, 80.0), np.full(N, 17.9)),
    "SOSML": mo.SOSMLGains(*(np.full(N, v) for v in (80.0, 17.9, 1600.0, 80.0))),
}


def inputs(T, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    tau_e = np.where(t[:, None] > 0.1, 5.0, 0.0) * np.ones(N)
    tau = np.sin(3 * t[:, None] + rng.uniform(0, 3, N))
    beta = 0.3 * np.cos(2 * t[:, None] + rng.uniform(0, 3, N))
    p = DT * np.concatenate([np.zeros((1, N)), np.cumsum(tau + beta + tau_e, 0)[:-1]])
    return tau, beta, p


GOAL = 5e-6  # s per 7-joint step through the C path (issue 15)
THRESHOLD = 3.0  # N m, every joint: the flags are computed (the estimate reaches 5 N m)


def samples(tau, beta, p, calls):
    """The samples as they reach a control loop: one ``(n,)`` array per signal each (made
    before the clock starts, so that slicing the recording is not charged to the step)."""
    return [(np.array(tau[k]), np.array(beta[k]), np.array(p[k])) for k in range(calls)]


def per_call(obs, rows):
    def run():
        obs.reset()
        for t, b, m in rows:
            obs.step_terms(t, b, m)

    return run


def per_call_dt(obs, rows, dts):
    def run():
        obs.reset()
        for (t, b, m), dt in zip(rows, dts, strict=True):
            obs.step_terms(t, b, m, dt=dt)

    return run


def in_place(obs, rows):
    b_tau, b_beta, b_p, _ = obs.inputs

    def run():
        obs.reset()
        for t, b, m in rows:
            b_tau[:] = t
            b_beta[:] = b
            b_p[:] = m
            obs.step_inputs()

    return run


def bare_call(obs, calls):
    # the call step_terms' fast path makes, alone (its arguments read as step_terms does)
    *_, call, ref = obs._fast

    def run():
        obs.reset()
        for _ in range(calls):
            call(ref)

    return run


def output_copies(obs, calls):
    out, flags = obs._fast[4], obs._fast[5]

    def run():
        for _ in range(calls):
            out.copy()
            flags.copy()

    return run


def jax_step(gains, tau, beta, p, calls):
    g = (
        mo.SOSMLGains(*(jnp.asarray(x) for x in as_sosml(gains)))
        if not isinstance(gains, mo.FirstOrderGains)
        else mo.FirstOrderGains(jnp.asarray(gains.K))
    )
    observer = mo.FIRST_ORDER if isinstance(gains, mo.FirstOrderGains) else mo.SLIDING_MODE
    rows = [mo.ObserverInput(*(jnp.asarray(a[k]) for a in (tau, beta, p))) for k in range(calls)]
    step = jax.jit(lambda s, x: observer.step(g, s, x, DT))

    def run():
        state = observer.init(g, rows[0])
        for x in rows:
            state, out = step(state, x)
        jax.block_until_ready(out)

    return run


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", default="SOSML", choices=sorted(GAINS))
    ap.add_argument("--T", type=int, default=100_000, help="samples of the in-C rollout")
    ap.add_argument("--calls", type=int, default=20_000, help="per-sample calls from Python")
    ap.add_argument("--repeat", type=int, default=5, help="rounds (best of them is kept)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)  # this process only: the float64 comparison
    gains = GAINS[args.kind]
    dep = load_deployment(gains, dt=DT, force=True, thresholds=THRESHOLD)
    runtime = rt.load_runtime()
    tau, beta, p = inputs(max(args.T, args.calls))
    rows = samples(tau, beta, p, args.calls)
    dts = (DT * (1 + 0.01 * np.random.default_rng(1).uniform(-1, 1, args.calls))).tolist()
    c_obs = OnlineObserver(dep, backend="c")
    np_obs = OnlineObserver(dep, backend="numpy")
    load = os.getloadavg()[0]
    best = rounds(
        {
            "in_c": lambda: c_rollout(
                dep, tau[: args.T], beta[: args.T], p[: args.T], runtime=runtime
            ),  # fmt: skip
            "c": per_call(c_obs, rows),
            "c_dt": per_call_dt(c_obs, rows, dts),
            "in_place": in_place(c_obs, rows),
            "bare": bare_call(c_obs, args.calls),
            "copies": output_copies(c_obs, args.calls),
            "numpy": per_call(np_obs, rows),
            "jax": jax_step(gains, tau, beta, p, args.calls),
        },
        args.repeat,
    )
    load = max(load, os.getloadavg()[0])
    t = {k: v / (args.T if k == "in_c" else args.calls) for k, v in best.items()}
    cmd = "python benchmarks/c_runtime.py " + " ".join(sys.argv[1:])
    lines = [
        header("float64", cmd.strip()),
        f"compiler: {_cbuild.compiler_id(rt.find_compiler() or 'cc').splitlines()[1]}; flags "
        f"{' '.join(rt.CFLAGS)}; 1-min load average {load:.2f} (highest seen, "
        f"{os.cpu_count()} cores); best of {args.repeat} interleaved rounds",
        "",
        f"| path ({args.kind} with thresholds, 7 joints, float64) | per step | of the 5 us "
        "goal | vs the jitted JAX step |",
        "|---|---|---|---|",
    ]
    for key, name in (
        ("c", "**the C path**: `OnlineObserver(backend='c').step_terms(tau, beta, p)`"),
        ("c_dt", "the C path with a dt of its own: `step_terms(tau, beta, p, dt=dt)`"),
        ("in_place", "in place: write `obs.inputs`, `obs.step_inputs()` (reused outputs)"),
        ("bare", "the bare C step through ctypes (the one-argument call alone)"),
        ("copies", "(inside the C path) its two output copies, `tau_ext` and `flags`"),
        ("in_c", "C, in C (`momobs_rollout_d` over T samples / T)"),
        ("numpy", "numpy: `OnlineObserver(backend='numpy').step_terms`"),
        ("jax", "JAX: jitted library step per call (baseline)"),
    ):
        lines.append(
            f"| {name} | {1e6 * t[key]:.3g} us | {t[key] / GOAL:.2f} | "
            f"{t['jax'] / t[key]:.3g}x faster |"
        )
    verdict = "met" if t["c"] < GOAL else "NOT met"
    lines.append(
        f"\nGoal < 5 us per 7-joint step through the C path: step_terms {1e6 * t['c']:.2f} us "
        f"= {t['c'] / GOAL:.2f} of the goal: {verdict} ({t['numpy'] / t['c']:.3g}x faster than "
        f"the numpy path, {t['c'] / t['bare']:.3g}x the bare C step through ctypes)."
    )
    emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
