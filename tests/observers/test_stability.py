"""Explicit Euler's stability of the observers (theory.stability) against simulation, and
its warnings: the first-order limit K dt < 2, the SOSML's linear map (Jury), the
sliding-mode terms' chattering; eager calls warn, traced ones do not."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import step_inputs

import momobs_jax as mo
from momobs_jax.theory.stability import DiscretizationWarning, discrete_stability, warn_unstable

DT = 1e-3
SET1 = mo.SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0)


# --- 5. explicit-Euler instability --------------------------------------------------------
def test_first_order_stability_limit_matches_simulation():
    """K dt < 2 is the FO's limit: K = 1990 converges to the 20 N step, K = 2010 diverges
    (the issue's K = 2001 returned 153 N); the warning fires for the second only."""
    inputs, _ = step_inputs()
    with warnings.catch_warnings():
        warnings.simplefilter("error", DiscretizationWarning)
        est = mo.observe(mo.FirstOrderGains(1990.0), inputs, DT).tau_ext
    assert abs(float(est[-1, 0]) - 20.0) < 0.1
    with pytest.warns(DiscretizationWarning, match=r"K\*dt < 2 \(K < 2000"):
        est = mo.observe(mo.FirstOrderGains(2010.0), inputs, DT).tau_ext
    assert not abs(float(est[-1, 0])) < 1e6  # diverged (or overflowed)
    s = discrete_stability(mo.FirstOrderGains(jnp.array([1990.0, 2001.0])), DT)
    np.testing.assert_allclose(s.radius, [0.99, 1.001], rtol=1e-9)
    assert s.ok.tolist() == [True, False]


def test_sosml_linear_stability_matches_jury_and_simulation():
    """400 random (dt T2, dt^2 S2): the spectral radius agrees with Jury's conditions
    (0 < b < a, b > 2a - 4) and with a direct simulation of the observer on a 20 N step:
    every radius < 0.98 converges and never diverges, every radius > 1.02 diverges."""
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0.01, 5, 400), rng.uniform(0.001, 3, 400)
    s = discrete_stability(mo.SOSMLGains(1.0, 1.0, b / DT**2, a / DT), DT)
    jury = (b < a) & (b > 2 * a - 4)
    clear = np.abs(s.radius - 1) > 1e-6
    np.testing.assert_array_equal(s.ok[clear], jury[clear])
    inputs, _ = step_inputs()
    gains = mo.SOSMLGains(jnp.ones(400), jnp.ones(400), jnp.asarray(b / DT**2), jnp.asarray(a / DT))
    axes = (mo.SOSMLGains(0, 0, 0, 0),)
    est = np.asarray(jax.jit(jax.vmap(lambda g: mo.observe(g, inputs, DT).tau_ext[:, 0],
                                      in_axes=axes))(gains))  # fmt: skip
    diverged = ~np.all(np.isfinite(est), axis=1) | (np.abs(est).max(axis=1) > 1e4)
    assert s.radius.min() < 0.98 and s.radius.max() > 1.02
    assert not diverged[s.radius < 0.98].any()
    assert diverged[s.radius > 1.02].all()
    # critically damped (set 1: S2 = T2^2/4): a double root 1 - dt T2 / 2, stable to T2 = 4/dt
    assert float(discrete_stability(SET1, DT).radius) == pytest.approx(1 - DT * 80 / 2)
    crit = discrete_stability(mo.SOSMLGains(1.0, 1.0, np.array([3990.0, 4010.0]) ** 2 / 4,
                                            np.array([3990.0, 4010.0])), DT)  # fmt: skip
    assert crit.ok.tolist() == [True, False]


def test_sliding_mode_terms_chatter_but_never_diverge():
    """The nonlinear part is bounded for any gains (the module's claim): S1 = 1e6 at
    1 kHz chatters by about 2 dt S1, finite; no warning (chattering is not instability)."""
    inputs, _ = step_inputs()
    for S1 in (1e5, 1e6):
        g = mo.SOSMLGains(S1, 1e3, 1600.0, 80.0)
        with warnings.catch_warnings():
            warnings.simplefilter("error", DiscretizationWarning)
            est = np.asarray(mo.observe(g, inputs, DT).tau_ext[-500:, 0])
        chatter = float(discrete_stability(g, DT).chatter)
        assert chatter == pytest.approx(DT * S1)
        assert np.all(np.isfinite(est)) and 0.5 * chatter < np.ptp(est) < 3 * chatter
    sosm = discrete_stability(mo.SOSMGains(1e9, 1e5), DT)
    assert bool(sosm.ok) and np.isnan(sosm.radius)


def test_unstable_gains_warn_in_observe_stats_and_not_on_tracers():
    inputs, tau_e = step_inputs(T=200)
    truth = jnp.asarray(tau_e, jnp.float32)[:, None]
    w = jnp.ones(200)
    with pytest.warns(DiscretizationWarning, match="FirstOrderGains"):
        mo.observe_stats(mo.FirstOrderGains(jnp.array([[25.0], [2500.0]])), inputs, truth, w, w,
                         DT, fused=False)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error", DiscretizationWarning)
        jax.jit(lambda k: warn_unstable(mo.FirstOrderGains(k), DT))(2500.0)  # tracer: silent
