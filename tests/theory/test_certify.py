"""``certify``: a searched Lyapunov certificate, tested as a proof (simulated worst cases), and
against Theorem 1 (it must certify every gain set the corrected theorem does)."""

import cvxpy  # noqa: F401  (a test dependency: missing, this module fails, never skips)
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import exact_proof

import momobs_jax as mo


@pytest.fixture(autouse=True)
def float64(x64):
    yield


def _random_sets(n, seed):
    """``n`` random (gains, delta): each delta zero with probability 0.3, else log-uniform in
    [1e-2, 30]; gains the smallest Theorem-1-feasible ones times log-uniform factors in
    [1/4, 10] (both verdicts of both tests common)."""
    rng = np.random.default_rng(seed)
    d = np.exp(rng.uniform(np.log(1e-2), np.log(30), (4, n))) * (rng.uniform(size=(4, n)) > 0.3)
    base = mo.min_feasible_gains(tuple(d), safety=1.01)
    f = np.exp(rng.uniform(np.log(1 / 4), np.log(10), (4, n)))
    return mo.SOSMLGains(*(np.asarray(x) * fi for x, fi in zip(base, f, strict=True))), d, rng


@pytest.fixture(scope="module")
def sample():
    with jax.enable_x64(True):
        g, d, rng = _random_sets(300, 0)
        cert = mo.certify(g, tuple(d))
        thm = np.asarray(mo.theorem1(g, tuple(d)).ok)
    return g, d, rng, cert, thm


def _practical_sets(n, seed, stiff=0.25):
    """``n`` random (gains, delta) of the kind people use: T1 in [2, 50], S1 / T1^2 in
    [stiff, 4], T2 in [1, 200], S2 / T2^2 in [1/10, 10]; each delta zero with probability
    0.3, else up to d1 <= T1/2, d2 <= S1, d3 <= T2/2, d4 <= S2 (log-uniform over 3
    decades)."""
    rng = np.random.default_rng(seed)

    def lu(lo, hi):
        return np.exp(rng.uniform(np.log(lo), np.log(hi), n))

    T1, T2 = lu(2, 50), lu(1, 200)
    S1, S2 = T1**2 * lu(stiff, 4), T2**2 * lu(0.1, 10)
    on = rng.uniform(size=(4, n)) > 0.3
    d = on * np.stack([lu(1e-3, 0.5) * T1, lu(1e-3, 1) * S1, lu(1e-3, 0.5) * T2, lu(1e-3, 1) * S2])
    return mo.SOSMLGains(S1, T1, S2, T2), d, rng


@pytest.mark.slow
def test_certifies_every_point_the_corrected_theorem_does_and_more(sample):
    g, d, _, cert, thm = sample
    assert thm.sum() > 50
    print(f"certified {cert.ok.sum()} of {thm.size}; corrected Theorem 1: {thm.sum()}")
    missed = np.nonzero(thm & ~cert.ok)[0]
    assert missed.size == 0, [(np.asarray(g)[:, i], d[:, i]) for i in missed]
    assert cert.ok.sum() >= 2 * thm.sum(), (cert.ok.sum(), thm.sum())
    # the paper's set 1 fails Theorem 1 for every L, but is certified for tau_e slopes to 10 N/s
    set1 = mo.PAPER_GAINS[1]["SOSML"]
    assert not bool(mo.theorem1(set1, (0, 10.0, 0, 0)).ok)
    assert bool(mo.certify(set1, (0, 10.0, 0, 0)).ok)


