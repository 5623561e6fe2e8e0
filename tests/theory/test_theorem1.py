"""Theorem 1 (the Appendix) against exact rational arithmetic, unit invariance, hand-derived
cases, and the paper's own gains."""

from fractions import Fraction as F

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momobs_jax as mo


@pytest.fixture(autouse=True)
def float64(x64):
    yield


def _fsqrt(x: F) -> F:
    """Exact square root of a rational that is the square of one (the cases are built so)."""
    n, d = x.numerator, x.denominator
    rn, rd = int(round(n**0.5)), int(round(d**0.5))
    assert rn * rn == n and rd * rd == d, f"{x} is not a rational square"
    return F(rn, rd)


def exact_margins(k1, k2, k3, k4, d1, d2, d3, d4, form="consistent"):
    """The Appendix's inequalities typed from the paper's text, in exact rational arithmetic
    (no code shared with the library). ``form="consistent"`` reads delta3 in the first bracket
    of (4), as the units require; ``"printed"`` reads delta2 there, as printed."""
    k1, k2, k3, k4, d1, d2, d3, d4 = map(F, (k1, k2, k3, k4, d1, d2, d3, d4))
    h = F(1, 2)
    p1 = k1 * (F(1, 4) * k1**2 - d2) + (F(1, 4) * k1 - d1) * (2 * k3 + h * k1**2)
    p2 = h * k1 * (k1 + h * d1) ** 2
    p3 = k2 - 2 * d3
    mid = d3 if form == "consistent" else d2
    rhs = {
        "ineq1": 2 * max(d1, _fsqrt(d2)),
        "ineq2": F(3, 8) * d3 + F(1, 4) * _fsqrt(F(9, 4) * d3**2 + 8 * d4),
        "ineq3": k1 * (d1 * k1 + F(1, 8) * d1**2 + d2) / (2 * (h * k1 - d1)),
        "ineq4": k1
        * (
            p2 * (2 * k2**2 - F(3, 2) * mid * k2 - d4)
            + (F(5, 2) * k2**2 + F(3, 2) * d3 * k2 + d4) * p1
        )
        / (2 * (p1 - p2) * (h * k1 - d1))
        - h * k2**2,
        "ineq5": 2 * d3,
        "ineq6": k2 * (k2 * (k2 + 3 * d3) + h * d3**2 + d4) / p3,
        "ineq7": (k2 * d1 + h * k1 * d3) ** 2 / (2 * k2 * p3)
        + (d2 * k2 + F(3, 2) * d1 * k1 * k2 - 2 * k1**2 * k2 + h * d3 * k1**2) / p3,
    }
    lhs = {
        "ineq1": k1,
        "ineq2": k2,
        "ineq3": k3,
        "ineq4": k4,
        "ineq5": k2,
        "ineq6": k4,
        "ineq7": k3,
    }
    m = {name: lhs[name] - rhs[name] for name in rhs}
    m.update(half_k1_minus_d1=h * k1 - d1, p1_minus_p2=p1 - p2, p3=p3)
    return m


# Cases with every delta non-zero and p3 > 0, so that every term of every inequality carries
# weight; sqrt(d2) and sqrt(9/4 d3^2 + 8 d4) are rational (4 -> 2, 25 -> 5, 1/4 -> 1/2,
# 1/16 -> 1/4, 25/64 -> 5/8, 529/4 -> 23/2). B has d1 > sqrt(d2) (the other branch of (1));
# C, D, F fail one condition each. (7) cannot fail alone: it follows from (1) and (5).
EXACT_CASES = {
    "A_all_hold": ((10, 6, 120, 2000), (1, 4, 2, 2)),
    "B_d1_branch": ((16, 3, 1200, 1500), (3, 4, 1, F(1, 2))),
    "C_fails_4_only": ((10, 6, 120, 1300), (1, 4, 2, 2)),
    "D_fails_6_only": ((F(59, 2), 31, 2390, 28632), (F(1, 2), 9, 15, F(91, 32))),
    "E_small": ((F(7, 2), F(5, 4), F(35, 4), 400), (F(1, 4), F(1, 16), F(1, 4), F(1, 32))),
    "F_fails_p1_gt_p2_only": ((52, 35, 374, 10545), (3, 4, 1, F(1, 2))),
}


@pytest.mark.parametrize("form", ["consistent", "printed"])
@pytest.mark.parametrize("case", list(EXACT_CASES))
def test_margins_equal_exact_rational_arithmetic(case, form):
    """Every margin equals the exact value to 1e-12 (relative), so changing any single term
    of any inequality (a coefficient, delta2 for delta3, a sign) fails here."""
    (k1, k2, k3, k4), d = EXACT_CASES[case]
    ex = exact_margins(k1, k2, k3, k4, *d, form=form)
    g = mo.SOSMLGains(S1=float(k3), T1=float(k1), S2=float(k4), T2=float(k2))
    m = mo.theorem1(g, tuple(float(x) for x in d), form=form)
    for name, value in ex.items():
        assert float(getattr(m, name)) == pytest.approx(float(value), rel=1e-12, abs=1e-9), name
    assert bool(m.ok) == all(v > 0 for v in ex.values())


