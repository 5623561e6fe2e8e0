"""The second-order momentum observer: the residual ``r`` driven through a second stage,
``r' = K1 (K2 (p - p^) - r)`` with ``p^' = tau + beta + r`` (the higher-order residual of
Haddadin, De Luca and Albu-Schäffer, "Robot collisions: a survey on detection, isolation, and
identification", IEEE T-RO 33(6), 2017; docs/observers.md). With ``e = p - p^``,
``e' = tau_e - r``, so

    r / tau_e = K1 K2 / (s^2 + K1 s + K1 K2)

(natural frequency ``sqrt(K1 K2)``, damping ``sqrt(K1 / K2) / 2``). In discrete time
(explicit Euler, as the first-order observer):

    e_k     = p_k - p_0 - I_k
    r_{k+1} = r_k + dt K1 (K2 e_k - r_k),            r_0 = 0
    I_{k+1} = I_k + dt (tau_k + beta_k + r_k),       I_0 = 0

and the estimate at sample ``k`` is ``r_{k+1}`` (it has seen ``p_k``, as the first-order
observer's ``r_k`` has). Units: ``K1``, ``K2`` in 1/s.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from momobs_jax._types import JointVector
from momobs_jax.observers.estimate import Estimate
from momobs_jax.observers.first_order import radius_of
from momobs_jax.observers.gains import SecondOrderGains
from momobs_jax.observers.inputs import ObserverInput


class SecondOrderState(NamedTuple):
    integral: JointVector  # I_k
    p0: JointVector  # p_0, the momentum at the first sample
    r: JointVector  # r_k


def init(gains: SecondOrderGains, first: ObserverInput) -> SecondOrderState:
    """State before sample 0: ``I_0 = 0``, ``p_0`` from the first sample, ``r_0 = 0``."""
    del gains
    return SecondOrderState(integral=first.p * 0, p0=first.p, r=first.p * 0)


def step(gains: SecondOrderGains, state: SecondOrderState, x: ObserverInput, dt, eps=None):
    """Consume sample ``k`` (rows of ``x``); return the next state and the estimate at ``k``."""
    del eps  # smooth
    e = (x.p - state.p0) - state.integral
    p_hat_dot = x.tau + x.beta + state.r
    r = state.r + dt * (gains.K1 * (gains.K2 * e - state.r))
    new = SecondOrderState(state.integral + dt * p_hat_dot, state.p0, r)
    est = Estimate(tau_ext=r, p_hat=state.p0 + state.integral, p_hat_dot=p_hat_dot)  # type: ignore[arg-type]
    return new, est


def error_map(gains: SecondOrderGains, dt):
    """Explicit Euler's map of ``(e, r)`` with ``tau_e = 0``: ``(..., 2, 2)`` (numpy)."""
    K1, K2 = np.broadcast_arrays(*(np.asarray(g, float) for g in gains))
    one, zero = np.ones_like(K1), np.zeros_like(K1)
    return np.stack([np.stack([one, -dt * one + zero], -1),
                     np.stack([dt * K1 * K2, 1.0 - dt * K1], -1)], -2)  # fmt: skip


def euler_poles(gains: SecondOrderGains, dt):
    """The eigenvalues of :func:`error_map` (``(..., 2)``, complex)."""
    return np.linalg.eigvals(error_map(gains, dt)).astype(complex)


def euler_stability(gains: SecondOrderGains, dt):
    """The spectral radius of :func:`error_map` (< 1: stable), no chattering."""
    return radius_of(euler_poles(gains, dt))


def euler_advice(dt: float) -> str:
    # K1 dt < 2 and K2 dt < 1 suffice: |lambda|^2 = 1 - dt K1 (1 - dt K2) where the poles are
    # complex, and both real poles lie in (1 - dt K1, 1) where they are not
    return (f"keep K1*dt < 2 and K2*dt < 1 (K1 < {2 / dt:g}, K2 < {1 / dt:g} at dt = {dt:g} "
            "s), which suffice, or sample faster")  # fmt: skip


def default_gains(n: int, dt: float) -> SecondOrderGains:
    """Critically damped at a natural frequency of 50 rad/s (``K1 = 100``, ``K2 = 25``),
    slowed where ``K1 dt`` would pass 0.5."""
    w = min(50.0, 0.25 / dt)
    return SecondOrderGains(K1=np.full(n, 2.0 * w), K2=np.full(n, 0.5 * w))
