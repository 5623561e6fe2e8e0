"""The fused kernel's program shape (gain sets per program x warps) at a tuning step's sizes.

A tuning step runs few lanes (starts x seeds) over a long sequential loop: latency, not
throughput, bounds it, and 128 gain sets per program leave most of the GPU's cores idle.
Times ``fused_call`` (SOSML, 7 joints, float32, with and without the 4 forward-sensitivity
directions ``jax.grad`` of the tuner's ``stats_loss`` runs) at each shape against 128 x 4,
checks the results are the same bit for bit, and marks ``kernel_shape``'s choice. GPU, or
``--interpret`` on the CPU (tiny sizes: a correctness run, no timing worth reading).

    python benchmarks/kernel_shape.py --blocks 64x4,32x4,16x2,8x1 --out shape.md
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from _common import emit, header, kernel_shape_name, kernel_shape_spec, timed

import momobs_jax as mo
from momobs_jax.observers.kernel import fused_call, kernel_shape
from momobs_jax.observers.registry import SLIDING_MODE
from momobs_jax.observers.stats import FIELDS


def case(B, S, T, seed=0):
    rng = np.random.default_rng(seed)
    n = 7
    f32 = jnp.float32
    sig = lambda: jnp.asarray(rng.normal(size=(S, T, n)), f32)  # noqa: E731
    inputs = mo.ObserverInput(sig(), sig(), jnp.cumsum(sig(), axis=1) * 1e-3)
    truth = sig()
    w = jnp.asarray(rng.uniform(size=(S, T)) > 0.5, f32)
    S1 = jnp.asarray(rng.uniform(40, 120, (B, n)), f32)
    gains = mo.SOSMLGains(S1, 2.0 * jnp.sqrt(S1), jnp.full((B, n), 1600.0, f32),
                          jnp.full((B, n), 80.0, f32))  # fmt: skip
    return gains, inputs, truth, w


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="64x64x1600,8x64x1600,1024x64x1600",
                    help="BxSxT: gain sets x seeds x samples")  # fmt: skip
    ap.add_argument("--interpret", action="store_true")
    ap.add_argument(
        "--blocks",
        default="",
        help="also time these gain sets per program x warps, e.g. 64x4,16x1; a trailing p: "
        "the next rows loaded ahead, e.g. 8x1p",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if jax.default_backend() != "gpu" and not args.interpret:
        raise SystemExit("kernel_shape.py needs a GPU (or --interpret for a correctness run)")
    observer = SLIDING_MODE
    lines = [header("float32", f"python benchmarks/kernel_shape.py --sizes {args.sizes} "
                            f"--blocks {args.blocks}")]  # fmt: skip
    if args.blocks:
        lines += ["", "| B | S | T | directions | block x warps | ms | vs 128x4 | same results |",
                  "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for size in args.sizes.split(","):
            B, S, T = (int(x) for x in size.split("x"))
            gains, inputs, truth, w = case(B, S, T)
            thr = jnp.full((7,), 3.0, jnp.float32)
            for dirs in ((), (0, 1, 2, 3)):
                keep = FIELDS if not dirs else ("sse", "quiet_s", "quiet_ss")
                base = ref = None
                chosen = kernel_shape_name(kernel_shape(B, S, 7, directions=len(dirs)))
                for bw in ["128x4", *args.blocks.split(",")]:
                    blk, nw, pf = kernel_shape_spec(bw)

                    def call(g, inp, tr, wt, blk=blk, nw=nw, keep=keep, dirs=dirs, thr=thr,
                             prefetch=pf):  # fmt: skip
                        return fused_call(observer, g, inp, tr, wt, wt, wt, thr, 1e-3, keep=keep,
                                      eps=1e-3 if dirs else None, directions=dirs, block=blk,
                                      num_warps=nw, prefetch=prefetch,
                                      interpret=args.interpret)  # fmt: skip

                    fn = jax.jit(call)
                    _, t = timed(fn, gains, inputs, truth, w)
                    out = jax.tree.leaves(fn(gains, inputs, truth, w))
                    base = t if base is None else base
                    ref = out if ref is None else ref
                    err = max(float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(b)) + 1e-30))
                              for a, b in zip(out, ref, strict=True))  # fmt: skip
                    same = "bit-identical" if err == 0 else f"{err:.1e} (max diff / max)"
                    mark = " (kernel_shape)" if bw == chosen else ""
                    lines.append(f"| {B} | {S} | {T} | {len(dirs)} | {bw}{mark} | "
                                 f"{1e3 * t:.3f} | {base / t:.2f}x | "
                                 f"{same} |")  # fmt: skip
                    print(lines[-1], flush=True)
    emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
