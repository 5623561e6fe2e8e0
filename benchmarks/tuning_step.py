"""One gain-tuning step on arm7: loss + gradient over a batch of scenarios x seeds.

The step is ``momobs_jax.tuning.optimize.make_step``'s (smoothed SOSML rollouts of every run in the
batch, the loss, its gradient by reverse-mode autodiff through the scan, an Adam update),
vmapped over ``--starts`` starting gain sets. Baseline in the same run: the same gradient
by central finite differences (2 x 28 parameters + 1 loss evaluations, vmapped), the way
one tunes without autodiff. Compile and run are timed separately (block_until_ready).

    python benchmarks/tuning_step.py --seeds 8 --starts 4

Prints a markdown table (and writes it to --out if given).
"""

from __future__ import annotations

import argparse
import os
import time

# MJX on the CPU with jax 0.10 needs this flag (docs/environment.md); newer jaxlibs reject it, so an
# XLA_FLAGS already set (even empty, as benchmarks/device.sh does) is left alone
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
import jax.flatten_util  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from _common import emit, header, timed  # noqa: E402

import momobs_jax as mo  # noqa: E402
from momobs_jax.tuning.optimize import make_step  # noqa: E402
from momobs_jax.tuning.parametrize import from_gains  # noqa: E402
from momobs_jax.tuning.problems import arm7_problem  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--starts", type=int, default=4)
    ap.add_argument("--duration", type=float, default=1.6)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    t0 = time.perf_counter()
    prob = arm7_problem(duration=args.duration, seeds=args.seeds)
    jax.block_until_ready(prob.batch)
    t_problem = time.perf_counter() - t0
    n = prob.n
    delta = mo.Delta(*(jnp.broadcast_to(jnp.asarray(x, float), (n,)) for x in prob.delta))
    # the CLI's starts: the smallest gains Theorem 1 allows, times safety factors
    starts = [mo.min_feasible_gains(delta, s) for s in np.linspace(1.05, 2.0, args.starts)]
    params = jax.tree.map(lambda *xs: jnp.stack(xs), *[from_gains(g, delta, n) for g in starts])
    opt = optax.adam(1e-2)
    objective, update = make_step(prob.batch, prob.dt, delta, opt)
    state = opt.init(params)
    step_compile, step_run = timed(update, params, state)

    # baseline: central finite differences of the same objective, all evaluations vmapped
    flat, unravel = jax.flatten_util.ravel_pytree(jax.tree.map(lambda x: x[0], params))
    P, h = flat.size, 1e-3

    @jax.jit
    def fd(all_params):
        def one(p):
            ev = jax.vmap(lambda x: objective(unravel(x)))(
                p + jnp.concatenate([jnp.zeros((1, P)), h * jnp.eye(P), -h * jnp.eye(P)])
            )
            return ev[0], (ev[1 : P + 1] - ev[P + 1 :]) / (2 * h)

        return jax.vmap(one)(all_params)

    flats = jax.vmap(lambda p: jax.flatten_util.ravel_pytree(p)[0])(params)
    fd_compile, fd_run = timed(fd, flats)
    # the two gradients agree (same smoothed objective)
    g_ad = jax.vmap(lambda p: jax.flatten_util.ravel_pytree(jax.grad(objective)(p))[0])(params)
    g_fd = fd(flats)[1]
    agree = float(jnp.max(jnp.abs(g_ad - g_fd)) / jnp.max(jnp.abs(g_ad)))
    T = prob.batch.inputs.tau.shape[1]
    runs = args.starts * args.seeds
    lines = [
        header(
            "float32",
            f"python benchmarks/tuning_step.py --seeds {args.seeds} --starts {args.starts} "
            f"--duration {args.duration}",
        ),
        "",
        f"{prob.description}; {T} samples per run; SOSML, 28 parameters per start; batch "
        f"simulated once in {t_problem:.1f} s (not in the step).",
        "",
        "| method | compile s | run s per step | rollouts/s | vs finite differences |",
        "|---|---|---|---|---|",
        f"| autodiff step (loss + grad + Adam), {args.starts} starts x {args.seeds} runs | "
        f"{step_compile:.1f} | {step_run:.3f} | {runs / step_run:.3g} (+ backward) | "
        f"{fd_run / step_run:.1f}x faster |",
        f"| baseline: central finite differences ({2 * P + 1} evaluations per start) | "
        f"{fd_compile:.1f} | {fd_run:.3f} | {runs * (2 * P + 1) / fd_run:.3g} | 1x |",
        "",
        f"Autodiff and finite-difference gradients agree to {agree:.1e} (max diff / max).",
        "",
    ]
    table = "\n".join(lines)
    emit(table, args.out)


if __name__ == "__main__":
    main()
