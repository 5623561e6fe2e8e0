"""One gain-tuning step on arm7: loss + gradient over a batch of scenarios x seeds, three ways.

The step is ``momobs_jax.tuning.optimize.make_step``'s (smoothed SOSML rollouts of every run
in the batch, the loss, its gradient, an Adam update) over ``--starts`` starting gain sets,
with the gradient by

- (a) reverse: reverse-mode autodiff through the scan (``gradient="reverse"``, the default,
  vmapped over starts; the tape holds the whole trajectory);
- (c) forward: ``gradient="forward"``: every start at once through
  ``tuning.loss.stats_loss``, i.e. ``observe_stats``' forward sensitivities (one tangent
  state per gain field carried in the loop: the Pallas kernel's registers on a GPU, the
  scan's carry on the CPU);

against the baselines (b) central finite differences of the same objective (2 x 28
parameters + 1 evaluations per start, vmapped), the way one tunes without autodiff: (b1)
through the rollout loss (what the toolkit had), and (b2) through ``stats_loss`` (the
fastest forward evaluation: the kernel on a GPU). All in the same run; compile and run
timed apart (block_until_ready, best of 3). ``--starts`` may list several counts (the
scaling); the reverse step and (b1) stop at ``--reverse-max-starts`` (their memory grows
with T x starts x seeds).

    python benchmarks/tuning_step.py --seeds 8 --starts 4,16

Prints a markdown table (and writes it to --out if given).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

# MJX on the CPU with jax 0.10 needs this flag (docs/environment.md); newer jaxlibs reject it, so an
# XLA_FLAGS already set (even empty, as benchmarks/device.sh does) is left alone
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
import jax.flatten_util  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from _common import emit, header, kernel_shape_spec, timed  # noqa: E402

import momobs_jax as mo  # noqa: E402
from momobs_jax.observers import kernel  # noqa: E402
from momobs_jax.tuning.loss import DEFAULT_WEIGHTS, stats_loss  # noqa: E402
from momobs_jax.tuning.optimize import make_step  # noqa: E402
from momobs_jax.tuning.parametrize import from_gains, to_gains  # noqa: E402
from momobs_jax.tuning.problems import arm7_problem  # noqa: E402

H = 1e-3  # finite-difference step on the log-gain parameters


def starting_params(delta, n, count):
    """The CLI's starts: the smallest gains Theorem 1 allows, times safety factors."""
    starts = [mo.min_feasible_gains(delta, s) for s in np.linspace(1.05, 2.0, count)]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *[from_gains(g, delta, n) for g in starts])


def fd_gradients(evaluate, unravel, P):
    """Central differences of ``evaluate`` (stacked parameter vectors -> losses) for every
    start at once: ``(starts, P)`` flat parameters -> ``(losses, gradients)``."""

    @jax.jit
    def fd(flats):
        S = flats.shape[0]
        bumps = jnp.concatenate([jnp.zeros((1, P)), H * jnp.eye(P), -H * jnp.eye(P)])
        points = (flats[:, None, :] + bumps[None]).reshape(-1, P)  # (S (2P + 1), P)
        ev = evaluate(jax.vmap(unravel)(points)).reshape(S, 2 * P + 1)
        return ev[:, 0], (ev[:, 1 : P + 1] - ev[:, P + 1 :]) / (2 * H)

    return fd


@contextlib.contextmanager
def kernel_shape_forced(spec):
    """``observe_stats(block="auto")`` with ``kernel_shape`` replaced by one fixed shape
    (``_common.kernel_shape_spec``, e.g. ``"8x1p"``); ``"auto"``: kernel_shape's own
    choice (``make_step(..., block="auto")``)."""
    if spec == "auto":
        yield
        return
    saved = kernel.kernel_shape
    shape = kernel_shape_spec(spec)
    kernel.kernel_shape = lambda *a, **k: shape
    try:
        yield
    finally:
        kernel.kernel_shape = saved


