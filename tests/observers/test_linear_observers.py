"""The filtered first-order (FFO) and second-order (MO2) momentum observers against their
transfer functions: step responses in closed form (discrete, and the continuous limit),
the noise gain as the H2 norm of a state-space model written here (scipy's discrete
Lyapunov solution), explicit Euler's stability region, and the registry's facts."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from conftest import euler_momentum

import momobs_jax as mo


def _run(gains, p, dt):
    """The observer's estimate (float64) on a point mass whose momentum is ``p``."""
    zero = jnp.zeros((len(p), 1))
    x = mo.ObserverInput(zero, zero, jnp.asarray(p, zero.dtype)[:, None])
    return np.asarray(mo.observe(gains, x, dt).tau_ext)[:, 0]


def _ffo_step(K, W, dt, k):
    """The FFO's unit-step response at samples ``k`` (step at 0), in closed form: the FO's
    ``r_k = 1 - u^k`` low-passed, ``f_k = (1 - v^(k+1)) - a (v^(k+1) - u^(k+1)) / (v - u)``
    with ``u = 1 - K dt``, ``a = W dt``, ``v = 1 - a``."""
    u, a = 1 - K * dt, W * dt
    v = 1 - a
    return (1 - v ** (k + 1)) - a * (v ** (k + 1) - u ** (k + 1)) / (v - u)


def _mo2_model(K1, K2, dt):
    """The MO2 in state space over ``(e, r)`` driven by ``tau_e`` (the plant's Euler step
    included), and its output ``r_{k+1}``: ``A``, ``B``, ``C``, ``D``."""
    A = np.array([[1.0, -dt], [dt * K1 * K2, 1 - dt * K1]])
    return A, np.array([dt, 0.0]), A[1], 0.0


def test_step_responses_equal_the_closed_forms(x64):
    """A 2 N·m step on a point mass (the plant in explicit Euler): the FFO's response is the
    discrete cascade's closed form and the MO2's is ``x* - A^k x*`` of its state-space model,
    to 1e-12; both start at 0 and settle on the step."""
    dt, T, k0 = 1e-3, 1500, 100
    tau_e = np.where(np.arange(T) >= k0, 2.0, 0.0)
    p = euler_momentum(tau_e, dt)
    k = np.arange(T - k0)
    K, W = 30.0, 120.0
    got = _run(mo.FilteredFOGains(K, W), p, dt)
    np.testing.assert_allclose(got[k0:], 2.0 * _ffo_step(K, W, dt, k), rtol=0, atol=1e-12)
    assert np.all(got[:k0] == 0.0)
    K1, K2 = 90.0, 30.0  # under-damped (K1 < 4 K2)
    A, B, C, _ = _mo2_model(K1, K2, dt)
    fixed = np.linalg.solve(np.eye(2) - A, 2.0 * B)  # x* = A x* + B tau_e
    want = [C @ (fixed - np.linalg.matrix_power(A, j) @ fixed) for j in k]
    got = _run(mo.SecondOrderGains(K1, K2), p, dt)
    np.testing.assert_allclose(got[k0:], want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fixed, [2.0 / K2, 2.0])  # e* = tau_e / K2, r* = tau_e
    assert np.all(got[:k0] == 0.0) and abs(got[-1] - 2.0) < 1e-3


@pytest.mark.parametrize("K1, K2", [(60.0, 40.0), (200.0, 50.0), (400.0, 20.0)])
def test_continuous_limit_is_the_transfer_function(K1, K2, x64):
    """At dt = 1e-5 the step responses approach those of ``K W / ((s + K)(s + W))`` and
    ``K1 K2 / (s^2 + K1 s + K1 K2)`` (under-, critically and over-damped), within O(dt)."""
    dt, T = 1e-5, 20000
    p = euler_momentum(np.ones(T), dt)
    t = np.arange(T) * dt
    w = np.sqrt(K1 * K2)  # the natural frequency
    lam = np.roots([1.0, K1, K1 * K2]).astype(complex)  # the poles
    if np.isclose(lam[0], lam[1]):  # critically damped
        want = 1 - np.exp(-w * t) * (1 + w * t)
    else:  # l0 l1 / ((s - l0)(s - l1)) times 1/s, by residues
        want = 1 + np.real((lam[1] * np.exp(lam[0] * t) - lam[0] * np.exp(lam[1] * t))
                           / (lam[0] - lam[1]))  # fmt: skip
    got = _run(mo.SecondOrderGains(K1, K2), p, dt)
    np.testing.assert_allclose(got, want, atol=3 * w * dt)
    K, W = K1, K2 * 3
    want = 1 - (W * np.exp(-K * t) - K * np.exp(-W * t)) / (W - K)
    np.testing.assert_allclose(_run(mo.FilteredFOGains(K, W), p, dt), want, atol=3 * W * dt)


