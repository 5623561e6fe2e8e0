r"""Theorem 1 of the paper's Appendix (from Moreno & Osorio's SOSML analysis) as code.

The SOSML error dynamics (8) is the inclusion (13)-(14) with ``x1 = p~``, ``x2 = sigma -
tau_e`` and, per joint, ``k1 = T1, k2 = T2, k3 = S1, k4 = S2``:

    x1' = -k1 |x1|^1/2 sgn x1 - k2 x1 + x2 + rho1,     |rho1| <= d1 |x1|^1/2 + d3 |x1|
    x2' = -k3 sgn x1 - k4 x1 + rho2,                     |rho2| <= d2 + d4 |x1|

with ``rho2 = -tau_e'`` plus model error: a Lipschitz bound ``L`` of ``tau_e`` gives ``d2 >= L``.
The origin is reached in finite time if (printed inequalities, numbered in order):

    (1) k1 > 2 max(d1, sqrt d2)
    (2) k2 > 3/8 d3 + 1/4 sqrt(9/4 d3^2 + 8 d4)
    (3) k3 > k1 (d1 k1 + 1/8 d1^2 + d2) / (2 (1/2 k1 - d1))
    (4) k4 > k1 [p2 (2 k2^2 - 3/2 d2 k2 - d4) + (5/2 k2^2 + 3/2 d3 k2 + d4) p1]
             / (2 (p1 - p2)(1/2 k1 - d1))  -  1/2 k2^2
    (5) k2 > 2 d3
    (6) k4 > k2 (k2 (k2 + 3 d3) + 1/2 d3^2 + d4) / p3
    (7) k3 > (k2 d1 + 1/2 k1 d3)^2 / (2 k2 p3)
             + (d2 k2 + 3/2 d1 k1 k2 - 2 k1^2 k2 + 1/2 d3 k1^2) / p3

    p1 = k1 (1/4 k1^2 - d2) + (1/4 k1 - d1)(2 k3 + 1/2 k1^2)
    p2 = 1/2 k1 (k1 + 1/2 d1)^2,     p3 = k2 - 2 d3

and every denominator positive: ``1/2 k1 - d1 > 0``, ``p1 - p2 > 0``, ``p3 > 0``.

With ``d = 0``: ``p1 - p2 = (k1 / 2)(k3 - k1^2 / 4)``, so the conditions need
``S1 > T1^2 / 4`` (``T1 < 2 sqrt S1``), and (6) becomes ``S2 > T2^2``: a critically damped
linear part (``S2 = T2^2 / 4``, the paper's choice) never satisfies the printed (6). The
paper's set 1 (S1 = 80, T1 = 17.9 > 2 sqrt 80 = 17.889) sits just outside; with
``d2 = L``, ``p1 - p2 = k1 (k3/2 - k1^2/8 - L)`` is negative for every L >= 0. Set 2
(S1 = 20, T1 = 8.9) has ``p1 > p2`` only for L < 0.1 N·m/s. Both sets (and any critically
damped SOSML) fail (6) for every L, and the SOSM sets (T = 2.5 sqrt S) fail ``p1 > p2``: none
of the paper's gains satisfies the printed (sufficient, conservative) conditions for any L
(``tests/test_theorem1.py``).

**SOSM limit** (``k2 = k4 = 0``, the STA, as the Appendix says): the limits of the printed
expressions, without dividing by zero. Taking ``d3 = d4 = 0`` (no perturbation growing with
``|x1|``, which the STA cannot reject),

    (2) -> 0 > 0, (5) -> 0 > 0, (6) -> 0 > 0, (4) -> 0 > 0,  p3 -> 0:  vanish (margin 0)
    (7) -> k3 > 1/2 d1^2 + d2 + 3/2 d1 k1 - 2 k1^2
    (1), (3), 1/2 k1 - d1 > 0, p1 - p2 > 0: unchanged.

In general (any ``d``) the limit margins are ``(2): -(3/8 d3 + 1/4 sqrt(9/4 d3^2 + 8 d4))``,
``(4): -k1 d4 / (2 (1/2 k1 - d1))``, ``(5) = p3: -2 d3``, ``(6): -d4`` (``0`` if ``d3 > 0``) and
``(7)`` as above (``-inf`` bound if ``d3 > 0``, where ``p3 < 0`` already fails). For the SOSM
``.ok`` asks (2), (4), (5), (6) and ``p3`` to be ``>= 0`` (true iff ``d3 = d4 = 0``) and the
others ``> 0``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from momobs_jax._gains import SOSMGains, SOSMLGains


class Delta(NamedTuple):
    """Perturbation bounds of Theorem 1, each a scalar or ``(n,)`` (>= 0)."""

    d1: float | jnp.ndarray = 0.0
    d2: float | jnp.ndarray = 0.0
    d3: float | jnp.ndarray = 0.0
    d4: float | jnp.ndarray = 0.0


class Theorem1Margins(NamedTuple):
    """Signed margins ``lhs - rhs`` (> 0: satisfied), each ``(n,)`` (or the gains' shape)."""

    ineq1: jnp.ndarray
    ineq2: jnp.ndarray
    ineq3: jnp.ndarray
    ineq4: jnp.ndarray
    ineq5: jnp.ndarray
    ineq6: jnp.ndarray
    ineq7: jnp.ndarray
    half_k1_minus_d1: jnp.ndarray  # denominator of (3) and (4)
    p1_minus_p2: jnp.ndarray  # denominator of (4)
    p3: jnp.ndarray  # denominator of (6) and (7)
    ok: jnp.ndarray  # bool, every condition holds


def as_delta(delta) -> Delta:
    """A ``Delta`` from a ``Delta``, a 4-sequence or a ``(4, ...)`` array."""
    if isinstance(delta, Delta):
        return delta
    parts = tuple(delta)
    if len(parts) != 4:
        raise ValueError(f"delta must hold 4 bounds (d1, d2, d3, d4), got {len(parts)}")
    return Delta(*parts)


def _p(k1, k3, d):
    p1 = k1 * (k1**2 / 4 - d.d2) + (k1 / 4 - d.d1) * (2 * k3 + k1**2 / 2)
    p2 = 0.5 * k1 * (k1 + 0.5 * d.d1) ** 2
    return p1, p2


def _num4(k2, p1, p2, d):
    """The bracket of inequality (4)."""
    return p2 * (2 * k2**2 - 1.5 * d.d2 * k2 - d.d4) + (2.5 * k2**2 + 1.5 * d.d3 * k2 + d.d4) * p1


def theorem1(gains: SOSMLGains | SOSMGains, delta) -> Theorem1Margins:
    """Margins of every Appendix inequality and required-positive denominator, per joint.

    Pure, ``jit``/``vmap``/``grad``-able; margins are never clipped. See the module
    docstring for the inequalities and the SOSM limit.

    Args:
      gains: ``SOSMLGains`` (``k1..k4 = T1, T2, S1, S2``) or ``SOSMGains`` (``k1 = T``,
        ``k3 = S``, the STA limit).
      delta: ``(d1, d2, d3, d4)``, each a scalar or ``(n,)``, >= 0.

    Returns:
      :class:`Theorem1Margins`; ``.ok`` is a boolean per joint.

    Example:
      >>> import momobs_jax as mo
      >>> bool(mo.theorem1(mo.SOSMLGains(80., 17.0, 1600., 80.), (0., 0., 0., 0.)).ok)
      True
    """
    d = Delta(*(jnp.asarray(x) for x in as_delta(delta)))
    sosm = isinstance(gains, SOSMGains)
    if sosm:
        k1, k3 = jnp.asarray(gains.T), jnp.asarray(gains.S)
        k2 = k4 = jnp.zeros_like(k1)
    elif isinstance(gains, SOSMLGains):
        k1, k2, k3, k4 = (jnp.asarray(x) for x in (gains.T1, gains.T2, gains.S1, gains.S2))
    else:
        raise TypeError(f"theorem1 needs SOSMLGains or SOSMGains, got {type(gains).__name__}")
    den1 = k1 / 2 - d.d1
    p1, p2 = _p(k1, k3, d)
    den2 = p1 - p2
    p3 = k2 - 2 * d.d3
    m1 = k1 - 2 * jnp.maximum(d.d1, jnp.sqrt(d.d2))
    m2 = k2 - (3 / 8 * d.d3 + 0.25 * jnp.sqrt(9 / 4 * d.d3**2 + 8 * d.d4))
    m3 = k3 - k1 * (d.d1 * k1 + d.d1**2 / 8 + d.d2) / (2 * den1)
    m5 = p3
    if sosm:
        # limits k2, k4 -> 0 (module docstring)
        m4 = -k1 * d.d4 / (2 * den1)
        m6 = jnp.where(d.d3 > 0, 0.0, -d.d4)
        lim7 = d.d1**2 / 2 + d.d2 + 1.5 * d.d1 * k1 - 2 * k1**2
        m7 = k3 - jnp.where(d.d3 > 0, -jnp.inf, lim7)
        strict = (m1, m3, m7, den1, den2)
        loose = (m2, m4, m5, m6, p3)
        ok = _all([m > 0 for m in strict] + [m >= 0 for m in loose])
    else:
        m4 = k4 - (k1 * _num4(k2, p1, p2, d) / (2 * den2 * den1) - 0.5 * k2**2)
        m6 = k4 - k2 * (k2 * (k2 + 3 * d.d3) + 0.5 * d.d3**2 + d.d4) / p3
        m7 = k3 - (
            (k2 * d.d1 + 0.5 * k1 * d.d3) ** 2 / (2 * k2 * p3)
            + (d.d2 * k2 + 1.5 * d.d1 * k1 * k2 - 2 * k1**2 * k2 + 0.5 * d.d3 * k1**2) / p3
        )
        # a margin computed through a non-positive denominator is meaningless: not ok
        ok = _all([m > 0 for m in (m1, m2, m3, m4, m5, m6, m7, den1, den2, p3)])
    margins = (m1, m2, m3, m4, m5, m6, m7, den1, den2, p3, ok)
    shape = jnp.broadcast_shapes(*(jnp.shape(m) for m in margins))
    return Theorem1Margins(*(jnp.broadcast_to(m, shape) for m in margins))


def _all(conditions):
    shape = jnp.broadcast_shapes(*(jnp.shape(c) for c in conditions))
    return jnp.all(jnp.stack([jnp.broadcast_to(c, shape) for c in conditions]), axis=0)


# --- lower bounds: each inequality as a bound on one gain given the earlier ones -------
# Order T1 (k1) -> T2 (k2) -> S1 (k3) -> S2 (k4). Used by the design helpers here and by
# the parametrisation in ``tuning/``.


def bound_T1(delta):
    """Lower bound on ``k1 = T1``: (1), and ``k1 > 4 d1`` so that ``p1 - p2`` grows with ``k3``
    (then ``p1 - p2 > 0`` is a lower bound on ``S1``; for ``d1 = 0`` this adds nothing)."""
    d = as_delta(delta)
    return jnp.maximum(2 * jnp.maximum(d.d1, jnp.sqrt(d.d2)), 4 * jnp.asarray(d.d1))


def bound_T2(delta):
    """Lower bound on ``k2 = T2``: (2) and (5)."""
    d = as_delta(delta)
    return jnp.maximum(
        3 / 8 * d.d3 + 0.25 * jnp.sqrt(9 / 4 * jnp.asarray(d.d3) ** 2 + 8 * d.d4),
        2 * jnp.asarray(d.d3),
    )


def bound_S1(T1, T2, delta, sosm: bool = False):
    """Lower bound on ``k3 = S1`` given ``T1`` (> bound_T1) and ``T2`` (> bound_T2): (3),
    (7) and ``p1 - p2 > 0`` (linear in ``k3`` with slope ``2 (k1/4 - d1) > 0``)."""
    d = as_delta(delta)
    k1, k2 = jnp.asarray(T1), jnp.asarray(T2)
    b3 = k1 * (d.d1 * k1 + d.d1**2 / 8 + d.d2) / (2 * (k1 / 2 - d.d1))
    # p1 - p2 = p1(k3 = 0) - p2 + 2 (k1/4 - d1) k3
    p1_0, p2 = _p(k1, jnp.zeros_like(k1), d)
    bp = (p2 - p1_0) / (2 * (k1 / 4 - d.d1))
    if sosm:
        b7 = d.d1**2 / 2 + d.d2 + 1.5 * d.d1 * k1 - 2 * k1**2
    else:
        p3 = k2 - 2 * d.d3
        b7 = (k2 * d.d1 + 0.5 * k1 * d.d3) ** 2 / (2 * k2 * p3) + (
            d.d2 * k2 + 1.5 * d.d1 * k1 * k2 - 2 * k1**2 * k2 + 0.5 * d.d3 * k1**2
        ) / p3
    return jnp.maximum(jnp.maximum(b3, bp), b7)


def bound_S2(T1, T2, S1, delta):
    """Lower bound on ``k4 = S2`` given the other three gains: (4) and (6)."""
    d = as_delta(delta)
    k1, k2, k3 = jnp.asarray(T1), jnp.asarray(T2), jnp.asarray(S1)
    p1, p2 = _p(k1, k3, d)
    b4 = k1 * _num4(k2, p1, p2, d) / (2 * (p1 - p2) * (k1 / 2 - d.d1)) - 0.5 * k2**2
    b6 = k2 * (k2 * (k2 + 3 * d.d3) + 0.5 * d.d3**2 + d.d4) / (k2 - 2 * d.d3)
    return jnp.maximum(b4, b6)
