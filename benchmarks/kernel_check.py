"""The fused kernel against the scan path: each statistic bit-identical, or its largest
difference relative to its largest value. Both paths run the observers' own step functions
(momobs_jax.observers.first_order, sliding_mode, implicit), so explicit Euler is expected
bit-identical; the implicit step may differ by rounding where dt is a literal (the kernel).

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
    identical = True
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
    print("explicit Euler bit-identical:", "yes" if identical else "NO")
    return 0 if identical else 1


if __name__ == "__main__":
    raise SystemExit(main())
