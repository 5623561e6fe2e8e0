"""The fused kernel against the scan path on a GPU, explicit and implicit: each statistic
bit-identical, or its largest difference relative to its largest value.

    python benchmarks/kernel_check.py   (on a GPU: bash benchmarks/device.sh kernel_check)
"""

import jax
import jax.numpy as jnp
import numpy as np

import momobs_jax as mo

DT, T, N, B, S = 1e-3, 400, 7, 100, 3


def main():
    print("jax", jax.__version__, jax.devices())
    rng = np.random.default_rng(0)
    t = np.arange(T) * DT
    tau_e = np.where(t[:, None] > 0.1, 5.0 * (np.arange(N) + 1) / N, 0.0)
    tau, beta = rng.normal(size=(S, T, N)), rng.normal(size=(S, T, N))
    p = np.concatenate(
        [np.zeros((S, 1, N)), np.cumsum((tau + beta + tau_e)[:, :-1], axis=1) * DT], axis=1
    )
    f = jnp.float32
    inputs = mo.ObserverInput(*(jnp.asarray(x, f) for x in (tau, beta, p)))
    S1 = rng.uniform(20, 200, (B, N))
    S2, T2 = rng.uniform(100, 2000, (B, N)), rng.uniform(10, 90, (B, N))
    g = mo.SOSMLGains(*(jnp.asarray(x, f) for x in (S1, 1.8 * np.sqrt(S1), S2, T2)))
    truth = jnp.broadcast_to(jnp.asarray(tau_e, f), (S, T, N))
    track, quiet, onset = (jnp.asarray(m, f) for m in (t > 0.3, t < 0.1, (t >= 0.1) & (t < 0.2)))
    for form in ("explicit", "implicit"):
        kw = dict(onset=onset, threshold=3.0, discretization=form)
        a = mo.observe_stats(g, inputs, truth, track, quiet, DT, fused=True, **kw)
        b = mo.observe_stats(g, inputs, truth, track, quiet, DT, fused=False, **kw)
        for name, x, y in zip(a._fields, a, b, strict=True):
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            if np.array_equal(x, y):
                print(f"{form} {name}: bit-identical")
            else:
                rel = np.abs(x - y).max() / max(np.abs(y).max(), 1e-300)
                print(f"{form} {name}: differs, max |diff| / max |ref| = {rel:.1e}")


if __name__ == "__main__":
    main()
