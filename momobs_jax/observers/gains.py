"""Observer gains as pytrees (docs/api.md).

Each leaf is a scalar (the same gain for every joint) or an ``(n,)`` vector (one gain per
joint). A leading batch axis on every leaf is a batch of gain sets for ``jax.vmap``:
``jax.vmap(observe, in_axes=(0, None, None))(batched_gains, inputs, dt)``.
Units follow the paper: ``K``, ``T``, ``T1``, ``T2`` in Hz (1/s) scaled by the square root
of the momentum for ``T``/``T1``; ``S``, ``S1``, ``S2`` in Hz² (see eqs. 5, 7 and 10).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import NamedTuple, Protocol, runtime_checkable

import jax.numpy as jnp

from momobs_jax._types import GainLeaf


class FirstOrderGains(NamedTuple):
    """Gain of the first-order momentum observer, eqs. (5)-(6): ``r' = K (tau_e - r)``."""

    K: GainLeaf


class SOSMGains(NamedTuple):
    """Gains of the super-twisting (SOSM) momentum observer, eq. (7).

    ``S`` is the slope of the estimate (integral gain), ``T`` the gain of the
    ``|p~|^1/2 sgn(p~)`` term (proportional gain). Paper heuristic: ``T = 1.6 sqrt(S)``.
    """

    S: GainLeaf
    T: GainLeaf


class SOSMLGains(NamedTuple):
    """Gains of the SOSML momentum observer, eq. (10): the SOSM plus linear terms.

    ``S1``, ``T1`` are the nonlinear (sliding-mode) gains, ``S2``, ``T2`` the linear ones;
    critical damping of the linear part is ``S2 = T2**2 / 4``.
    """

    S1: GainLeaf
    T1: GainLeaf
    S2: GainLeaf
    T2: GainLeaf


class FilteredFOGains(NamedTuple):
    """Gains of the filtered first-order observer: the FO (``K``, 1/s) followed by a
    first-order low-pass of bandwidth ``W`` (1/s), Orocos KDL's ChainExternalWrenchEstimator
    structure: ``tau^ / tau_e = K W / ((s + K)(s + W))``."""

    K: GainLeaf
    W: GainLeaf


class SecondOrderGains(NamedTuple):
    """Gains of the second-order momentum observer: ``r' = K1 (K2 (p - p^) - r)``, so that
    ``r / tau_e = K1 K2 / (s^2 + K1 s + K1 K2)`` (``K1``, ``K2`` in 1/s; natural frequency
    ``sqrt(K1 K2)``, damping ``sqrt(K1 / K2) / 2``: critical at ``K1 = 4 K2``)."""

    K1: GainLeaf
    K2: GainLeaf


class DOBGains(NamedTuple):
    """Cut-off ``G`` (rad/s) of the disturbance observer's first-order Q filter:
    ``tau^ = G / (s + G) (p' - tau - beta)``."""

    G: GainLeaf


class ESOGains(NamedTuple):
    """Bandwidth of the linear extended-state observer (Gao's parametrisation): observer
    gains ``l1 = 2 W0``, ``l2 = W0²`` (``W0`` in rad/s), so ``tau^ / tau_e = W0² / (s + W0)²``."""

    W0: GainLeaf


class KalmanGains(NamedTuple):
    """Noise levels of the Kalman-filter momentum observer (docs/observers.md): ``Q``, the
    intensity of ``tau_e``'s random walk, (N·m)²/s; ``R``, the variance of each momentum
    sample, (N·m·s)² (N·s for a slide joint)."""

    Q: GainLeaf
    R: GainLeaf


class SteadyKalmanGains(NamedTuple):
    """The steady-state Kalman filter's fixed gains: ``L1`` (dimensionless) on the momentum,
    ``L2`` (1/s) on ``tau_e`` (:func:`momobs_jax.steady_kalman_gains` from ``Q``, ``R``)."""

    L1: GainLeaf
    L2: GainLeaf


@runtime_checkable
class GainPytree(Protocol):
    """What a gain pytree is: a ``NamedTuple`` of gain leaves (a user-registered observer's,
    :func:`momobs_jax.register_observer`)."""

    _fields: tuple[str, ...]

    def _asdict(self) -> dict: ...

    def __iter__(self) -> Iterator: ...


#: a gain pytree: one of the built-in types above or a user-registered one; the registry
#: (:mod:`momobs_jax.observers.registry`) says which observer runs it
Gains = (
    FirstOrderGains
    | SOSMGains
    | SOSMLGains
    | FilteredFOGains
    | SecondOrderGains
    | DOBGains
    | ESOGains
    | KalmanGains
    | SteadyKalmanGains
    | GainPytree
)

#: The paper's parameter sets of Fig. 5 (m = 1 kg), as ``{set: {kind: gains}}``.
PAPER_GAINS = {
    1: {
        "FO": FirstOrderGains(K=25.0),
        "SOSM": SOSMGains(S=80.0, T=22.4),
        "SOSML": SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0),
    },
    2: {
        "FO": FirstOrderGains(K=5.0),
        "SOSM": SOSMGains(S=20.0, T=11.2),
        "SOSML": SOSMLGains(S1=20.0, T1=8.9, S2=64.0, T2=16.0),
    },
}


def as_sosml(gains: SOSMGains | SOSMLGains) -> SOSMLGains:
    """The SOSM as the SOSML with zero linear gains (eq. 7 is eq. 10 with S2 = T2 = 0)."""
    if isinstance(gains, SOSMLGains):
        return gains
    zero = jnp.zeros_like(gains.S)
    return SOSMLGains(S1=gains.S, T1=gains.T, S2=zero, T2=zero)


def critically_damped(T2) -> tuple:
    """``(S2, T2)`` with ``s^2 + T2 s + S2 = (s + T2/2)^2`` (paper, section IV-B)."""
    return jnp.asarray(T2) ** 2 / 4.0, T2