def flat_grads(grads):
    return jax.vmap(lambda p: jax.flatten_util.ravel_pytree(p)[0])(grads)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--starts", default="4", help="comma-separated start counts")
    ap.add_argument("--reverse-max-starts", type=int, default=256)
    ap.add_argument("--duration", type=float, default=1.6)
    ap.add_argument("--shapes", default="auto",
                    help="the forward step's kernel shapes: auto (kernel_shape's choice, which "
                         "momobs tune runs) and/or BxW or BxWp (gain sets x warps per program, "
                         "p: next rows loaded ahead), e.g. auto,128x4,8x1")  # fmt: skip
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    shapes = args.shapes.split(",")
    t0 = time.perf_counter()
    prob = arm7_problem(duration=args.duration, seeds=args.seeds)
    jax.block_until_ready(prob.batch)
    t_problem = time.perf_counter() - t0
    n, dt, batch = prob.n, prob.dt, prob.batch
    delta = mo.Delta(*(jnp.broadcast_to(jnp.asarray(x, float), (n,)) for x in prob.delta))
    opt = optax.adam(1e-2)
    T = batch.inputs.tau.shape[1]
    R = batch.inputs.tau.shape[0]
    rows = []
    agree_lines = []
    for count in map(int, args.starts.split(",")):
        params = starting_params(delta, n, count)
        state = opt.init(params)
        flat, unravel = jax.flatten_util.ravel_pytree(jax.tree.map(lambda x: x[0], params))
        P = flat.size
        flats = flat_grads(params)
        runs = count * R
        res = {}
        for spec in shapes:
            with kernel_shape_forced(spec):
                objective, update_fwd = make_step(batch, dt, delta, opt, gradient="forward",
                                                  block="auto")  # fmt: skip
                res[f"forward {spec}"] = timed(update_fwd, params, state)
        many = lambda ps: stats_loss(  # noqa: E731
            jax.vmap(lambda p: to_gains(p, delta))(ps), batch, dt, DEFAULT_WEIGHTS, 1e-3
        )
        fd_stats = fd_gradients(many, unravel, P)
        res["fd_stats"] = timed(fd_stats, flats)
        # the gradient the forward step uses
        g_fwd = flat_grads(jax.grad(lambda ps, f=many: jnp.sum(f(ps)))(params))
        g_fd2 = fd_stats(flats)[1]
        scale = float(jnp.max(jnp.abs(g_fwd)))
        line = f"{count} starts: forward vs central differences (stats_loss) " + (
            f"{float(jnp.max(jnp.abs(g_fwd - g_fd2))) / scale:.1e}"
        )
        if count <= args.reverse_max_starts:
            _, update_rev = make_step(batch, dt, delta, opt)
            try:
                res["reverse"] = timed(update_rev, params, state)
                fd_loss = fd_gradients(jax.vmap(objective), unravel, P)
                res["fd_loss"] = timed(fd_loss, flats)
                g_rev = flat_grads(jax.vmap(jax.grad(objective))(params))
                line += (f", forward vs reverse {float(jnp.max(jnp.abs(g_fwd - g_rev))) / scale:.1e}"
                         f", reverse vs central differences (loss) "
                         f"{float(jnp.max(jnp.abs(g_rev - fd_loss(flats)[1]))) / scale:.1e}")  # fmt: skip
            except Exception as err:  # out of memory at large counts: report, go on
                line += f"; reverse failed: {type(err).__name__}: {str(err)[:200]}"
                print(line, file=sys.stderr, flush=True)
        agree_lines.append(line + " (max diff / max).")
        for key, label, evals in (
            ("reverse", "(a) reverse-mode autodiff step (loss + grad + Adam)", 1),
            *((f"forward {spec}", "(c) forward sensitivities step (loss + grad + Adam)"
               + ("" if spec == "auto" and len(shapes) == 1 else f", kernel {spec}"), 1)
              for spec in shapes),
            ("fd_loss", f"(b1) central differences, rollout loss ({2 * P + 1} evals/start)",
             2 * P + 1),
            ("fd_stats", f"(b2) central differences, stats_loss ({2 * P + 1} evals/start)",
             2 * P + 1),
        ):  # fmt: skip
            if key not in res:
                continue
            c, r = res[key]
            vs = lambda k, r=r, res=res: f"{res[k][1] / r:.2g}x" if k in res else "-"  # noqa: E731
            rows.append(f"| {count} | {label} | {c:.1f} | {r:.4f} | {runs * evals / r:.3g} | "
                        f"{vs('fd_loss')} | {vs('fd_stats')} | {vs('reverse')} |")  # fmt: skip
            print(rows[-1], flush=True)
    lines = [
        header(
            "float32",
            f"python benchmarks/tuning_step.py --seeds {args.seeds} --starts {args.starts} "
            f"--duration {args.duration} --reverse-max-starts {args.reverse_max_starts} "
            f"--shapes {args.shapes}",
        ),
        "",
        f"{prob.description}; {R} runs x {T} samples; SOSML, 28 parameters per start; batch "
        f"simulated once in {t_problem:.1f} s (not in the step). Speed-ups are the other "
        f"method's run time over this row's (> 1: this row is faster).",
        "",
        "| starts | method | compile s | run s per step | rollouts/s | vs (b1) | vs (b2) | "
        "vs (a) |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        *agree_lines,
        "",
    ]
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
