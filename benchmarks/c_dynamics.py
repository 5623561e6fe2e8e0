"""One 7-joint observer step from measured (q, qd, tau) on arm7, the dynamics in C
(``momobs_mujoco.h``) against the JAX terms it replaces, in one run (issue 30's targets:
<= 10 us in C, <= 25 us through ``OnlineObserver.step`` from Python).

Paths, float64, SOSML with per-joint thresholds, timed in turn round after round (best of
--repeat), the samples made before the clock starts:

- C, in C: ``momobs_rollout_mujoco_d`` over T samples in one ctypes call, divided by T (the
  terms and the checked step: what a C/C++ 1 kHz loop pays per step); and the terms alone
  (``momobs_terms_rollout``);
- ``OnlineObserver(..., robot=arm7, backend="c").step(q, qd, tau)`` per sample from Python
  (the terms in C, one ctypes call);
- the baseline: the same ``step`` with the robot's terms under ``jax.jit`` per sample, then
  the C step (``OnlineObserver`` before the terms moved to C).

    python benchmarks/c_dynamics.py [--T 20000] [--calls 5000] [--repeat 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import ctypes
import sys

import numpy as np
from _common import emit, header, rounds

import momobs_jax as mo
from momobs_jax.export import OnlineObserver, load_deployment
from momobs_jax.export import runtime as rt
from momobs_jax.export.online import c_config

GAINS = mo.SOSMLGains(*(np.full(7, v) for v in (80.0, 17.9, 1600.0, 80.0)))


def trajectory(robot, T, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] * robot.dt
    w, a = rng.uniform(1.0, 3.0, 7), rng.uniform(0.2, 0.6, 7)
    q = robot.mj_model.key_qpos[0] + a * np.sin(w * t)
    return q, a * w * np.cos(w * t), rng.normal(0.0, 2.0, (T, 7))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=int, default=20000)
    ap.add_argument("--calls", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    robot = mo.load_robot("arm7")
    q, qd, tau = (np.ascontiguousarray(x) for x in trajectory(robot, args.T))
    lib = rt.load_mujoco_runtime().lib
    dyn = (ctypes.c_double * -(-lib.momobs_sizeof_dynamics() // 8))()
    assert lib.momobs_dynamics_init(ctypes.addressof(dyn), robot.mj_model._address) == 0
    dep = load_deployment(GAINS, dt=robot.dt, thresholds=3.0)
    cfg = c_config(dep, "float64", rt.load_mujoco_runtime())
    out = np.empty_like(q)
    terms = [np.empty_like(q) for _ in range(3)]
    ptr = lambda a: a.ctypes.data  # noqa: E731

    def c_in_c():
        assert lib.momobs_rollout_mujoco_d(ctypes.addressof(cfg), ctypes.addressof(dyn),
                                           args.T, ptr(q), ptr(qd), ptr(tau), ptr(out)) == 0  # fmt: skip

    def terms_in_c():
        assert lib.momobs_terms_rollout(ctypes.addressof(dyn), args.T, ptr(q), ptr(qd),
                                        ptr(tau), *map(ptr, terms)) == 0  # fmt: skip

    c_obs = OnlineObserver(GAINS, dt=robot.dt, robot=robot, backend="c", thresholds=3.0)
    jax_obs = OnlineObserver(GAINS, dt=robot.dt, robot=robot, backend="c", thresholds=3.0)
    jax_obs._mujoco = False  # the path before: the JAX terms, then the C step
    rows = [(q[k], qd[k], tau[k]) for k in range(args.calls)]
    jax_obs.step(*rows[0])  # compile

    def per_call(obs):
        def run():
            obs.reset()
            for r in rows:
                obs.step(*r)

        return run

    fns = {"C, in C (terms + checked step)": (c_in_c, args.T),
           "C, in C (the terms alone)": (terms_in_c, args.T),
           "OnlineObserver.step, terms in C": (per_call(c_obs), args.calls),
           "OnlineObserver.step, JAX terms (before)": (per_call(jax_obs), args.calls)}  # fmt: skip
    times = rounds({k: fn for k, (fn, _) in fns.items()}, args.repeat)
    best = {k: times[k] / count for k, (_, count) in fns.items()}
    base = best["OnlineObserver.step, JAX terms (before)"]
    cmd = "python benchmarks/c_dynamics.py " + " ".join(sys.argv[1:])
    lines = [header("float64", cmd.strip()), "",
             "| path (arm7, 7 joints, SOSML) | us per step | x the JAX-terms step |",
             "|---|---|---|"]  # fmt: skip
    for name, t in best.items():
        lines.append(f"| {name} | {1e6 * t:.2f} | {base / t:.1f} |")
    emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