def _h2(A, B, C, D):
    P = scipy.linalg.solve_discrete_lyapunov(A, np.outer(B, B))
    return float(np.sqrt(C @ P @ C + D**2))


def test_noise_gain_is_the_h2_norm(x64):
    """White noise on the measured momentum: the estimate's variance per unit noise variance
    is the squared H2 norm of the map from ``p``-noise to the estimate. The observers'
    impulse responses (an impulse in ``p`` at sample 1) sum to it; the low-pass and the
    second stage cut the first-order observer's noise gain (about ``K``: it passes ``K``
    times the noise straight through) four- and fivefold here."""
    dt, T = 1e-3, 6000
    p = np.zeros(T)
    p[1] = 1.0
    K, W = 30.0, 120.0
    a = W * dt  # FFO over (I_k, f_(k-1)); r_k = K (n_k - I_k), f_k = v f_(k-1) + a r_k
    A = np.array([[1 - K * dt, 0.0], [-a * K, 1 - a]])
    ffo = _h2(A, np.array([K * dt, a * K]), A[1], a * K)
    h = _run(mo.FilteredFOGains(K, W), p, dt)[1:]
    np.testing.assert_allclose(np.sqrt(np.sum(h**2)), ffo, rtol=1e-9)
    K1, K2 = 100.0, 25.0  # MO2 over (I_k, r_k): e_k = n_k - I_k; output r_(k+1)
    A = np.array([[1.0, dt], [-dt * K1 * K2, 1 - dt * K1]])
    mo2 = _h2(A, np.array([0.0, dt * K1 * K2]), A[1], dt * K1 * K2)
    h = _run(mo.SecondOrderGains(K1, K2), p, dt)[1:]
    np.testing.assert_allclose(np.sqrt(np.sum(h**2)), mo2, rtol=1e-9)
    fo = _h2(np.array([[1 - K * dt]]), np.array([K * dt]), np.array([-K]), K)
    h = _run(mo.FirstOrderGains(K), p, dt)[1:]
    np.testing.assert_allclose(np.sqrt(np.sum(h**2)), fo, rtol=1e-9)
    assert ffo < fo / 4 and mo2 < fo / 5  # 30.2 (FO) against 6.9 (FFO) and 5.8 (MO2)


def test_euler_stability_region_and_the_registry():
    """Explicit Euler: the FFO is stable iff ``K dt`` and ``W dt`` lie in (0, 2); the MO2's
    spectral radius is the modulus of its error map's eigenvalues, and ``K1 dt < 2``,
    ``K2 dt < 1`` suffice (checked on a grid). A growing rollout where it says unstable."""
    dt = 1e-3
    ffo = mo.FilteredFOGains(np.array([1500.0, 2100.0, 10.0]), np.array([10.0, 10.0, 1999.0]))
    ok = mo.discrete_stability(ffo, dt).ok
    np.testing.assert_array_equal(np.asarray(ok), [True, False, True])
    K1, K2 = np.meshgrid(np.linspace(10, 1990, 40), np.linspace(10, 990, 40))
    res = mo.discrete_stability(mo.SecondOrderGains(K1.ravel(), K2.ravel()), dt)
    assert np.all(np.asarray(res.ok))
    bad = mo.SecondOrderGains(np.array([100.0]), np.array([2000.0]))  # K2 dt > 1: |l| = 1.05
    assert not bool(np.asarray(mo.discrete_stability(bad, dt).ok)[0])
    p = euler_momentum(np.ones(400), dt)
    with pytest.warns(mo.DiscretizationWarning, match="SecondOrderGains: explicit Euler"):
        est = _run(bad, p, dt)
    assert np.max(np.abs(est)) > 1e3  # it does grow
    assert mo.observers()[:9] == ("FO", "SOSM", "SOSML", "FFO", "MO2", "ESO", "DOB", "KF", "KFSS")
    for name, cls in (("FFO", mo.FilteredFOGains), ("MO2", mo.SecondOrderGains)):
        g = mo.default_gains(name, 3, 1e-3)
        assert isinstance(g, cls) and bool(np.all(mo.discrete_stability(g, 1e-3).ok))
        slow = mo.default_gains(name, 1, 0.02)  # a long sample period: still stable
        assert bool(np.all(mo.discrete_stability(slow, 0.02).ok))
    with pytest.raises(ValueError, match=r"^FilteredFOGains\.W must be finite and > 0"):
        mo.check_gains(mo.FilteredFOGains(25.0, -1.0))