def test_exact_cases_cover_both_verdicts_and_both_forms_differ():
    """The cases are not vacuous: A, B, E hold, C fails (4) alone, D (6) alone, F p1 > p2
    alone, and the two forms of (4) differ in every case (delta2 != delta3)."""
    verdicts = {}
    for case, ((k1, k2, k3, k4), d) in EXACT_CASES.items():
        ex = exact_margins(k1, k2, k3, k4, *d)
        failing = sorted(n for n, v in ex.items() if v <= 0)
        verdicts[case] = failing
        assert ex["ineq4"] != exact_margins(k1, k2, k3, k4, *d, form="printed")["ineq4"]
    assert verdicts == {
        "A_all_hold": [], "B_d1_branch": [], "C_fails_4_only": ["ineq4"],
        "D_fails_6_only": ["ineq6"], "E_small": [], "F_fails_p1_gt_p2_only": ["p1_minus_p2"],
    }  # fmt: skip


def test_exact_sosm_limit():
    """The SOSM (k2 = k4 = 0, d3 = d4 = 0): (1), (3), (7)'s limit and the denominators from
    the exact expressions; (2), (4), (5), (6), p3 vanish."""
    k1, k3, d1, d2 = F(12), F(60), F(3, 10), F(4)
    h = F(1, 2)
    p1 = k1 * (F(1, 4) * k1**2 - d2) + (F(1, 4) * k1 - d1) * (2 * k3 + h * k1**2)
    p2 = h * k1 * (k1 + h * d1) ** 2
    m = mo.theorem1(mo.SOSMGains(S=60.0, T=12.0), (0.3, 4.0, 0.0, 0.0))
    expected = {
        "ineq1": k1 - 2 * max(d1, _fsqrt(d2)),
        "ineq3": k3 - k1 * (d1 * k1 + F(1, 8) * d1**2 + d2) / (2 * (h * k1 - d1)),
        "ineq7": k3 - (h * d1**2 + d2 + F(3, 2) * d1 * k1 - 2 * k1**2),
        "half_k1_minus_d1": h * k1 - d1,
        "p1_minus_p2": p1 - p2,
    }
    for name, value in expected.items():
        assert float(getattr(m, name)) == pytest.approx(float(value), rel=1e-12), name
    for name in ("ineq2", "ineq4", "ineq5", "ineq6", "p3"):
        assert float(getattr(m, name)) == 0.0, name
    assert bool(m.ok) == (p1 > p2)


def _random_cases(n, seed):
    """``n`` random (gains, delta) around the feasibility boundary: each delta zero with
    probability 0.3, else log-uniform; gains the smallest feasible ones times log-uniform
    factors in [1/3, 30], so that both verdicts are common."""
    rng = np.random.default_rng(seed)
    d = np.exp(rng.uniform(np.log(1e-2), np.log(1e2), (4, n))) * (rng.uniform(size=(4, n)) > 0.3)
    base = mo.min_feasible_gains(tuple(d), safety=1.01)
    f = np.exp(rng.uniform(np.log(1 / 3), np.log(30), (4, n)))
    g = mo.SOSMLGains(*(np.asarray(x) * fi for x, fi in zip(base, f, strict=True)))
    return g, d, rng


def _rescale(g, d, c, a):
    """Time counted in units of 1/c s (k1, k2, d1, d3 divided by c; k3, k4, d2, d4 by c^2),
    then p~ in units of 1/a (k1, d1 times sqrt a; k3, d2 times a)."""
    g = mo.SOSMLGains(S1=g.S1 / c**2 * a, T1=g.T1 / c * np.sqrt(a), S2=g.S2 / c**2, T2=g.T2 / c)
    d = (d[0] / c * np.sqrt(a), d[1] / c**2 * a, d[2] / c, d[3] / c**2)
    return g, d