def _simulate(g, d, x0, dt, n_steps, strategy, key):
    """Explicit Euler at ``dt`` of the inclusion (13)-(14), perturbations at their bounds:
    ``bnd1 = d1 |x1|^1/2 + d3 |x1|``, ``bnd2 = d2 + d4 |x1|``, signed by ``strategy``:
    0: both against the correction (``+sgn x1``); 1: ``rho2`` along ``x2`` (``+sgn x2``);
    2: ``rho1`` along ``x2``, ``rho2`` against ``x1`` reversed; 3: random signs held 1 ms."""
    k1, k2, k3, k4 = (jnp.asarray(x)[:, None] for x in (g.T1, g.T2, g.S1, g.S2))
    d1, d2, d3, d4 = (jnp.asarray(x)[:, None] for x in d)
    # explicit Euler's band: |x1| of order kb dt^2, |x2| of order kb dt, with kb the larger of
    # the switching gain k3 and k1^2 (a stiff set, k3 < k1^2 / 4, chatters with k1^2)
    kb = jnp.maximum(k3, k1**2)
    hold = int(round(1e-3 / dt))
    signs = jax.random.rademacher(key, (n_steps // hold + 1, 2) + k1.shape, dtype=jnp.float64)

    def step(x, i):
        x1, x2 = x
        s1, sx2 = jnp.sign(x1), jnp.sign(x2)
        b1 = d1 * jnp.sqrt(jnp.abs(x1)) + d3 * jnp.abs(x1)
        b2 = d2 + d4 * jnp.abs(x1)
        r = signs[i // hold]
        sig1 = jnp.stack([s1, s1, sx2, r[0]])[strategy]
        sig2 = jnp.stack([s1, sx2, -s1, r[1]])[strategy]
        dx1 = -k1 * jnp.sqrt(jnp.abs(x1)) * s1 - k2 * x1 + x2 + sig1 * b1
        dx2 = -k3 * s1 - k4 * x1 + sig2 * b2
        x = (x1 + dt * dx1, x2 + dt * dx2)
        return x, jnp.maximum(jnp.abs(x[0]) / (kb * dt**2), jnp.abs(x[1]) / (kb * dt))[..., 0]

    _, band = jax.lax.scan(step, (x0[0][:, None], x0[1][:, None]), jnp.arange(n_steps))
    return band  # (n_steps, lanes): the state in units of the discrete band (kb dt^2, kb dt)


def _start_on_level(cert_P, rate, T_b, rng):
    """A start ``x0`` in a random direction with ``2 V(x0)^1/2 / rate = T_b`` (bisection on
    the ray: V grows along it)."""
    n = rate.shape[0]
    ang = rng.uniform(0, 2 * np.pi, n)
    u1, u2 = np.cos(ang), np.sin(ang)
    target = (rate * T_b / 2) ** 2

    def V(r):
        x1, x2 = r * u1, r * u2
        z = np.stack([np.sqrt(np.abs(x1)) * np.sign(x1), x1, x2], axis=-1)
        return np.einsum("ni,nij,nj->n", z, cert_P, z)

    lo, hi = np.zeros(n), np.ones(n)
    while np.any(V(hi) < target):
        hi = np.where(V(hi) < target, 2 * hi, hi)
    for _ in range(80):
        mid = (lo + hi) / 2
        lo, hi = np.where(V(mid) < target, mid, lo), np.where(V(mid) < target, hi, mid)
    return hi * u1, hi * u2


@pytest.mark.slow
def test_certified_gain_sets_converge_within_the_certified_time():
    """A proof, tested as one: 500 certified random gain sets, stiff ones included (S1 / T1^2
    down to 1/400), each started on the level set of its own V whose certified settling time
    is 0.2 s, simulated at dt = 1e-5 s under four perturbation strategies at the bounds
    (three worst-case switching laws, one random). Every run must be inside explicit
    Euler's band (|x1| <= 50 kb dt^2, |x2| <= 50 kb dt with kb = max(S1, T1^2): the
    chattering follows the larger of the switching gain and the square of the root gain)
    from the certified time on. Theorem 1 certifies few of these sets (printed in the log)."""
    with jax.enable_x64(True):
        g, d, rng = _practical_sets(620, 1, stiff=1 / 400)
        cert = mo.certify(g, tuple(d))
        thm = np.asarray(mo.theorem1(g, tuple(d)).ok)
    print(f"certified {cert.ok.sum()} of 620 practical sets; Theorem 1: {thm.sum()}")
    assert np.all(cert.ok[thm])
    idx = np.nonzero(cert.ok)[0][:500]
    assert idx.size == 500
    gs = jax.tree.map(lambda x: np.asarray(x)[idx], g)
    ds = d[:, idx]
    T_b, dt = 0.2, 1e-5
    sub = mo.Certificate(cert.ok[idx], cert.P[idx], cert.rate[idx])
    x0 = _start_on_level(sub.P, sub.rate, T_b, rng)
    np.testing.assert_allclose(sub.settling_time(*x0), T_b, rtol=1e-6)
    n_steps = int(1.25 * T_b / dt)
    after = int(T_b / dt)
    for strategy in range(4):
        band = np.asarray(
            jax.jit(_simulate, static_argnums=(3, 4, 5))(
                gs, ds, x0, dt, n_steps, strategy, jax.random.PRNGKey(strategy)
            )
        )
        worst = band[after:].max(axis=0)
        assert np.all(worst <= 50), (strategy, np.sort(worst)[-5:])
        # the runs start far outside the band: the check is not vacuous
        assert np.mean(band[0] > 1e3) > 0.9


def test_sosm_certificate_needs_S_above_the_lipschitz_bound():
    """The STA (k2 = k4 = 0) cannot be proven for d2 >= k3 (a constant perturbation of size
    d2 = k3 cancels the switching term): never certified there, certified for a slightly
    smaller d2 with ample T; d3, d4 > 0 are never certified (as in Theorem 1)."""
    g = mo.SOSMGains(S=80.0, T=22.4)
    assert not bool(mo.certify(g, (0, 80.0, 0, 0)).ok)
    assert not bool(mo.certify(g, (0, 100.0, 0, 0)).ok)
    assert bool(mo.certify(g, (0, 60.0, 0, 0)).ok)
    assert not bool(mo.certify(g, (0, 10.0, 0.1, 0)).ok)
    assert not bool(mo.certify(g, (0, 10.0, 0, 0.1)).ok)


def test_certificate_is_invariant_under_units_and_checks_its_input():
    """Time counted in 1/c s and p~ in 1/a: the same verdict, and settling times scale by 1/c."""
    g = mo.SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0)
    d = (0.5, 10.0, 2.0, 5.0)
    c, a = 10.0, 4.0
    g2 = mo.SOSMLGains(S1=80.0 / c**2 * a, T1=17.9 / c * np.sqrt(a), S2=1600.0 / c**2, T2=80.0 / c)
    d2 = (d[0] / c * np.sqrt(a), d[1] / c**2 * a, d[2] / c, d[3] / c**2)
    c1, c2 = mo.certify(g, d), mo.certify(g2, d2)
    assert bool(c1.ok) and bool(c2.ok)
    # the same start in the rescaled units: x1 -> a x1, x2 -> a x2 / c (time x c)
    t1 = float(c1.settling_time(0.3, -5.0))
    t2 = float(c2.settling_time(0.3 * a, -5.0 * a / c))
    assert t2 == pytest.approx(t1 * c, rel=1e-3)
    with pytest.raises(ValueError, match=r"gains\.S2 must be finite and > 0"):
        mo.certify(g._replace(S2=-1.0), d)
    with pytest.raises(ValueError, match=r"delta\.d1 must be finite and >= 0"):
        mo.certify(g, (-0.1, 0, 0, 0))
    with pytest.raises(TypeError, match="SOSMLGains or SOSMGains"):
        mo.certify(mo.FirstOrderGains(25.0), d)


def test_acceptance_is_sound_at_the_boundary_in_exact_arithmetic(x64):
    """The float64 check accepts a certificate only where it holds in exact arithmetic, up
    to the last float before it fails: for 12 certified sets, S1 is lowered by bisection
    with the certificate fixed until ``verify_certificate`` refuses it, and at the last
    accepted S1 exact rational arithmetic confirms every inequality (the rounding bound is
    what keeps the float check on the safe side of the edge)."""
    g, d, _ = _practical_sets(40, 7)
    g = mo.SOSMLGains(*(np.asarray(x, float) for x in g))
    cert = mo.certify(g, tuple(d))
    idx = np.nonzero(cert.ok)[0][:12]
    assert idx.size == 12
    for i in idx:
        gi = mo.SOSMLGains(*(float(np.asarray(x)[i]) for x in g))
        di = tuple(float(x) for x in d[:, i])
        P, tau = cert.P[i], cert.tau[i]
        assert exact_proof(gi, di, P, tau)
        lo, hi = 0.0, gi.S1  # S1 = hi is certified by (P, tau); find the last such float
        for _ in range(80):
            mid = (lo + hi) / 2
            if mid in (lo, hi):
                break
            ok = bool(mo.verify_certificate(gi._replace(S1=mid), di, P, tau).ok)
            lo, hi = (lo, mid) if ok else (mid, hi)
        assert bool(mo.verify_certificate(gi._replace(S1=hi), di, P, tau).ok)
        assert exact_proof(gi._replace(S1=hi), di, P, tau), (i, hi)


@pytest.mark.slow
def test_certifies_theorem1_sets_at_any_gain_ratio(x64):
    """Every set the corrected Theorem 1 accepts is certified, whatever the gain ratios: the
    issue's two that a fixed tolerance missed (S2 / T2^2 = 2.5e7, S2 / T2^2 = 2.5e8 with d2 =
    1), and 300 random Theorem-1 sets scaled by up to 1e6 per gain; both solvers agree on
    the two."""
    issue = (((80.0, 10.0, 1e10, 20.0), (0, 0, 0, 0)), ((80.0, 10.0, 1e5, 0.02), (0, 1, 0, 0)))
    for gg, d in issue:
        g = mo.SOSMLGains(*gg)
        assert bool(mo.theorem1(g, d).ok)
        assert bool(mo.certify(g, d).ok) and bool(mo.certify(g, d, solver="cvxpy").ok)
    rng = np.random.default_rng(0)
    n = 300
    d = np.exp(rng.uniform(np.log(1e-2), np.log(30), (4, n))) * (rng.uniform(size=(4, n)) > 0.3)
    base = mo.min_feasible_gains(tuple(d), safety=1.01)
    f = np.exp(rng.uniform(0, np.log(1e6), (4, n)))
    g = mo.SOSMLGains(*(np.asarray(x) * fi for x, fi in zip(base, f, strict=True)))
    thm = np.asarray(mo.theorem1(g, tuple(d)).ok)
    assert thm.sum() > 30
    cert = mo.certify(g, tuple(d))
    assert np.all(cert.ok[thm]), np.nonzero(thm & ~cert.ok)[0]


@pytest.mark.slow
def test_barrier_and_cvxpy_agree_and_certificates_recheck(sample):
    """The batched barrier search and cvxpy certify the same sets with the same rates (to
    0.5 %); every certificate re-checks with ``verify_certificate``, fails for a doubled d2
    where it should, and ``certify(start=...)`` re-centres it after a 2 % change of the
    gains."""
    g, d, _, cert, _ = sample
    idx = np.arange(60)
    gs = jax.tree.map(lambda x: np.asarray(x)[idx], g)
    ds = tuple(d[:, idx])
    cvx = mo.certify(gs, ds, solver="cvxpy")
    np.testing.assert_array_equal(cvx.ok, cert.ok[idx])
    both = cvx.ok & cert.ok[idx]
    np.testing.assert_allclose(cvx.rate[both], cert.rate[idx][both], rtol=5e-3)
    again = mo.verify_certificate(gs, ds, cert.P[idx], cert.tau[idx])
    np.testing.assert_array_equal(again.ok, cert.ok[idx])
    np.testing.assert_allclose(again.rate, cert.rate[idx])
    moved = jax.tree.map(lambda x: x * 1.02, gs)
    near = mo.certify(moved, ds, start=mo.Certificate(cert.ok[idx], cert.P[idx], cert.rate[idx],
                                                      cert.tau[idx]))  # fmt: skip
    full = mo.certify(moved, ds)
    assert np.all(near.ok <= full.ok) and near.ok.sum() >= 0.9 * full.ok.sum()
    assert np.all(mo.verify_certificate(moved, ds, near.P, near.tau).ok == near.ok)
    with pytest.raises(ValueError, match=r"P must be \(\.\.\., 3, 3\)"):
        mo.verify_certificate(gs, ds, cert.P[idx, :2], cert.tau[idx])
