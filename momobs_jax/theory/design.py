"""Gain design helpers: perturbation bounds, the paper's heuristics, smallest feasible gains."""

from __future__ import annotations

import jax.numpy as jnp

from momobs_jax._checks import check_positive
from momobs_jax.observers.gains import SOSMGains, SOSMLGains
from momobs_jax.observers.stability import warn_unstable
from momobs_jax.theory.theorem1 import Delta, as_delta, bound_S1, bound_S2, bound_T1, bound_T2


def delta_from_lipschitz(L, *, model_error_rate=0.0, d1=0.0, d3=0.0, d4=0.0) -> Delta:
    """Theorem 1's bounds for a ``tau_e`` whose slope is at most ``L`` (N·m/s).

    ``rho2 = -tau_e'`` plus the rate of change of any model error in the momentum
    channel, so ``d2 = L + model_error_rate``. ``d1``, ``d3`` bound model errors growing with
    ``|p~|^1/2`` and ``|p~|`` in the ``p`` channel, ``d4`` the part of ``rho2`` growing with
    ``|p~|`` (docs/theory.md). Each may be a scalar or one value per joint.
    """
    for name, x in (
        ("L", L),
        ("model_error_rate", model_error_rate),
        ("d1", d1),
        ("d3", d3),
        ("d4", d4),
    ):
        if jnp.any(jnp.asarray(x) < 0):
            raise ValueError(f"{name} must be >= 0, got {x!r}")
    return Delta(d1=d1, d2=jnp.asarray(L) + model_error_rate, d3=d3, d4=d4)


def linear_gains_for_cutoff(cutoff):
    """``(S2, T2)`` of a critically damped linear part ``s^2 + T2 s + S2 = (s + a)^2`` whose
    -3 dB frequency equals ``cutoff`` (rad/s), i.e. that of a first-order observer with
    ``K_O = cutoff``: ``a = cutoff / sqrt(sqrt 2 - 1)``, ``T2 = 2 a``, ``S2 = a^2``.
    ``cutoff = 25`` gives ``T2 = 77.7, S2 = 1508``, close to the paper's (80, 1600)."""
    check_positive("cutoff", cutoff)
    a = jnp.asarray(cutoff) / jnp.sqrt(jnp.sqrt(2.0) - 1.0)
    return a**2, 2 * a


def paper_heuristic(S, cutoff=None, T_factor: float = 1.6):
    """The paper's starting point (section IV-B): ``T = 1.6 sqrt(S)``; with ``cutoff`` (rad/s),
    SOSML gains whose linear part is critically damped at that cut-off, else SOSM gains.
    ``S`` (S1) should exceed the Lipschitz bound of ``tau_e``."""
    check_positive("S", S)
    T = T_factor * jnp.sqrt(jnp.asarray(S))
    if cutoff is None:
        return SOSMGains(S=S, T=T)
    S2, T2 = linear_gains_for_cutoff(cutoff)
    return SOSMLGains(S1=S, T1=T, S2=S2, T2=T2)


def min_feasible_gains(
    delta,
    safety: float = 1.2,
    floor: float = 1.0,
    sosm: bool = False,
    form: str = "consistent",
    dt: float | None = None,
):
    """The smallest gains that satisfy Theorem 1 for ``delta``, times ``safety``.

    Built in the order ``T1 -> T2 -> S1 -> S2``: each gain is ``safety * max(bound, floor)``
    with its bound from the inequalities (in ``form``, the unit-consistent one by default)
    given the gains before it (``floor`` keeps gains positive where a bound is 0, e.g. for
    ``delta = 0``).

    Args:
      delta: ``(d1, d2, d3, d4)``.
      safety: > 1.
      floor: the smallest value any gain takes, > 0.
      sosm: SOSM gains (needs ``d3 = d4 = 0``).
      form: ``"consistent"`` or ``"printed"`` (see :func:`momobs_jax.theorem1`).
      dt: a sample period (s): if given, warn (``DiscretizationWarning``) where explicit Euler
        at ``dt`` diverges for the gains returned (Theorem 1 is a continuous-time statement,
        and its ``S2`` bound grows like ``T2^2``).
    """
    if not safety > 1:
        raise ValueError(f"safety must be > 1 (a factor on the lower bounds), got {safety!r}")
    check_positive("floor", floor)
    d = as_delta(delta)
    T1 = safety * jnp.maximum(bound_T1(d), floor)
    gains: SOSMGains | SOSMLGains
    if sosm:
        if jnp.any(jnp.asarray(d.d3) > 0) or jnp.any(jnp.asarray(d.d4) > 0):
            raise ValueError("the SOSM (no linear terms) needs d3 = d4 = 0; use SOSML gains")
        S = safety * jnp.maximum(bound_S1(T1, jnp.zeros_like(T1), d, sosm=True), floor)
        gains = SOSMGains(S=S, T=T1)
    else:
        T2 = safety * jnp.maximum(bound_T2(d), floor)
        S1 = safety * jnp.maximum(bound_S1(T1, T2, d), floor)
        S2 = safety * jnp.maximum(bound_S2(T1, T2, S1, d, form=form), floor)
        gains = SOSMLGains(S1=S1, T1=T1, S2=S2, T2=T2)
    if dt is not None:
        check_positive("dt", dt)
        warn_unstable(gains, dt)
    return gains
