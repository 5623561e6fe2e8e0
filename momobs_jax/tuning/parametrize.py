"""The tuner's parameters: log-gains, or parameters that satisfy Theorem 1 by construction.

Under ``constraint="certificate"`` (the default of ``momobs tune``) and ``"none"`` the
parameters are the log-gains, ``gain = exp(theta)`` (steps are multiplicative: gains span 1
to 1e4); what a step may reach is decided by :mod:`momobs_jax.tuning.feasible` (certified,
Euler-stable), not by the parametrisation.

Under ``constraint="theorem1"`` every inequality of the Appendix is a lower bound on one
gain given the earlier ones (``momobs_jax.bound_T1`` ... ``bound_S2``), so the gains are
built in the order
``T1 -> T2 -> S1 -> S2``:

    gain = floor(bound) + exp(theta),   floor(b) = max(b, 0) (1 + 1e-3) + 1e-3 * unit

``exp`` makes steps multiplicative (gains span 1 to 1e4) and keeps ``gain > floor > bound``
strictly, whatever ``theta``: no optax step can leave the feasible set. The first-order
gain is ``K = exp(theta)`` (Theorem 1 does not constrain it).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from momobs_jax.observers.gains import FirstOrderGains, SOSMGains, SOSMLGains
from momobs_jax.observers.registry import observer_spec
from momobs_jax.theory.theorem1 import bound_S1, bound_S2, bound_T1, bound_T2

_REL, _ABS = 1e-3, 1e-3
#: what constrains the tuner's gains: the SDP certificate of :func:`momobs_jax.certify`
#: (checked after every step), Theorem 1 (by this parametrisation), or nothing but explicit
#: Euler's stability (the price-of-guarantee curve's reference)
CONSTRAINTS = ("certificate", "theorem1", "none")


class FOParams(NamedTuple):
    K: jnp.ndarray


class SOSMParams(NamedTuple):
    """Raw parameters of :class:`momobs_jax.SOSMGains`, fields in its order."""

    S: jnp.ndarray
    T: jnp.ndarray


class SOSMLParams(NamedTuple):
    """Raw parameters of :class:`momobs_jax.SOSMLGains`, fields in its order (S1, T1, S2,
    T2); the gains are built T1 -> T2 -> S1 -> S2 (each bound needs the earlier ones)."""

    S1: jnp.ndarray
    T1: jnp.ndarray
    S2: jnp.ndarray
    T2: jnp.ndarray


def _floor(bound):
    return jnp.maximum(bound, 0.0) * (1 + _REL) + _ABS


def _raw(gain, floor):
    """Inverse of ``floor + exp(raw)``. A gain at or below its floor (infeasible) maps to
    ``1.25 floor``: not onto the boundary, where later bounds (S2's, through
    ``1 / (p1 - p2)``) blow up."""
    return jnp.log(jnp.where(gain > floor, gain - floor, 0.25 * floor))


#: parameter type -> gain type (fields in the same order); a user-registered observer's
#: parameter type is made on first use (:func:`params_type`)
GAINS: dict[type, type] = {FOParams: FirstOrderGains, SOSMParams: SOSMGains,
                           SOSMLParams: SOSMLGains}  # fmt: skip


def params_type(gains_type: type) -> type:
    """The parameter type of a gain type: a ``NamedTuple`` of the same fields (log-gains)."""
    for known, g in GAINS.items():
        if g is gains_type:
            return known
    made: type = NamedTuple(  # type: ignore[misc]
        f"{gains_type.__name__}Params", [(f, Any) for f in gains_type._fields]
    )
    GAINS[made] = gains_type
    return made


def check_constraint(constraint) -> None:
    if constraint not in CONSTRAINTS:
        raise ValueError(f"constraint must be one of {CONSTRAINTS}, got {constraint!r}")


def to_gains(params, delta, constraint: str = "theorem1"):
    """The gains of ``params`` (any of the three parameter types) for ``delta``: the log-gains'
    exponentials (``constraint`` ``"certificate"``, ``"none"``, and always the first-order
    gain), or Theorem 1's construction (``"theorem1"``)."""
    if type(params) not in GAINS:
        raise TypeError(f"unknown parameter type {type(params).__name__}")
    if constraint != "theorem1" or isinstance(params, FOParams):
        # numpy in, numpy out (the feasibility checks run on the host, eagerly)
        exp = np.exp if all(isinstance(x, np.ndarray) for x in params) else jnp.exp
        return GAINS[type(params)](*(exp(x) for x in params))
    if isinstance(params, SOSMParams):
        T = _floor(bound_T1(delta)) + jnp.exp(params.T)
        S = _floor(bound_S1(T, jnp.zeros_like(T), delta, sosm=True)) + jnp.exp(params.S)
        return SOSMGains(S=S, T=T)
    if isinstance(params, SOSMLParams):
        T1 = _floor(bound_T1(delta)) + jnp.exp(params.T1)
        T2 = _floor(bound_T2(delta)) + jnp.exp(params.T2)
        S1 = _floor(bound_S1(T1, T2, delta)) + jnp.exp(params.S1)
        S2 = _floor(bound_S2(T1, T2, S1, delta)) + jnp.exp(params.S2)
        return SOSMLGains(S1=S1, T1=T1, S2=S2, T2=T2)
    raise TypeError(f"unknown parameter type {type(params).__name__}")  # pragma: no cover


def from_gains(gains, delta, n: int, constraint: str = "theorem1"):
    """Parameters whose gains are ``gains`` (each broadcast to ``(n,)``); under
    ``"theorem1"``, where a gain violates its bound, the nearest feasible gain above it
    (projection onto the set)."""
    b = lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.result_type(float)), (n,))  # noqa: E731
    spec = observer_spec(gains)  # TypeError naming the known gain types
    kind = spec.name
    if kind == "FO" or constraint != "theorem1":
        return params_type(spec.gains)(*(jnp.log(b(x)) for x in gains))
    if kind == "SOSM":
        fT = _floor(bound_T1(delta))
        rT = _raw(b(gains.T), fT)
        T = fT + jnp.exp(rT)
        fS = _floor(bound_S1(T, jnp.zeros_like(T), delta, sosm=True))
        return SOSMParams(S=_raw(b(gains.S), fS), T=rT)
    if kind == "SOSML":
        f1 = _floor(bound_T1(delta))
        r1 = _raw(b(gains.T1), f1)
        T1 = f1 + jnp.exp(r1)
        f2 = _floor(bound_T2(delta))
        r2 = _raw(b(gains.T2), f2)
        T2 = f2 + jnp.exp(r2)
        f3 = _floor(bound_S1(T1, T2, delta))
        r3 = _raw(b(gains.S1), f3)
        S1 = f3 + jnp.exp(r3)
        f4 = _floor(bound_S2(T1, T2, S1, delta))
        return SOSMLParams(S1=r3, T1=r1, S2=_raw(b(gains.S2), f4), T2=r2)
    raise ValueError(
        f"constraint = 'theorem1' needs gains Theorem 1 covers (SOSM, SOSML), not {kind}; use "
        "constraint = 'certificate' or 'none'"
    )
