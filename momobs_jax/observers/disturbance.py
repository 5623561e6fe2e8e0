"""The disturbance observer (DOB, Ohnishi's structure) on the momentum (docs/observers.md).

The disturbance is what the known torques leave of the momentum's rate: ``tau_e = p' - tau -
beta`` (``p' = M q'' + M' q'``: the acceleration enters through the momentum, as in eq. 9),
taken by a backward difference and low-passed by the Q filter ``G / (s + G)``:

    d_k = (p_k - p_{k-1}) / dt - (tau_{k-1} + beta_{k-1}),      d_0 = 0
    f_k = f_{k-1} + G dt (d_k - f_{k-1}),                       f_{-1} = 0

The estimate is ``f_k``; the step multiplies ``dt`` through (``f + G (p_k - p_{k-1}) -
G dt (u_{k-1} + f)``), so that no division rounds. On the explicit-Euler plant
``d_k = tau_e,(k-1)`` exactly, and the recursion is the first-order momentum observer's
with ``K = G``, noise included
(``f / n = G (1 - z^-1) / (1 - (1 - G dt) z^-1)`` for both): the classic equivalence of the
momentum observer and a first-order DOB holds sample for sample (tested). A binomial Q of
order two is the filtered first-order observer with ``K = W = G``. Units: ``G`` in rad/s.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from momobs_jax._types import JointVector
from momobs_jax.observers.estimate import Estimate
from momobs_jax.observers.first_order import pole_advice, pole_stability, rate_poles
from momobs_jax.observers.gains import DOBGains
from momobs_jax.observers.inputs import ObserverInput


class DOBState(NamedTuple):
    p_prev: JointVector  # p_{k-1}
    u_prev: JointVector  # tau_{k-1} + beta_{k-1} (0 before sample 0)
    f: JointVector  # f_{k-1}


def init(gains: DOBGains, first: ObserverInput) -> DOBState:
    """``p_{-1} = p_0`` and ``u_{-1} = 0`` (so ``d_0 = 0``), ``f_{-1} = 0``."""
    zero = first.p * 0 + gains.G * 0
    return DOBState(first.p + zero, zero, zero)


def step(gains: DOBGains, state: DOBState, x: ObserverInput, dt, eps=None):
    """Consume sample ``k`` (rows of ``x``); return the next state and the estimate at ``k``."""
    del eps  # smooth
    u = x.tau + x.beta
    # f + G dt (d - f) with dt multiplied through d = (p - p_prev) / dt - u_prev: the same
    # filter without a division (which XLA rounds as a multiplication by 1/dt)
    f = state.f + (gains.G * (x.p - state.p_prev) - (gains.G * dt) * (state.u_prev + state.f))
    est = Estimate(tau_ext=f, p_hat=x.p + 0 * f, p_hat_dot=u + f)  # type: ignore[arg-type]
    return DOBState(x.p + 0 * f, u + 0 * f, f), est


def euler_stability(gains: DOBGains, dt):
    """The Q filter's pole ``1 - G dt``: stable iff ``0 < G dt < 2``; no chattering."""
    return pole_stability([gains.G], dt)


def euler_poles(gains: DOBGains, dt):
    """The error map's poles: the Q filter's ``1 - G dt`` (``(..., m)``, complex)."""
    return rate_poles([gains.G], dt)


def euler_advice(dt: float) -> str:
    return pole_advice(["G"], dt, " rad/s")


def default_gains(n: int, dt: float) -> DOBGains:
    """``G = 25`` rad/s (the first-order observer's ``K_O``), at most ``1 / dt``."""
    return DOBGains(G=np.full(n, min(25.0, 1.0 / dt)))
