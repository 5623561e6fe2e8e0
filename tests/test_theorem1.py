"""Theorem 1 (the Appendix) against hand-derived cases, and the paper's own gains."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momobs_jax as mo


@pytest.fixture(autouse=True)
def float64(x64):
    yield


def test_hand_derived_case_delta_zero():
    """k1 = 2, k2 = 1, k3 = 4, delta = 0, by hand: p1 = 2 (1 - 0) + (1/2)(8 + 2) = 7,
    p2 = 1 * 2^2 = 4, so p1 - p2 = 3 = (k1/2)(k3 - k1^2/4); bound (4) = 2 (4 * 2 + 2.5 * 7) / 6
    - 1/2 = 8; bound (6) = k2^2 = 1; bound (7) = -2 k1^2 k2 / k2 = -8; bound (3) = 0."""
    m = mo.theorem1(mo.SOSMLGains(S1=4.0, T1=2.0, S2=10.0, T2=1.0), (0, 0, 0, 0))
    expected = dict(
        ineq1=2.0, ineq2=1.0, ineq3=4.0, ineq4=2.0, ineq5=1.0, ineq6=9.0, ineq7=12.0,
        half_k1_minus_d1=1.0, p1_minus_p2=3.0, p3=1.0,
    )  # fmt: skip
    for name, value in expected.items():
        assert float(getattr(m, name)) == pytest.approx(value, rel=1e-12), name
    assert bool(m.ok)
    m = mo.theorem1(mo.SOSMLGains(S1=4.0, T1=2.0, S2=7.0, T2=1.0), (0, 0, 0, 0))
    assert float(m.ineq4) == pytest.approx(-1.0) and not bool(m.ok)


def test_hand_derived_case_with_delta():
    """k1 = 10, k2 = 5, k3 = 30, delta = (1, 4, 0.5, 2), by hand:
    (1) 10 - 2 max(1, 2) = 6; (2) 5 - (3/16 + sqrt(16.5625)/4) = 3.79508...;
    (3) 30 - 10 (10 + 1/8 + 4) / (2 * 4) = 12.34375; (5) = p3 = 5 - 1 = 4;
    p1 = 10 (25 - 4) + (2.5 - 1)(60 + 50) = 375, p2 = 5 * 10.5^2 = 551.25: p1 - p2 < 0."""
    m = mo.theorem1(mo.SOSMLGains(S1=30.0, T1=10.0, S2=500.0, T2=5.0), (1.0, 4.0, 0.5, 2.0))
    assert float(m.ineq1) == pytest.approx(6.0)
    assert float(m.ineq2) == pytest.approx(5 - (3 / 16 + np.sqrt(16.5625) / 4))
    assert float(m.ineq3) == pytest.approx(12.34375)
    assert float(m.ineq5) == pytest.approx(4.0) and float(m.p3) == pytest.approx(4.0)
    assert float(m.half_k1_minus_d1) == pytest.approx(4.0)
    assert float(m.p1_minus_p2) == pytest.approx(375 - 551.25)
    assert not bool(m.ok)


@pytest.mark.parametrize("seed", range(5))
def test_delta_zero_needs_S1_above_T1_squared_over_4(seed):
    """With delta = 0, p1 - p2 = (T1/2)(S1 - T1^2/4) and (6) reads S2 > T2^2, so with the
    other gains large, ok flips exactly at S1 = T1^2 / 4."""
    rng = np.random.default_rng(seed)
    T1, T2 = rng.uniform(1, 30), rng.uniform(1, 100)
    S1 = np.array([0.99, 1.01]) * T1**2 / 4
    S2 = 2 * mo.bound_S2(T1, T2, S1[1], (0, 0, 0, 0))  # ample for the feasible S1
    m = mo.theorem1(mo.SOSMLGains(S1, T1, S2, T2), (0, 0, 0, 0))
    np.testing.assert_allclose(m.p1_minus_p2, T1 / 2 * (S1 - T1**2 / 4), rtol=1e-9)
    assert list(np.asarray(m.p1_minus_p2 > 0)) == [False, True]
    assert list(np.asarray(m.ok)) == [False, True]
    assert float(mo.bound_S2(T1, T2, S1[1], (0, 0, 0, 0))) >= T2**2  # (6): S2 > T2^2


def test_the_paper_gains_satisfy_the_printed_conditions_for_no_L():
    """Reported in the docs: for delta = (0, L, 0, 0), L in [0, 200], neither of the paper's
    SOSML sets nor its SOSM sets satisfies the printed conditions. SOSML sets fail (6)
    (S2 = T2^2/4 < T2^2: critical damping) and set 1 also p1 - p2 > 0 (T1 > 2 sqrt S1);
    the SOSM sets (T = 2.5 sqrt S) fail p1 - p2 > 0 for every L."""
    L = jnp.linspace(0.0, 200.0, 401)
    delta = (0.0, L, 0.0, 0.0)
    s1, s2 = (mo.theorem1(mo.PAPER_GAINS[s]["SOSML"], delta) for s in (1, 2))
    assert not np.any(s1.ok) and not np.any(s2.ok)
    assert np.all(s1.ineq6 < 0) and np.all(s2.ineq6 < 0)
    assert np.all(s1.p1_minus_p2 < 0)
    assert float(s2.p1_minus_p2[0]) > 0  # set 2 is inside the p1 > p2 region only for L < 0.1
    assert float(mo.theorem1(mo.PAPER_GAINS[2]["SOSML"], (0, 0.11, 0, 0)).p1_minus_p2) < 0
    for s in (1, 2):
        m = mo.theorem1(mo.PAPER_GAINS[s]["SOSM"], delta)
        assert not np.any(m.ok) and np.all(m.p1_minus_p2 < 0)


def test_sosm_limit_is_the_sosml_with_vanishing_linear_gains():
    """SOSM margins are the limits k2, k4 -> 0 of the SOSML expressions (delta3 = delta4 = 0)."""
    d = (0.3, 5.0, 0.0, 0.0)
    sosm = mo.theorem1(mo.SOSMGains(S=60.0, T=12.0), d)
    tiny = 1e-7
    near = mo.theorem1(mo.SOSMLGains(S1=60.0, T1=12.0, S2=tiny, T2=tiny), d)
    for name in ("ineq1", "ineq3", "ineq7", "half_k1_minus_d1", "p1_minus_p2", "ineq2", "ineq5"):
        assert float(getattr(sosm, name)) == pytest.approx(float(getattr(near, name)), abs=1e-4)
    assert bool(sosm.ok)
    assert not bool(mo.theorem1(mo.SOSMGains(S=60.0, T=12.0), (0.3, 5.0, 0.0, 1.0)).ok)


def test_vectorised_jittable_differentiable():
    rng = np.random.default_rng(0)
    g = mo.SOSMLGains(*(jnp.asarray(rng.uniform(1, 100, (50, 7))) for _ in range(4)))
    d = (0.1, 3.0, 0.2, 1.0)
    out = jax.jit(jax.vmap(mo.theorem1, in_axes=(0, None)))(g, d)
    assert out.ok.shape == (50, 7) and out.ok.dtype == jnp.bool_
    row = mo.theorem1(jax.tree.map(lambda x: x[3], g), d)
    np.testing.assert_allclose(out.ineq4[3], row.ineq4, rtol=1e-12)
    grad = jax.grad(lambda s1: mo.theorem1(g._replace(S1=s1), d).ineq4.sum())(g.S1)
    assert np.all(np.isfinite(grad))


@pytest.mark.parametrize("sosm", [False, True])
def test_min_feasible_gains_satisfy_theorem1(sosm):
    rng = np.random.default_rng(1)
    for _ in range(200):
        d = rng.uniform(0, 5, 4) * (rng.uniform(size=4) > 0.3)
        d[1] = rng.uniform(0, 200)
        if sosm:
            d[2:] = 0
        g = mo.min_feasible_gains(tuple(d), safety=1.05, sosm=sosm)
        assert bool(mo.theorem1(g, tuple(d)).ok), (d, g)


def test_design_heuristics():
    S2, T2 = mo.linear_gains_for_cutoff(25.0)
    assert float(T2) == pytest.approx(77.69, abs=0.01) and float(S2) == pytest.approx(
        float(T2) ** 2 / 4
    )
    # its -3 dB frequency is 25 rad/s: |a^2 / (a + j w)^2| = 1/sqrt 2 at w = 25
    a = float(T2) / 2
    assert a**2 / (a**2 + 25.0**2) == pytest.approx(1 / np.sqrt(2))
    g = mo.paper_heuristic(80.0)
    assert float(g.T) == pytest.approx(1.6 * np.sqrt(80))
    d = mo.delta_from_lipschitz(12.0, model_error_rate=3.0)
    assert float(d.d2) == 15.0
    with pytest.raises(ValueError, match="L must be >= 0"):
        mo.delta_from_lipschitz(-1.0)
