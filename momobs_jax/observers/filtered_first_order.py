"""The filtered first-order observer: the first-order momentum observer followed by a
first-order low-pass (Orocos KDL's ChainExternalWrenchEstimator structure; docs/observers.md).

    r_k     = K (p_k - p_0 - I_k)                    (the first-order observer, eq. 5)
    I_{k+1} = I_k + dt (tau_k + beta_k + r_k),       I_0 = 0
    f_k     = f_{k-1} + W dt (r_k - f_{k-1}),        f_{-1} = 0

``f_k`` is the estimate at sample ``k``: ``r`` is a first-order low-pass of ``tau_e`` (pole
``1 - K dt``), ``f`` a second one of ``r`` (pole ``1 - W dt``), so that in continuous time
``f / tau_e = K W / ((s + K)(s + W))``. Units: ``K``, ``W`` in 1/s; ``f`` in N·m (N).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from momobs_jax._types import JointVector
from momobs_jax.observers.estimate import Estimate
from momobs_jax.observers.first_order import pole_advice, pole_stability, rate_poles
from momobs_jax.observers.gains import FilteredFOGains
from momobs_jax.observers.inputs import ObserverInput


class FilteredFOState(NamedTuple):
    integral: JointVector  # I_k
    p0: JointVector  # p_0, the momentum at the first sample
    filtered: JointVector  # f_{k-1}


def init(gains: FilteredFOGains, first: ObserverInput) -> FilteredFOState:
    """State before sample 0: ``I_0 = 0``, ``p_0`` from the first sample, ``f_{-1} = 0``."""
    del gains
    return FilteredFOState(integral=first.p * 0, p0=first.p, filtered=first.p * 0)


def step(gains: FilteredFOGains, state: FilteredFOState, x: ObserverInput, dt, eps=None):
    """Consume sample ``k`` (rows of ``x``); return the next state and the estimate at ``k``."""
    del eps  # smooth
    r = gains.K * (x.p - state.p0 - state.integral)
    p_hat_dot = x.tau + x.beta + r
    f = state.filtered + (gains.W * dt) * (r - state.filtered)
    new = FilteredFOState(state.integral + dt * p_hat_dot, state.p0, f)
    est = Estimate(tau_ext=f, p_hat=state.p0 + state.integral, p_hat_dot=p_hat_dot)  # type: ignore[arg-type]
    return new, est


def euler_stability(gains: FilteredFOGains, dt):
    """The error map's poles ``1 - K dt`` and ``1 - W dt``: spectral radius the larger
    modulus (< 1 iff ``0 < K dt < 2`` and ``0 < W dt < 2``), no chattering. Numpy leaves."""
    return pole_stability([gains.K, gains.W], dt)


def euler_poles(gains: FilteredFOGains, dt):
    """The error map's poles: ``1 - K dt`` and ``1 - W dt`` (``(..., m)``, complex)."""
    return rate_poles([gains.K, gains.W], dt)


def euler_advice(dt: float) -> str:
    return pole_advice(["K", "W"], dt)


def default_gains(n: int, dt: float) -> FilteredFOGains:
    """The paper's ``K_O = 25`` and a low-pass four times faster (``W = 100``, 1/s), each
    lowered to ``1 / dt`` where the sample period is too long for it."""
    return FilteredFOGains(K=np.full(n, min(25.0, 1.0 / dt)), W=np.full(n, min(100.0, 1.0 / dt)))
