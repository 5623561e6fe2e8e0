"""The first-order momentum observer, eqs. (5)-(6), in discrete time (docs/observers.md).

    I_{k+1} = I_k + dt (tau_k + beta_k + r_k),       I_0 = 0
    r_k     = K (p_k - p_0 - I_k),                   r_0 = 0

so that ``r_{k+1} = r_k + K dt (tau_e,k - r_k)`` when ``p`` follows the same Euler
recursion: a first-order low-pass of ``tau_e`` with pole ``1 - K dt``. ``p_0 + I_k`` is the
observer's model of the momentum; it is returned as ``p_hat``.
"""

from __future__ import annotations

from typing import NamedTuple

from momobs_jax._types import JointVector
from momobs_jax.observers.estimate import Estimate
from momobs_jax.observers.gains import FirstOrderGains
from momobs_jax.observers.inputs import ObserverInput


class FirstOrderState(NamedTuple):
    integral: JointVector  # I_k
    p0: JointVector  # p_0, the momentum at the first sample


def init(gains: FirstOrderGains, first: ObserverInput) -> FirstOrderState:
    """State before sample 0: ``I_0 = 0`` and ``p_0`` from the first sample."""
    del gains
    return FirstOrderState(integral=first.p * 0, p0=first.p)


def step(gains: FirstOrderGains, state: FirstOrderState, x: ObserverInput, dt, eps=None):
    """Consume sample ``k`` (rows of ``x``); return the next state and the estimate at ``k``."""
    del eps  # the first-order observer is smooth
    r = gains.K * (x.p - state.p0 - state.integral)  # eq. (5), sampled
    p_hat_dot = x.tau + x.beta + r  # the integrand of eq. (5)
    new = FirstOrderState(integral=state.integral + dt * p_hat_dot, p0=state.p0)
    est = Estimate(tau_ext=r, p_hat=state.p0 + state.integral, p_hat_dot=p_hat_dot)  # type: ignore[arg-type]
    return new, est


def rate_poles(rates, dt):
    """Explicit Euler's real poles ``1 - rate dt``, one per rate, on a last axis (numpy,
    complex): the first-order family's error maps (FO, FFO, DOB, ESO) are diagonal or
    triangular with these on the diagonal."""
    import numpy as np

    return np.stack(np.broadcast_arrays(*(1.0 - np.asarray(r, float) * dt for r in rates)),
                    axis=-1).astype(complex)  # fmt: skip


def radius_of(poles):
    """``(radius, chatter)`` of an error map's poles ``(..., m)``: the spectral radius, the
    largest ``|pole|`` (< 1: explicit Euler is stable), and no chattering (0)."""
    import numpy as np

    radius = np.max(np.abs(poles), axis=-1)
    return radius, 0.0 * radius


def pole_stability(rates, dt):
    """Explicit Euler's real poles ``1 - rate dt`` (:func:`rate_poles`): the spectral radius,
    the largest ``|1 - rate dt|`` (< 1 iff every ``0 < rate dt < 2``), and the chattering
    scale (none: 0). The first-order family's stability (FO, FFO, DOB, ESO)."""
    return radius_of(rate_poles(rates, dt))


def pole_advice(names, dt: float, unit: str = "") -> str:
    """What to change where :func:`pole_stability` says unstable: every ``name * dt < 2``."""
    keep = " and ".join(f"{name}*dt < 2" for name in names)
    bound = f"{names[0]} <" if len(names) == 1 else "below"
    return f"keep {keep} ({bound} {2 / dt:g}{unit} at dt = {dt:g} s) or sample faster"


def euler_stability(gains: FirstOrderGains, dt):
    """Explicit Euler's error map ``r_{k+1} - tau_e = (1 - K dt)(r_k - tau_e)``: its pole
    ``1 - K dt`` (:func:`pole_stability`)."""
    return pole_stability([gains.K], dt)


def euler_poles(gains: FirstOrderGains, dt):
    """The error map's pole ``1 - K dt`` (``(..., 1)``, complex)."""
    return rate_poles([gains.K], dt)


def euler_advice(dt: float) -> str:
    return pole_advice(["K"], dt)


def default_gains(n: int, dt: float) -> FirstOrderGains:
    """The paper's K_O = 25 per joint, lowered to ``1 / dt`` where the sample period is too
    long for it (explicit Euler rings above ``K dt = 1``)."""
    import numpy as np

    return FirstOrderGains(K=np.full(n, min(25.0, 1.0 / dt)))
