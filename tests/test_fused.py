"""Observer statistics accumulated in the loop: the scan path against observe(), and the
Pallas kernel (interpret mode on the CPU) against the scan path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax._fused import observe_stats, stats_fused

DT = 1e-3


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(0)
    T, n, B = 600, 7, 256
    t = np.arange(T) * DT
    tau_e = np.stack([np.where(t > 0.1, 5.0 * (j + 1) / n, 0.0) for j in range(n)], axis=1)
    tau, beta = rng.normal(size=(T, n)), rng.normal(size=(T, n))
    p = np.concatenate([np.zeros((1, n)), np.cumsum((tau + beta + tau_e)[:-1], axis=0) * DT])
    inputs = mo.ObserverInput(*(jnp.asarray(x, jnp.float32) for x in (tau, beta, p)))
    S1 = rng.uniform(20, 200, (B, n))
    S2, T2 = rng.uniform(100, 2000, (B, n)), rng.uniform(10, 90, (B, n))
    gains = mo.SOSMLGains(*(jnp.asarray(x, jnp.float32) for x in (S1, 1.8 * np.sqrt(S1), S2, T2)))
    track = jnp.asarray(t > 0.3, jnp.float32)
    quiet = jnp.asarray(t < 0.1, jnp.float32)
    return gains, inputs, jnp.asarray(tau_e, jnp.float32), track, quiet


def test_scan_statistics_equal_those_of_observe(problem):
    gains, inputs, truth, track, quiet = problem
    stats = observe_stats(gains, inputs, truth, track, quiet, DT, fused=False)
    est = jax.vmap(lambda g: mo.observe(g, inputs, DT).tau_ext)(gains)  # (B, T, n)
    sse = jnp.sum((est - truth) ** 2 * track[:, None], axis=1)
    qs = jnp.sum(est * quiet[:, None], axis=1)
    np.testing.assert_allclose(stats.sse, sse, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats.quiet_s, qs, rtol=1e-5, atol=1e-6)
    assert stats.sse.shape == (256, 7)


def test_fused_kernel_equals_scan_bit_for_bit_in_interpret_mode(problem):
    gains, inputs, truth, track, quiet = problem
    ref = observe_stats(gains, inputs, truth, track, quiet, DT, fused=False)
    got = stats_fused(gains, inputs, truth, track, quiet, DT, block=64, interpret=True)
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_sosm_and_bad_inputs(problem):
    gains, inputs, truth, track, quiet = problem
    sosm = mo.SOSMGains(gains.S1, gains.T1)
    a = observe_stats(sosm, inputs, truth, track, quiet, DT, fused=False)
    b = observe_stats(
        mo.SOSMLGains(gains.S1, gains.T1, 0 * gains.S1, 0 * gains.T1),
        inputs,
        truth,
        track,
        quiet,
        DT,
        fused=False,
    )
    np.testing.assert_array_equal(a.sse, b.sse)
    with pytest.raises(TypeError, match="sliding-mode"):
        observe_stats(mo.FirstOrderGains(jnp.ones((4, 7))), inputs, truth, track, quiet, DT)
    with pytest.raises(ValueError, match="multiple of block"):
        stats_fused(
            jax.tree.map(lambda x: x[:100], gains), inputs, truth, track, quiet, DT, interpret=True
        )
    # on the CPU the automatic choice is the reference path
    auto = observe_stats(gains, inputs, truth, track, quiet, DT)
    np.testing.assert_array_equal(
        auto.sse, observe_stats(gains, inputs, truth, track, quiet, DT, fused=False).sse
    )
