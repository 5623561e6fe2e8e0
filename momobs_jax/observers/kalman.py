"""The Kalman-filter momentum observer, time-varying and steady-state (docs/observers.md).

Per joint, the state ``(p, tau_e)`` of the momentum balance in explicit Euler, with ``tau_e``
a random walk and the momentum measured with white noise (the KF momentum observer of
Wahrburg et al., "Motor-current-based estimation of Cartesian contact forces and torques for
robotic manipulators and its application to force control", IEEE T-ASE 15(2), 2018, in
discrete time on the momentum):

    p_{k+1}     = p_k + dt (tau_k + beta_k + d_k)
    d_{k+1}     = d_k + w_k,        Var w_k = Q dt      (Q in (N·m)²/s)
    y_k         = p_k + v_k,        Var v_k = R         (R in (N·m·s)²)

:func:`step` is the textbook filter (measurement update at sample ``k``, then the prediction
for ``k + 1``); the estimate at ``k`` is the updated ``d``. Its prior, before sample 0, is
``p = p_0`` with variance ``R`` and ``d = 0`` with variance ``Q x 1 s`` (a random walk run for
a second). :func:`steady_step` is the same filter with the gains it converges to,
``(L1, L2)`` of :func:`steady_kalman_gains`: the discrete Riccati equation's solution in
closed form (it depends on ``rho = Q dt^3 / R`` alone).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from momobs_jax._types import JointVector
from momobs_jax.observers.estimate import Estimate
from momobs_jax.observers.first_order import radius_of
from momobs_jax.observers.gains import KalmanGains, SteadyKalmanGains
from momobs_jax.observers.inputs import ObserverInput

#: the prior variance of tau_e before sample 0, in units of Q: a random walk run this long (s)
PRIOR_SECONDS = 1.0


class KalmanState(NamedTuple):
    p: JointVector  # the predicted momentum at sample k
    d: JointVector  # the predicted tau_e at sample k
    P11: JointVector  # the predicted covariance's entries (p, p), (p, d), (d, d)
    P12: JointVector
    P22: JointVector


def init(gains: KalmanGains, first: ObserverInput) -> KalmanState:
    """The prior before sample 0: ``p_0`` (variance ``R``) and ``tau_e = 0`` (variance
    ``Q x PRIOR_SECONDS``), uncorrelated."""
    zero = first.p * 0 + gains.R * 0
    return KalmanState(first.p + zero, zero, zero + gains.R, zero, zero + gains.Q * PRIOR_SECONDS)


def _predict(p, d, x: ObserverInput, dt):
    return p + dt * (x.tau + x.beta + d), d


def step(gains: KalmanGains, state: KalmanState, x: ObserverInput, dt, eps=None):
    """Sample ``k``: the measurement update with ``y = p_k``, the estimate, the prediction."""
    del eps  # smooth
    S = state.P11 + gains.R
    k1, k2 = state.P11 / S, state.P12 / S
    innovation = x.p - state.p
    p, d = state.p + k1 * innovation, state.d + k2 * innovation
    a, b = state.P11 * (gains.R / S), state.P12 * (gains.R / S)  # the updated covariance
    c = state.P22 - k2 * state.P12
    p_next, d_next = _predict(p, d, x, dt)
    new = KalmanState(p_next, d_next, a + dt * (2.0 * b + dt * c), b + dt * c, c + gains.Q * dt)
    est = Estimate(tau_ext=d, p_hat=p, p_hat_dot=x.tau + x.beta + d)  # type: ignore[arg-type]
    return new, est


class SteadyKalmanState(NamedTuple):
    p: JointVector  # the predicted momentum at sample k
    d: JointVector  # the predicted tau_e at sample k


def steady_init(gains: SteadyKalmanGains, first: ObserverInput) -> SteadyKalmanState:
    zero = first.p * 0 + gains.L1 * 0
    return SteadyKalmanState(first.p + zero, zero)


def steady_step(gains: SteadyKalmanGains, state: SteadyKalmanState, x: ObserverInput, dt,
                eps=None):  # fmt: skip
    """:func:`step` with the fixed gains ``L1``, ``L2``."""
    del eps
    innovation = x.p - state.p
    p, d = state.p + gains.L1 * innovation, state.d + gains.L2 * innovation
    new = SteadyKalmanState(*_predict(p, d, x, dt))
    est = Estimate(tau_ext=d, p_hat=p, p_hat_dot=x.tau + x.beta + d)  # type: ignore[arg-type]
    return new, est


def steady_kalman_gains(Q, R, dt: float) -> SteadyKalmanGains:
    """The gains the filter converges to, from the discrete Riccati equation in closed form.

    With the predicted covariance ``[[R x, b], [b, c]]`` at the fixed point, ``b² = Q dt R
    (x + 1)`` and ``x`` the positive root of ``x⁴ = rho (x + 1)(x + 2)²``, ``rho = Q dt³ /
    R`` (solved by Newton's method on ``log x``, where the equation is monotone); then
    ``L1 = x / (x + 1)`` and ``L2 = sqrt(rho / (x + 1)) / dt``. float64 numpy.

    Example:
      >>> g = steady_kalman_gains(6.25e-3, 1e-6, 1e-3)
      >>> round(float(g.L1), 4), round(float(g.L2), 4)  # about (sqrt(2) w dt, w² dt), w = 50
      (0.0683, 2.4131)
    """
    Q, R = np.asarray(Q, float), np.asarray(R, float)
    rho = Q * dt**3 / R
    y = np.log(np.maximum((4.0 * rho) ** 0.25, rho))
    for _ in range(60):
        x = np.exp(y)
        h = 4.0 * y - np.log(rho) - np.log1p(x) - 2.0 * np.log(x + 2.0)
        y = y - h / (4.0 - x / (x + 1.0) - 2.0 * x / (x + 2.0))
    x = np.exp(y)
    return SteadyKalmanGains(L1=x / (x + 1.0), L2=np.sqrt(rho / (x + 1.0)) / dt)


def error_map(gains: SteadyKalmanGains, dt):
    """The prediction error's map ``A (I - L C)``, ``(..., 2, 2)`` (numpy)."""
    L1, L2 = np.broadcast_arrays(*(np.asarray(g, float) for g in gains))
    return np.stack([np.stack([1.0 - L1 - dt * L2, dt + 0 * L1], -1),
                     np.stack([-L2, 1.0 + 0 * L1], -1)], -2)  # fmt: skip


def steady_poles(gains: SteadyKalmanGains, dt):
    """The eigenvalues of :func:`error_map` (``(..., 2)``, complex)."""
    return np.linalg.eigvals(error_map(gains, dt)).astype(complex)


def steady_stability(gains: SteadyKalmanGains, dt):
    """The spectral radius of :func:`error_map` (< 1: stable); no chattering."""
    return radius_of(steady_poles(gains, dt))


def poles(gains: KalmanGains, dt):
    """The time-varying filter's limit: the steady filter's poles (:func:`steady_poles`)."""
    return steady_poles(steady_kalman_gains(gains.Q, gains.R, dt), dt)


def stability(gains: KalmanGains, dt):
    """The time-varying filter converges to the steady one: its error map's radius (the
    Kalman filter of this detectable, stabilisable model is stable for any ``Q, R > 0``)."""
    return radius_of(poles(gains, dt))


def steady_advice(dt: float) -> str:
    return ("take L1, L2 from momobs_jax.steady_kalman_gains(Q, R, dt) (always stable), or "
            f"keep L1 + dt*L2 small against 2 (dt = {dt:g} s)")  # fmt: skip


def _bandwidth(dt: float) -> float:
    return min(50.0, 0.25 / dt)


def default_gains(n: int, dt: float) -> KalmanGains:
    """``R = 1e-6`` (a momentum noise of 1e-3 N·m·s) and ``Q = w⁴ R dt`` with ``w = 50``
    rad/s (lower where ``dt`` is long): the steady gains are then about ``L1 = sqrt(2) w dt``,
    ``L2 = w² dt``, the continuous filter's at bandwidth ``w``."""
    R = 1e-6
    return KalmanGains(Q=np.full(n, _bandwidth(dt) ** 4 * R * dt), R=np.full(n, R))


def steady_default_gains(n: int, dt: float) -> SteadyKalmanGains:
    """The steady state of :func:`default_gains`."""
    g = default_gains(n, dt)
    return steady_kalman_gains(g.Q, g.R, dt)
