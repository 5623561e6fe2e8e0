"""The fused kernel against the scan path: each statistic bit-identical, or its largest
difference relative to its largest value. Both paths run the observers' own step functions
(momobs_jax.observers.first_order, sliding_mode, implicit), so explicit Euler is expected
bit-identical; the implicit step may differ by rounding where dt is a literal (the kernel).
Then, per case: a statistics subset (tracking only) on the kernel against its full call (bit
for bit), and the gradient of the smoothed observer's sums with respect to every gain by the
kernel's forward sensitivities against the scan's reverse-mode autodiff (relative to 1e-4).

    python benchmarks/kernel_check.py              (on a GPU: bash benchmarks/device.sh kernel_check)
    python benchmarks/kernel_check.py --interpret  (any machine: Pallas interpret mode, small)
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from observer_throughput import DT, gain_arrays, problem, to_gains

import momobs_jax as mo

CASES = (("FO", "explicit"), ("SOSM", "explicit"), ("SOSML", "explicit"), ("SOSML", "implicit"))


def main(argv=None):
    ap = argparse.ArgumentParser(
        description="The fused kernel against the scan path, statistic by statistic."
    )
    ap.add_argument("--T", type=int, default=400, help="samples (default 400)")
    ap.add_argument("--B", type=int, default=100, help="gain sets (default 100)")
    ap.add_argument(
        "--interpret",
        action="store_true",
        help="run the kernel in Pallas interpret mode (CPU smoke; use small --T/--B)",
    )
    args = ap.parse_args(argv)
    print("jax", jax.__version__, jax.devices())
    tau, beta, p, tau_e, track, quiet, onset = (
        jnp.asarray(x, jnp.float32) for x in problem(args.T)
    )
    inputs = mo.ObserverInput(tau, beta, p)
    block = 32 if args.interpret else 128
    identical = grads_ok = True
    for kind, form in CASES:
        g = to_gains(kind, gain_arrays(kind, args.B), jnp.float32)
        kw = dict(onset=onset, threshold=3.0, discretization=form)
        a = mo.observe_stats(g, inputs, tau_e, track, quiet, DT, fused=True, block=block,
                             interpret=args.interpret, **kw)  # fmt: skip
        b = mo.observe_stats(g, inputs, tau_e, track, quiet, DT, fused=False, **kw)
        for name, x, y in zip(a._fields, a, b, strict=True):
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            if np.array_equal(x, y):
                print(f"{kind} {form} {name}: bit-identical")
            else:
                identical &= form != "explicit"
                rel = np.abs(x - y).max() / max(np.abs(y).max(), 1e-300)
                print(f"{kind} {form} {name}: differs, max |diff| / max |ref| = {rel:.1e}")
        part = mo.observe_stats(g, inputs, tau_e, track, quiet, DT, fused=True, block=block,
                                interpret=args.interpret, statistics=("rmse",), **kw)  # fmt: skip
        same = np.array_equal(np.asarray(part.sse), np.asarray(a.sse))
        identical &= same and part.first is None
        print(f"{kind} {form} statistics=('rmse',): sse", "bit-identical" if same else "DIFFERS")

        def total(g, fused, derivative, kw=kw):
            st = mo.observe_stats(g, inputs, tau_e, track + 0.5, quiet, DT, fused=fused,
                                  block=block, interpret=args.interpret, smoothing=1e-3,
                                  derivative=derivative, **kw)  # fmt: skip
            return jnp.sum(st.sse) + jnp.sum(st.quiet_ss)

        got = jax.grad(total)(g, True, "forward")
        ref = jax.grad(total)(g, False, "autodiff")
        for name, x, y in zip(got._fields, got, ref, strict=True):
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            rel = np.abs(x - y).max() / max(np.abs(y).max(), 1e-300)
            grads_ok &= rel < 1e-4
            print(f"{kind} {form} d/d{name}: kernel forward vs scan reverse {rel:.1e}")
    print("explicit Euler bit-identical (and subsets):", "yes" if identical else "NO")
    print("kernel gradients within 1e-4 of autodiff:", "yes" if grads_ok else "NO")
    return 0 if identical and grads_ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
