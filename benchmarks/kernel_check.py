"""The fused kernel against the scan path on a GPU, explicit and implicit: each statistic
bit-identical, or its largest difference relative to its largest value.

    python benchmarks/kernel_check.py   (on a GPU: bash benchmarks/device.sh kernel_check)
"""

import jax
import jax.numpy as jnp
import numpy as np
from observer_throughput import DT, gain_arrays, problem, to_gains

import momobs_jax as mo


def main():
    print("jax", jax.__version__, jax.devices())
    tau, beta, p, tau_e, track, quiet, onset = (jnp.asarray(x, jnp.float32) for x in problem(400))
    inputs = mo.ObserverInput(tau, beta, p)
    g = to_gains("SOSML", gain_arrays("SOSML", 100), jnp.float32)
    for form in ("explicit", "implicit"):
        kw = dict(onset=onset, threshold=3.0, discretization=form)
        a = mo.observe_stats(g, inputs, tau_e, track, quiet, DT, fused=True, **kw)
        b = mo.observe_stats(g, inputs, tau_e, track, quiet, DT, fused=False, **kw)
        for name, x, y in zip(a._fields, a, b, strict=True):
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            if np.array_equal(x, y):
                print(f"{form} {name}: bit-identical")
            else:
                rel = np.abs(x - y).max() / max(np.abs(y).max(), 1e-300)
                print(f"{form} {name}: differs, max |diff| / max |ref| = {rel:.1e}")


if __name__ == "__main__":
    main()
