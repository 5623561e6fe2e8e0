"""One 7-joint observer step: the C99 runtime against the Python step, in one run.

Paths, each timed here (best of 3 repeats, after a warm-up), float64, SOSML unless --kind:

- C, in C: ``momobs_rollout_d`` over T samples in one ctypes call, divided by T (what a
  C/C++ 1 kHz loop pays per step);
- C through ctypes: ``OnlineObserver(..., backend="c").step_terms`` per sample from Python
  (the goal: < 5 us per 7-joint step);
- numpy: ``OnlineObserver(..., backend="numpy").step_terms``;
- JAX: the library's step, jitted, called per sample from Python (the baseline "Python
  step": ``benchmarks/observer_throughput.py``'s latency).

    python benchmarks/c_runtime.py [--kind SOSML] [--T 100000] [--calls 20000] [--out FILE]
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import emit, header

import momobs_jax as mo
from momobs_jax.export import OnlineObserver, c_rollout, load_deployment
from momobs_jax.export import runtime as rt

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


def best(fn, repeat=3):
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def samples(tau, beta, p, calls):
    """The samples as they reach a control loop: one ``(n,)`` array per signal each (made
    before the clock starts, so that slicing the recording is not charged to the step)."""
    return [(np.array(tau[k]), np.array(beta[k]), np.array(p[k])) for k in range(calls)]


def per_call(obs, tau, beta, p, calls):
    rows = samples(tau, beta, p, calls)

    def run():
        obs.reset()
        for t, b, m in rows:
            obs.step_terms(t, b, m)

    return best(run) / calls


def in_place(obs, tau, beta, p, calls):
    b_tau, b_beta, b_p, _ = obs.inputs
    rows = samples(tau, beta, p, calls)

    def run():
        obs.reset()
        for t, b, m in rows:
            b_tau[:] = t
            b_beta[:] = b
            b_p[:] = m
            obs.step_inputs()

    return best(run) / calls


def bare_call(obs, calls):
    step, ref, dt = obs._c_bound_step, obs._bound_ref, DT

    def run():
        obs.reset()
        for _ in range(calls):
            step(ref, dt)

    return best(run) / calls


def jax_step(gains, tau, beta, p, calls):
    g = (
        mo.SOSMLGains(*(jnp.asarray(x) for x in mo.observers.gains.as_sosml(gains)))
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

    return best(run) / calls


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", default="SOSML", choices=sorted(GAINS))
    ap.add_argument("--T", type=int, default=100_000, help="samples of the in-C rollout")
    ap.add_argument("--calls", type=int, default=20_000, help="per-sample calls from Python")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)  # this process only: the float64 comparison
    gains = GAINS[args.kind]
    dep = load_deployment(gains, dt=DT, force=True)
    runtime = rt.load_runtime()
    tau, beta, p = inputs(max(args.T, args.calls))
    in_c = best(lambda: c_rollout(dep, tau[: args.T], beta[: args.T], p[: args.T],
                                  runtime=runtime)) / args.T  # fmt: skip
    c_obs = OnlineObserver(dep, backend="c")
    ctypes_step = per_call(c_obs, tau, beta, p, args.calls)
    inplace_step = in_place(c_obs, tau, beta, p, args.calls)
    bare = bare_call(c_obs, args.calls)
    numpy_step = per_call(OnlineObserver(dep, backend="numpy"), tau, beta, p, args.calls)
    jax_s = jax_step(gains, tau, beta, p, args.calls)
    cmd = "python benchmarks/c_runtime.py " + " ".join(sys.argv[1:])
    lines = [
        header("float64", cmd.strip()),
        f"compiler: {rt._compiler_id(rt.find_compiler() or 'cc').splitlines()[1]}; flags "
        f"{' '.join(rt.CFLAGS)}",
        "",
        f"| path ({args.kind}, 7 joints, float64) | per step | vs the jitted JAX step |",
        "|---|---|---|",
    ]
    for name, t in (
        ("C, in C (rollout of T samples / T)", in_c),
        ("C through ctypes: OnlineObserver(backend='c').step_terms", ctypes_step),
        ("C through ctypes, in place: write obs.inputs, obs.step_inputs()", inplace_step),
        ("C through ctypes, the bare call (the floor of any Python path)", bare),
        ("numpy: OnlineObserver(backend='numpy').step_terms", numpy_step),
        ("JAX: jitted library step per call (baseline)", jax_s),
    ):
        lines.append(f"| {name} | {1e6 * t:.3g} us | {jax_s / t:.3g}x faster |")
    goal = "met" if bare < 5e-6 else "NOT met"
    full = "met" if min(ctypes_step, inplace_step) < 5e-6 else "NOT met"
    lines.append(
        f"\nGoal < 5 us per 7-joint step: the observer part through the C path from Python (the "
        f"ctypes call and the C step) {1e6 * bare:.2f} us: {goal}; with numpy's input copies "
        f"(step_terms {1e6 * ctypes_step:.2f} us, in place {1e6 * inplace_step:.2f} us): {full}."
    )
    emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