def test_consistent_verdict_is_invariant_under_units_printed_is_not():
    """10^4 random cases: the default form's verdict is the same whatever the unit of time
    and of p~ (each margin is homogeneous); the printed form's verdict is not."""
    n = 10_000
    g, d, rng = _random_cases(n, 0)
    ok = np.asarray(mo.theorem1(g, tuple(d)).ok)
    assert 0.2 < ok.mean() < 0.8, ok.mean()  # both verdicts common: the test can fail
    flips_printed = {}
    for label, c, a in (
        ("time x0.1", 10.0, 1.0),
        ("time random", np.exp(rng.uniform(-4, 4, n)), 1.0),
        ("p~ random", 1.0, np.exp(rng.uniform(-4, 4, n))),
        ("both random", np.exp(rng.uniform(-4, 4, n)), np.exp(rng.uniform(-4, 4, n))),
    ):
        g2, d2 = _rescale(g, d, c, a)
        ok2 = np.asarray(mo.theorem1(g2, tuple(d2)).ok)
        assert np.array_equal(ok, ok2), (label, int((ok != ok2).sum()))
        pr = np.asarray(mo.theorem1(g, tuple(d), form="printed").ok)
        pr2 = np.asarray(mo.theorem1(g2, tuple(d2), form="printed").ok)
        flips_printed[label] = int((pr != pr2).sum())
    print("printed-form verdict flips of 10^4:", flips_printed)
    assert all(v > 0 for v in flips_printed.values()), flips_printed


def test_printed_and_consistent_agree_where_the_term_vanishes():
    """The two forms differ only by (d2 - d3) k2 in (4): equal where d2 = d3 or d = 0."""
    g, d, _ = _random_cases(500, 1)
    d_eq = (d[0], d[2], d[2], d[3])
    for dd in (d_eq, (0.0, 0.0, 0.0, 0.0)):
        a = mo.theorem1(g, dd)
        b = mo.theorem1(g, dd, form="printed")
        np.testing.assert_array_equal(np.asarray(a.ineq4), np.asarray(b.ineq4))


def test_inequality_7_follows_from_1_and_5():
    """(1) and (5) give d1 < k1/2, d2 < k1^2/4, d3 < k2/2, hence p3 times the right side of (7)
    is below (9/32 - 3/4) k1^2 k2 < 0: (7) never binds. Checked on 10^4 random cases."""
    g, d, _ = _random_cases(10_000, 2)
    m = mo.theorem1(g, tuple(d))
    holds_1_5 = np.asarray((m.ineq1 > 0) & (m.ineq5 > 0))
    assert holds_1_5.mean() > 0.5
    assert np.all(np.asarray(m.ineq7)[holds_1_5] > 0)


def test_bad_input_is_refused():
    g = mo.SOSMLGains(S1=80.0, T1=10.0, S2=7e4, T2=80.0)
    with pytest.raises(ValueError, match=r"delta\.d2 must be finite and >= 0"):
        mo.theorem1(g, (0.0, -1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"delta\.d4 must be finite"):
        mo.theorem1(g, (0.0, 1.0, 0.0, np.nan))
    with pytest.raises(ValueError, match=r"gains\.S1 must be finite and > 0"):
        mo.theorem1(g._replace(S1=np.nan), (0, 0, 0, 0))
    with pytest.raises(ValueError, match=r"gains\.T2 must be finite and > 0"):
        mo.theorem1(g._replace(T2=0.0), (0, 0, 0, 0))
    with pytest.raises(ValueError, match=r"gains\.T must be finite and > 0"):
        mo.theorem1(mo.SOSMGains(S=10.0, T=-1.0), (0, 0, 0, 0))
    with pytest.raises(ValueError, match="form must be one of"):
        mo.theorem1(g, (0, 0, 0, 0), form="paper")
    with pytest.raises(ValueError, match="4 bounds"):
        mo.theorem1(g, (0, 0, 0))
    with pytest.raises(ValueError, match=r"delta\.d2"):
        mo.bound_S2(10.0, 80.0, 80.0, (0, -2, 0, 0))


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


def test_min_feasible_gains_reports_explicit_euler_instability():
    """Theorem 1's S2 bound grows like T2^2: with T2 >= 30 at delta2 = 10 the smallest feasible
    S2 exceeds T2 / dt at 1 kHz, where explicit Euler's linear part diverges (its error map
    [[1 - dt T2, dt], [-dt S2, 1]] has determinant 1 - dt T2 + dt^2 S2 > 1)."""
    import warnings

    from momobs_jax.theory.stability import DiscretizationWarning

    g = mo.min_feasible_gains((0, 10.0, 0, 0), 1.05, floor=30.0)
    det = 1 - 1e-3 * float(g.T2) + 1e-6 * float(g.S2)
    assert det > 1
    with pytest.warns(DiscretizationWarning, match="unstable"):
        mo.min_feasible_gains((0, 10.0, 0, 0), 1.05, floor=30.0, dt=1e-3)
    small = mo.min_feasible_gains((0, 10.0, 0, 0), 1.05)
    assert 1 - 1e-3 * float(small.T2) + 1e-6 * float(small.S2) < 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mo.min_feasible_gains((0, 10.0, 0, 0), 1.05, dt=1e-3)
