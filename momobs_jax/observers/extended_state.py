"""The linear extended-state observer (ESO) on the momentum (docs/observers.md).

The total disturbance is the extended state: with ``z1 ≈ p`` and ``z2 ≈ tau_e``,

    z1' = tau + beta + z2 + l1 (p - z1),      z2' = l2 (p - z1)

and Gao's bandwidth parametrisation ``l1 = 2 W0``, ``l2 = W0²`` ("Scaling and bandwidth-
parameterization based controller tuning", ACC 2003) puts both error poles at ``-W0``:
``z2 / tau_e = W0² / (s + W0)²``. In discrete time (explicit Euler, as the other observers):

    e_k       = p_k - z1_k
    z2_{k+1}  = z2_k + dt W0² e_k,                       z2_0 = 0
    z1_{k+1}  = z1_k + dt (tau_k + beta_k + z2_k + 2 W0 e_k),   z1_0 = p_0

and the estimate at sample ``k`` is ``z2_{k+1}`` (it has seen ``p_k``). Units: ``W0`` in
rad/s.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from momobs_jax._types import JointVector
from momobs_jax.observers.estimate import Estimate
from momobs_jax.observers.first_order import pole_advice, pole_stability, rate_poles
from momobs_jax.observers.gains import ESOGains
from momobs_jax.observers.inputs import ObserverInput


class ESOState(NamedTuple):
    z1: JointVector  # the momentum estimate at sample k
    z2: JointVector  # the disturbance estimate at sample k


def init(gains: ESOGains, first: ObserverInput) -> ESOState:
    """``z1 = p_0``, ``z2 = 0`` before sample 0."""
    zero = first.p * 0 + gains.W0 * 0
    return ESOState(first.p + zero, zero)


def step(gains: ESOGains, state: ESOState, x: ObserverInput, dt, eps=None):
    """Consume sample ``k`` (rows of ``x``); return the next state and the estimate at ``k``."""
    del eps  # smooth
    e = x.p - state.z1
    p_hat_dot = ((x.tau + x.beta) + state.z2) + (2.0 * gains.W0) * e
    z2 = state.z2 + dt * ((gains.W0 * gains.W0) * e)
    new = ESOState(state.z1 + dt * p_hat_dot, z2)
    est = Estimate(tau_ext=z2, p_hat=state.z1, p_hat_dot=p_hat_dot)  # type: ignore[arg-type]
    return new, est


def error_map(gains: ESOGains, dt):
    """Explicit Euler's map of the errors ``(p - z1, tau_e - z2)``: ``(..., 2, 2)``."""
    W0 = np.asarray(gains.W0, float)
    return np.stack([np.stack([1.0 - 2.0 * dt * W0, dt + 0 * W0], -1),
                     np.stack([-dt * W0 * W0, 1.0 + 0 * W0], -1)], -2)  # fmt: skip


def euler_stability(gains: ESOGains, dt):
    """The double pole ``1 - W0 dt``: stable iff ``0 < W0 dt < 2``; no chattering."""
    return pole_stability([gains.W0], dt)


def euler_poles(gains: ESOGains, dt):
    """The error map's poles: the double pole ``1 - W0 dt`` (``(..., m)``, complex)."""
    return rate_poles([gains.W0, gains.W0], dt)


def euler_advice(dt: float) -> str:
    return pole_advice(["W0"], dt, " rad/s")


def default_gains(n: int, dt: float) -> ESOGains:
    """``W0 = 50`` rad/s, lowered to ``0.5 / dt`` where the sample period is too long."""
    return ESOGains(W0=np.full(n, min(50.0, 0.5 / dt)))
