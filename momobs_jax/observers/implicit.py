r"""The implicit (backward-Euler) discretisation of the SOSM and SOSML observers.

Explicit Euler (:mod:`momobs_jax.observers.sliding_mode`) evaluates the correction terms at the
*previous* error ``p~_k``; the switching term ``S1 sgn p~_k`` then overshoots every sample and
the estimate chatters with a band of 2-3 ``S1 dt``. The implicit discretisation evaluates them
at the *new* error, with ``sgn`` read as the set-valued sign ``Sgn`` (``Sgn 0 = [-1, 1]``),
as in Brogliato, Polyakov & Efimov, "The implicit discretization of the super-twisting
sliding-mode control algorithm", IEEE TAC 65(8), 2020, and Acary & Brogliato, "Implicit
Euler numerical scheme and chattering-free implementation of sliding mode systems", Systems
& Control Letters 59, 2010. With ``p~_k = p^_k - p_k`` (``p_k`` is measured at sample ``k``):

    p^_k    = p^_{k-1} + dt (tau_{k-1} + beta_{k-1} + sigma_k - T1 |p~_k|^1/2 sgn p~_k - T2 p~_k)
    sigma_k = sigma_{k-1} - dt (S1 s_k + S2 p~_k),      s_k in Sgn(p~_k)
    p^_0 = p_0,  sigma_0 = 0,   estimate tau^_e,k = sigma_k.

**The step, solved exactly.** Substituting ``sigma_k`` into the first line, the new error
``x = p~_k`` solves, per joint,

    a x + b |x|^1/2 sgn x + c s = w,   s in Sgn(x),
    a = 1 + dt T2 + dt^2 S2,  b = dt T1,  c = dt^2 S1,
    w = p^_{k-1} + dt (tau_{k-1} + beta_{k-1} + sigma_{k-1}) - p_k   (the predicted error).

The left side is a maximal monotone map of ``x`` (strictly increasing plus the sign's
graph), so the solution is unique: if ``|w| <= c`` then ``x = 0`` and ``s = w / c``; else
``sgn x = sgn w`` and ``r = |x|^1/2`` is the positive root of ``a r^2 + b r = |w| - c``,
``r = 2 (|w| - c) / (b + sqrt(b^2 + 4 a (|w| - c)))`` (the form without cancellation).
Then ``sigma_k = sigma_{k-1} - dt (S1 s + S2 x)`` and ``p^_k = p_k + x``.

**What it does.** Once ``x = 0`` (reached after finitely many samples), ``sigma_k =
sigma_{k-1} - w / dt``; on an explicit-Euler plant (``p_k = p_{k-1} + dt (tau + beta +
tau_e)_{k-1}``) that is ``sigma_k = tau_e,k-1`` exactly as long as ``|sigma_{k-1} -
tau_e,k-1| <= dt S1``: the estimate of a constant torque has no chattering at all, and a torque
whose slope stays below ``S1`` is tracked with a lag of exactly one sample. Every step is a
continuous, piecewise-smooth function of the inputs and gains, so gradients need no smoothing
(``smoothing`` is ignored here). For ``dt -> 0`` it converges to the same continuous-time
observer as explicit Euler. The SOSM is the case ``T2 = S2 = 0``.

``p_hat_dot`` is the backward difference ``(p^_k - p^_{k-1}) / dt`` (the step's own right-hand
side), so eq. (9) still reads the observer's momentum derivative.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from momobs_jax._types import JointVector
from momobs_jax.observers.estimate import Estimate
from momobs_jax.observers.gains import SOSMLGains
from momobs_jax.observers.inputs import ObserverInput
from momobs_jax.observers.nonlinearities import sqrt_sign

DISCRETIZATIONS = ("explicit", "implicit")


def check_discretization(discretization) -> None:
    """``discretization`` is configuration: ``"explicit"`` or ``"implicit"``."""
    if discretization not in DISCRETIZATIONS:
        raise ValueError(
            f"discretization must be 'explicit' (eqs. 7/10, explicit Euler) or 'implicit' "
            f"(backward Euler, chattering-free), got {discretization!r}"
        )


class ImplicitState(NamedTuple):
    p_hat: JointVector  # p^_{k-1}
    sigma: JointVector  # sigma_{k-1}
    drive: JointVector  # tau_{k-1} + beta_{k-1}


def init(gains: SOSMLGains, first: ObserverInput) -> ImplicitState:
    """State before sample 0 such that sample 0 gives ``p^_0 = p_0``, ``sigma_0 = 0``."""
    del gains
    zero = first.p * 0
    return ImplicitState(p_hat=first.p, sigma=zero, drive=zero)


def solve(w, a, b, c):
    """The unique ``(x, s)`` of ``a x + b |x|^1/2 sgn x + c s = w``, ``s in Sgn(x)``, for
    ``a, b, c > 0`` (module docstring); elementwise, finite derivatives everywhere."""
    excess = jnp.maximum(jnp.abs(w) - c, 0.0)
    r = 2 * excess / (b + jnp.sqrt(b * b + 4 * a * excess))
    inside = jnp.abs(w) <= c
    x = jnp.where(inside, 0.0, jnp.sign(w) * r * r)
    s = jnp.where(inside, w / c, jnp.sign(w))
    return x, s


def update(S1, T1, S2, T2, p_hat, sigma, drive, p, dt):
    """One implicit step on plain arrays (:func:`step`'s arithmetic):
    returns ``(p~_k, sigma_k, p^_k, p_hat_dot_k)`` from ``p^_{k-1}``, ``sigma_{k-1}``,
    ``drive = tau_{k-1} + beta_{k-1}`` and the measured ``p_k``."""
    w = p_hat + dt * (drive + sigma) - p
    # dt * (dt * g), not dt * dt * g: the same roundings whether dt is a float32 array (the
    # scan path) or a Python number (the fused kernel's literal)
    e, s = solve(w, 1 + dt * T2 + dt * (dt * S2), dt * T1, dt * (dt * S1))
    sigma = sigma - dt * (S1 * s + S2 * e)
    p_hat_dot = drive + sigma - T1 * sqrt_sign(e) - T2 * e
    return e, sigma, p + e, p_hat_dot


def step(gains: SOSMLGains, state: ImplicitState, x: ObserverInput, dt, eps=None):
    """Consume sample ``k``; return the next state and the estimate at ``k`` (``eps`` is
    ignored: the implicit step is continuous)."""
    del eps
    g = gains
    _, sigma, p_hat, p_hat_dot = update(
        g.S1, g.T1, g.S2, g.T2, state.p_hat, state.sigma, state.drive, x.p, dt
    )
    # the fused kernel steps (block, n) lanes on (1, n) rows: the state keeps the lanes' shape
    drive = jnp.broadcast_to(x.tau + x.beta, jnp.shape(sigma))
    new = ImplicitState(p_hat=p_hat, sigma=sigma, drive=drive)
    return new, Estimate(tau_ext=sigma, p_hat=p_hat, p_hat_dot=p_hat_dot)
