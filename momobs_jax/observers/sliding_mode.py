"""The sliding-mode momentum observers SOSM (eq. 7) and SOSML (eq. 10), discrete time.

With ``p~_k = p^_k - p_k`` (docs/observers.md), explicit Euler at the sample period:

    p^_{k+1}   = p^_k + dt (tau_k + beta_k - T1 |p~_k|^1/2 sgn p~_k - T2 p~_k + sigma_k)
    sigma_{k+1} = sigma_k - dt (S1 sgn p~_k + S2 p~_k)
    p^_0 = p_0,  sigma_0 = 0,   estimate tau^_e,k = sigma_k.

The SOSM is the same recursion with ``S2 = T2 = 0`` (one implementation for both). The
error dynamics is the (linear-augmented) super-twisting algorithm (8).
"""

from __future__ import annotations

from typing import NamedTuple

from momobs_jax._types import JointVector
from momobs_jax.observers.estimate import Estimate
from momobs_jax.observers.gains import SOSMLGains
from momobs_jax.observers.inputs import ObserverInput
from momobs_jax.observers.nonlinearities import root, sign


class SlidingModeState(NamedTuple):
    p_hat: JointVector  # p^_k
    sigma: JointVector  # sigma_k, the torque estimate


def init(gains: SOSMLGains, first: ObserverInput) -> SlidingModeState:
    """State before sample 0: ``p^_0 = p_0``, ``sigma_0 = 0``."""
    del gains
    return SlidingModeState(p_hat=first.p, sigma=first.p * 0)


def step(gains: SOSMLGains, state: SlidingModeState, x: ObserverInput, dt, eps=None):
    """Consume sample ``k``; return the next state and the estimate at ``k``.

    ``eps`` selects the exact observer (``None``) or its smoothed surrogate of that width.
    """
    e = state.p_hat - x.p  # p~_k
    p_hat_dot = x.tau + x.beta - gains.T1 * root(e, eps) - gains.T2 * e + state.sigma  # eq. (10a)
    sigma_dot = -gains.S1 * sign(e, eps) - gains.S2 * e  # type: ignore[operator]  # eq. (10b)
    new = SlidingModeState(p_hat=state.p_hat + dt * p_hat_dot, sigma=state.sigma + dt * sigma_dot)
    return new, Estimate(tau_ext=state.sigma, p_hat=state.p_hat, p_hat_dot=p_hat_dot)


def euler_stability(gains: SOSMLGains, dt):
    """Explicit Euler's linear error map ``x_{k+1} = (I + dt A) x_k``, ``A = [[-T2, 1], [-S2,
    0]]`` (characteristic polynomial ``z^2 - (2 - a) z + (1 - a + b)``, ``a = dt T2``, ``b =
    dt^2 S2``; Jury: stable iff ``0 < b < a`` and ``b > 2a - 4``): its spectral radius (NaN
    without a linear part, the SOSM; ``|1 - a|`` with ``S2 = 0 < T2``) and the chattering
    scale ``dt S1`` of the switching term (docs/observers.md). ``gains`` leaves are numpy
    arrays of the canonical (SOSML) gains."""
    import numpy as np

    S1, _, S2, T2 = np.broadcast_arrays(*(np.asarray(x, float) for x in gains))
    a, b = dt * T2, dt**2 * S2
    disc = np.sqrt((2.0 - a) ** 2 - 4.0 * (1.0 - a + b) + 0j)
    full = np.maximum(np.abs((2.0 - a + disc) / 2), np.abs((2.0 - a - disc) / 2))
    radius = np.where(S2 == 0, np.where(T2 == 0, np.nan, np.abs(1.0 - a)), full)
    return radius, dt * S1


def euler_advice(dt: float) -> str:
    return (
        "keep dt*S2 < T2 and dt^2*S2 > 2*dt*T2 - 4 (critically damped S2 = T2^2/4: "
        f"T2 < {4 / dt:g} at dt = {dt:g} s), or sample faster"
    )