def _textbook_kalman(Q, R, dt, u, y):
    """The Kalman filter as textbooks write it, in matrices (float64): the state ``(p,
    tau_e)``, ``x+ = x- + K (y - C x-)``, ``P+ = (I - K C) P-``, ``x- = A x+ + B u``,
    ``P- = A P+ A^T + Q``; the prior ``(y_0, 0)``, ``diag(R, Q x 1 s)``."""
    A, B, C = np.array([[1.0, dt], [0.0, 1.0]]), np.array([dt, 0.0]), np.array([[1.0, 0.0]])
    W = np.diag([0.0, Q * dt])
    x, P, out, gains = np.array([y[0], 0.0]), np.diag([R, Q * 1.0]), [], []
    for k in range(len(y)):
        K = P @ C.T / (C @ P @ C.T + R)
        x = x + (K * (y[k] - C @ x)).ravel()
        P = (np.eye(2) - K @ C) @ P
        out.append(x[1])
        gains.append(K.ravel())
        x, P = A @ x + B * u[k], A @ P @ A.T + W
    return np.array(out), np.array(gains)


def test_kalman_filter_equals_a_textbook_filter(x64):
    """The KF momentum observer on a noisy point mass (a 3 N·m push, momentum noise of
    1e-3 N·m·s) against the matrix filter written above: the same estimates to 1e-12
    (relative to their range), and it tracks the push."""
    dt, T = 1e-3, 2000
    rng = np.random.default_rng(0)
    tau = np.sin(np.arange(T) * dt * 7.0)
    tau_e = np.where(np.arange(T) >= 800, 3.0, 0.0)
    y = euler_momentum(tau_e, dt, tau) + 1e-3 * rng.standard_normal(T)
    Q, R = 6.25e-3, 1e-6
    want, K = _textbook_kalman(Q, R, dt, tau, y)
    x = mo.ObserverInput(*(jnp.asarray(a, jnp.float64)[:, None] for a in (tau, 0 * tau, y)))
    got = np.asarray(mo.observe(mo.KalmanGains(Q, R), x, dt).tau_ext)[:, 0]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.ptp(want))
    assert abs(np.mean(got[1500:]) - 3.0) < 0.1 and abs(np.mean(got[300:800])) < 0.1
    # the filter's gain settles on the steady state's (the Riccati equation's fixed point)
    steady = mo.steady_kalman_gains(Q, R, dt)
    np.testing.assert_allclose(K[-1], [steady.L1, steady.L2], rtol=1e-6)
    fixed = np.asarray(mo.observe(steady, x, dt).tau_ext)[:, 0]
    np.testing.assert_allclose(fixed[1000:], got[1000:], atol=1e-6)  # the same filter then


@pytest.mark.parametrize("dt", [1e-3, 2e-4])
def test_steady_kalman_gains_solve_the_discrete_riccati_equation(dt, x64):
    """The closed form against scipy's discrete algebraic Riccati solution, over 18 decades
    of ``rho = Q dt^3 / R``; every such filter is stable and the registry's defaults are."""
    Q = np.geomspace(1e-6, 1e6, 13)[:, None] * np.ones((1, 3))
    R = np.geomspace(1e-8, 1e-2, 3)[None, :] * np.ones((13, 1))
    got = mo.steady_kalman_gains(Q, R, dt)
    A, C = np.array([[1.0, dt], [0.0, 1.0]]), np.array([[1.0], [0.0]])
    for q, r, l1, l2 in zip(Q.ravel(), R.ravel(), got.L1.ravel(), got.L2.ravel(), strict=True):
        P = scipy.linalg.solve_discrete_are(A.T, C, np.diag([0.0, q * dt]), np.array([[r]]))
        K = P[:, 0] / (P[0, 0] + r)
        np.testing.assert_allclose([l1, l2], K, rtol=1e-7)
    assert bool(np.all(np.asarray(mo.discrete_stability(got, dt).ok)))
    for name in ("KF", "KFSS"):
        g = mo.default_gains(name, 2, dt)
        assert bool(np.all(np.asarray(mo.discrete_stability(g, dt).ok)))
    d = mo.default_gains("KFSS", 1, 1e-3)  # about the continuous filter's at 50 rad/s
    np.testing.assert_allclose([d.L1[0], d.L2[0]], [np.sqrt(2) * 50e-3, 2.5], rtol=0.05)


def test_extended_state_observer_is_its_transfer_function(x64):
    """The ESO with Gao's bandwidth parametrisation: its step response is ``x* - A^k x*`` of
    its error model (1e-12), approaches ``1 - e^{-W0 t} (1 + W0 t)`` (``W0² / (s + W0)²``) at
    dt = 1e-5, its noise gain is its model's H2 norm, and explicit Euler is stable iff
    ``W0 dt < 2`` (the double pole ``1 - W0 dt``)."""
    dt, T, W0 = 1e-3, 1200, 60.0
    p = euler_momentum(np.ones(T), dt)
    got = _run(mo.ESOGains(W0), p, dt)
    # errors (p - z1, tau_e - z2) from (0, 1): e_k = A^k e_0; the estimate is z2_{k+1}
    A = np.array([[1 - 2 * W0 * dt, dt], [-W0 * W0 * dt, 1.0]])
    errors = [np.linalg.matrix_power(A, k + 1) @ [0.0, 1.0] for k in range(T)]
    np.testing.assert_allclose(got, 1.0 - np.array(errors)[:, 1], rtol=0, atol=1e-12)
    dt = 1e-5
    t = np.arange(20000) * dt
    fine = _run(mo.ESOGains(W0), euler_momentum(np.ones(len(t)), dt), dt)
    np.testing.assert_allclose(fine, 1 - np.exp(-W0 * t) * (1 + W0 * t), atol=3 * W0 * dt)
    dt, q = 1e-3, np.zeros(6000)
    q[1] = 1.0  # an impulse in p: the map from p-noise to z2_{k+1} over (z1, z2)
    Am = np.array([[1 - 2 * W0 * dt, dt], [-W0 * W0 * dt, 1.0]])
    h2 = _h2(Am, np.array([2 * W0 * dt, W0 * W0 * dt]), Am[1], W0 * W0 * dt)
    h = _run(mo.ESOGains(W0), q, dt)[1:]
    np.testing.assert_allclose(np.sqrt(np.sum(h**2)), h2, rtol=1e-9)
    ok = mo.discrete_stability(mo.ESOGains(np.array([1999.0, 2001.0])), dt).ok
    np.testing.assert_array_equal(np.asarray(ok), [True, False])


def test_disturbance_observer_is_the_first_order_observer_sample_for_sample(x64):
    """The DOB (backward difference of the momentum, first-order Q filter ``G / (s + G)``)
    and the first-order observer with ``K = G`` are one filter in discrete time, on a noisy
    point mass with a known torque: equal to 1e-9 of the range (the DOB divides by dt);
    its backward difference is the disturbance one sample late on the Euler plant."""
    dt, T, G = 1e-3, 1500, 40.0
    rng = np.random.default_rng(2)
    tau = np.cos(np.arange(T) * dt * 5.0)
    tau_e = np.where(np.arange(T) >= 400, 2.0, 0.0) + 0.3 * np.sin(np.arange(T) * dt * 9.0)
    p = euler_momentum(tau_e, dt, tau) + 1e-4 * rng.standard_normal(T)
    x = mo.ObserverInput(*(jnp.asarray(a, jnp.float64)[:, None] for a in (tau, 0 * tau, p)))
    dob = np.asarray(mo.observe(mo.DOBGains(G), x, dt).tau_ext)[:, 0]
    fo = np.asarray(mo.observe(mo.FirstOrderGains(G), x, dt).tau_ext)[:, 0]
    np.testing.assert_allclose(dob, fo, rtol=0, atol=1e-9 * np.ptp(fo))
    clean = mo.ObserverInput(x.tau, x.beta, jnp.asarray(euler_momentum(tau_e, dt, tau))[:, None])
    d1 = np.asarray(mo.observe(mo.DOBGains(1.0 / dt), clean, dt).tau_ext)[:, 0]  # Q = 1
    np.testing.assert_allclose(d1[1:], tau_e[:-1], atol=1e-9)
    ok = mo.discrete_stability(mo.DOBGains(np.array([1999.0, 2001.0])), dt).ok
    np.testing.assert_array_equal(np.asarray(ok), [True, False])


# --- against mikhel1984/ext_observer's observers, their recursions written here from the
# --- equations of lib/disturbance_kalman_filter.h, lib/kalman_filter.h and
# --- lib/disturbance_observer.h (read, not copied)


def _ext_observer_kalman(Qm, R, dt, u, y):
    """ext_observer's DKalmanObserver with H = 1, S = 0 (a random-walk disturbance): the
    state (p, w) starts at (y_0, 0) with P = 0; each later sample predicts with
    ``A_t = I + dt A`` and the sample's own input, adds the per-step covariance ``Qm``, then
    updates with ``y``; the estimate is ``w``."""
    At, B, C = np.array([[1.0, dt], [0.0, 1.0]]), np.array([dt, 0.0]), np.array([[1.0, 0.0]])
    x, P, out = np.array([y[0], 0.0]), np.zeros((2, 2)), [0.0]
    for k in range(1, len(y)):
        x, P = At @ x + B * u[k], At @ P @ At.T + Qm
        K = P @ C.T / (C @ P @ C.T + R)
        x = x + (K * (y[k] - C @ x)).ravel()
        P = (np.eye(2) - K @ C) @ P
        out.append(x[1])
    return np.array(out)


def test_kalman_filter_converges_to_ext_observers_disturbance_kalman_filter(x64):
    """The same model (ext_observer's per-step covariance ``diag(0, Q dt)``), another prior
    (theirs P = 0) and the input of the sample predicted to (theirs) or predicted from (ours:
    the known torque is zero here, so that does not matter): once both have forgotten their
    start, the estimates are equal to 1e-9 N·m."""
    dt, T = 1e-3, 3000
    rng = np.random.default_rng(3)
    tau_e = np.cumsum(0.05 * rng.standard_normal(T)) + np.where(np.arange(T) > 1500, 2.0, 0.0)
    y = euler_momentum(tau_e, dt) + 1e-3 * rng.standard_normal(T)
    Q, R = 6.25e-3, 1e-6
    theirs = _ext_observer_kalman(np.diag([0.0, Q * dt]), R, dt, np.zeros(T), y)
    zero = jnp.zeros((T, 1))
    x = mo.ObserverInput(zero, zero, jnp.asarray(y)[:, None])
    ours = np.asarray(mo.observe(mo.KalmanGains(Q, R), x, dt).tau_ext)[:, 0]
    assert np.max(np.abs(ours[:50] - theirs[:50])) > 1e-3  # they start apart
    np.testing.assert_allclose(ours[1000:], theirs[1000:], rtol=0, atol=1e-9)


def test_disturbance_observer_matches_ext_observers_in_the_continuous_limit(x64):
    """ext_observer's DisturbanceObserver (Mohammadi et al.'s, gain ``L = k M^-1``, its state
    by backward Euler from the measured velocity) on a 1 kg point mass is a first-order filter
    of bandwidth ``k``, as ours with ``G = k``: at dt = 1e-5 the two agree within O(k dt) on a
    step and a sine."""
    dt, T, k, m = 1e-5, 40000, 40.0, 1.0
    t = np.arange(T) * dt
    tau = np.sin(7.0 * t)
    tau_e = np.where(t >= 0.1, 2.0, 0.0) + 0.5 * np.sin(11.0 * t)
    p = euler_momentum(tau_e, dt, tau)
    qd = p / m
    L = k / m * dt  # theirs: z <- (z + L (g - tau - k qd)) / (1 + L), estimate k qd + z
    z, theirs = -k * qd[0], []
    for i in range(T):
        if i:
            z = (z + L * (0.0 - tau[i] - k * qd[i])) / (1.0 + L)
        theirs.append(k * qd[i] + z)
    x = mo.ObserverInput(*(jnp.asarray(a)[:, None] for a in (tau, 0 * tau, p)))
    ours = np.asarray(mo.observe(mo.DOBGains(k), x, dt).tau_ext)[:, 0]
    np.testing.assert_allclose(ours, np.array(theirs), atol=5 * k * dt * np.ptp(tau_e))
