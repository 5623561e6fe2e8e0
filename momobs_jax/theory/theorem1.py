r"""Theorem 1 of the paper's Appendix (from Moreno & Osorio's SOSML analysis) as code.

The SOSML error dynamics (8) is the inclusion (13)-(14) with ``x1 = p~``, ``x2 = sigma -
tau_e`` and, per joint, ``k1 = T1, k2 = T2, k3 = S1, k4 = S2``:

    x1' = -k1 |x1|^1/2 sgn x1 - k2 x1 + x2 + rho1,     |rho1| <= d1 |x1|^1/2 + d3 |x1|
    x2' = -k3 sgn x1 - k4 x1 + rho2,                     |rho2| <= d2 + d4 |x1|

with ``rho2 = -tau_e'`` plus model error: a Lipschitz bound ``L`` of ``tau_e`` gives ``d2 >= L``.

**Units.** With ``x1 = p~`` in ``X`` (N·s for a slide joint, N·m·s for a hinge) and time in s:

    k1 = T1, d1:  X^1/2 / s        k2 = T2, d3:  1 / s
    k3 = S1, d2:  X / s^2          k4 = S2, d4:  1 / s^2

(``x2`` and ``tau_e`` are in X/s, i.e. N or N·m). The origin is reached in finite time if
(the Appendix's inequalities, numbered in order):

    (1) k1 > 2 max(d1, sqrt d2)
    (2) k2 > 3/8 d3 + 1/4 sqrt(9/4 d3^2 + 8 d4)
    (3) k3 > k1 (d1 k1 + 1/8 d1^2 + d2) / (2 (1/2 k1 - d1))
    (4) k4 > k1 [p2 (2 k2^2 - 3/2 d3 k2 - d4) + (5/2 k2^2 + 3/2 d3 k2 + d4) p1]
             / (2 (p1 - p2)(1/2 k1 - d1))  -  1/2 k2^2
    (5) k2 > 2 d3
    (6) k4 > k2 (k2 (k2 + 3 d3) + 1/2 d3^2 + d4) / p3
    (7) k3 > (k2 d1 + 1/2 k1 d3)^2 / (2 k2 p3)
             + (d2 k2 + 3/2 d1 k1 k2 - 2 k1^2 k2 + 1/2 d3 k1^2) / p3

    p1 = k1 (1/4 k1^2 - d2) + (1/4 k1 - d1)(2 k3 + 1/2 k1^2)      [X^3/2 / s^3]
    p2 = 1/2 k1 (k1 + 1/2 d1)^2,     p3 = k2 - 2 d3               [X^3/2 / s^3], [1/s]

and every denominator positive: ``1/2 k1 - d1 > 0``, ``p1 - p2 > 0``, ``p3 > 0``.

**The correction (``form="consistent"``, the default).** The paper prints the first bracket
of (4) as ``2 k2^2 - 3/2 d2 k2 - d4``. Every other term of every inequality is
dimensionally consistent under the units above, but ``d2 k2`` is X/s^3 beside ``k2^2`` and
``d4`` in 1/s^2, and the twin term of the same numerator is ``+3/2 d3 k2``: the source has
``d3`` there, as written above. Two checks that do not depend on reading the source: each
margin of the consistent form is homogeneous under a change of time unit (``k1, k2, d1,
d3`` divided by ``c``; ``k3, k4, d2, d4`` by ``c^2``) and of the unit of ``p~`` (``k1, d1``
times ``sqrt a``; ``k3, d2`` times ``a``), so its verdict never depends on the units one
writes the gains in; the printed form's verdict does (26 of 10^4 random cases near the
feasibility boundary flip when time is counted in tenths of a second, 30-45 under random
rescalings; ``tests/theory/test_theorem1.py``). ``form="printed"`` evaluates the text as printed,
for comparison only.

**Which inequality binds.** With ``d = 0``: ``p1 - p2 = (k1 / 2)(k3 - k1^2 / 4)``, so the
conditions need ``S1 > T1^2 / 4`` (``T1 < 2 sqrt S1``); (3) and (7) hold for any positive
gains; for the linear gains it is (4) that binds, not (6): (4) reads ``k4 > k2^2 (2 p2 +
5/2 p1) / (p1 - p2) - 1/2 k2^2 > 2 k2^2``, above (6)'s ``k2^2``. A critically damped linear
part (``S2 = T2^2 / 4``, the paper's choice) is therefore far outside. With ``d2 = L > 0``
(the tuning problems' case) ``p1 - p2 = k1 (k3/2 - k1^2/8 - L)`` (``d1 = 0``), so ``S1 >
T1^2/4 + 2 L``, and the bound of (4) grows like ``1 / (p1 - p2)`` near that edge. The
paper's set 1 (S1 = 80, T1 = 17.9 > 2 sqrt 80 = 17.889) sits just outside ``p1 > p2`` for
every ``L >= 0``; set 2 (S1 = 20, T1 = 8.9) has ``p1 > p2`` only for ``L < 0.1`` N/s; both
fail (4) and (6) for every L; the SOSM sets (T = 2.5 sqrt S) fail ``p1 > p2``. None of the
paper's gains satisfies these (sufficient, conservative) conditions, in either form.
(7) never binds: (1) and (5) give ``d1 < k1/2``, ``d2 < k1^2/4``, ``d3 < k2/2``, so ``p3``
times its right-hand side is below ``(9/32 - 3/4) k1^2 k2 < 0``. (6) binds over (4) only
where ``d3`` is large (``tests/theory/test_theorem1.py`` has such a case).

**SOSM limit** (``k2 = k4 = 0``, the STA, as the Appendix says): the limits of the
expressions, without dividing by zero. Taking ``d3 = d4 = 0`` (no perturbation growing with
``|x1|``, which the STA cannot reject),

    (2) -> 0 > 0, (5) -> 0 > 0, (6) -> 0 > 0, (4) -> 0 > 0,  p3 -> 0:  vanish (margin 0)
    (7) -> k3 > 1/2 d1^2 + d2 + 3/2 d1 k1 - 2 k1^2
    (1), (3), 1/2 k1 - d1 > 0, p1 - p2 > 0: unchanged.

In general (any ``d``) the limit margins are ``(2): -(3/8 d3 + 1/4 sqrt(9/4 d3^2 + 8 d4))``,
``(4): -k1 d4 / (2 (1/2 k1 - d1))`` (both forms: the ``d2``/``d3`` term vanishes with
``k2``), ``(5) = p3: -2 d3``, ``(6): -d4`` (``0`` if ``d3 > 0``) and ``(7)`` as above (``-inf``
bound if ``d3 > 0``, where ``p3 < 0`` already fails). For the SOSM ``.ok`` asks (2), (4), (5),
(6) and ``p3`` to be ``>= 0`` (true iff ``d3 = d4 = 0``) and the others ``> 0``.

The theorem is one fixed Lyapunov function's sufficient condition;
:func:`momobs_jax.certify` searches the Lyapunov function instead and certifies far more.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from momobs_jax._checks import check_positive, is_concrete
from momobs_jax._types import Validated
from momobs_jax.observers.gains import SOSMGains, SOSMLGains
from momobs_jax.observers.registry import appendix_names

FORMS = ("consistent", "printed")


class Delta(NamedTuple):
    """Perturbation bounds of Theorem 1, each a scalar or ``(n,)`` (>= 0); units in the
    module docstring (``d1``: X^1/2/s, ``d2``: X/s^2, ``d3``: 1/s, ``d4``: 1/s^2)."""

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
    """A ``Delta`` from a ``Delta``, a 4-sequence or a ``(4, ...)`` array; concrete bounds
    must be finite and >= 0 (``ValueError`` naming the bound otherwise)."""
    if isinstance(delta, Delta):
        parts = tuple(delta)
    else:
        try:
            parts = tuple(delta)
        except TypeError:
            raise TypeError(
                f"delta must be (d1, d2, d3, d4) or a Delta, got {type(delta).__name__}"
            ) from None
        if len(parts) != 4:
            raise ValueError(f"delta must hold 4 bounds (d1, d2, d3, d4), got {len(parts)}")
    for name, x in zip(Delta._fields, parts, strict=True):
        if is_concrete(x):
            a = np.asarray(x, dtype=float)
            if not np.all(np.isfinite(a)) or np.any(a < 0):
                raise ValueError(f"delta.{name} must be finite and >= 0, got {a!r}")
    return Delta(*parts)


def _check_form(form: Validated[str]) -> None:
    if form not in FORMS:
        raise ValueError(
            f"form must be one of {FORMS} ('consistent' is the corrected one), got {form!r}"
        )


def _p(k1, k3, d):
    p1 = k1 * (k1**2 / 4 - d.d2) + (k1 / 4 - d.d1) * (2 * k3 + k1**2 / 2)
    p2 = 0.5 * k1 * (k1 + 0.5 * d.d1) ** 2
    return p1, p2


def _num4(k2, p1, p2, d, form):
    """The bracket of inequality (4); ``form="printed"`` has ``d2`` where the consistent
    form has ``d3`` (module docstring)."""
    d_mid = d.d3 if form == "consistent" else d.d2
    return p2 * (2 * k2**2 - 1.5 * d_mid * k2 - d.d4) + (2.5 * k2**2 + 1.5 * d.d3 * k2 + d.d4) * p1


def _b4(k1, k2, p1, p2, d, form):
    """The right-hand side of (4)."""
    return k1 * _num4(k2, p1, p2, d, form) / (2 * (p1 - p2) * (k1 / 2 - d.d1)) - 0.5 * k2**2


def _b6(k2, d):
    """The right-hand side of (6)."""
    return k2 * (k2 * (k2 + 3 * d.d3) + 0.5 * d.d3**2 + d.d4) / (k2 - 2 * d.d3)


def _b7(k1, k2, d):
    """The right-hand side of (7)."""
    p3 = k2 - 2 * d.d3
    return (k2 * d.d1 + 0.5 * k1 * d.d3) ** 2 / (2 * k2 * p3) + (
        d.d2 * k2 + 1.5 * d.d1 * k1 * k2 - 2 * k1**2 * k2 + 0.5 * d.d3 * k1**2
    ) / p3


def _b7_sosm(k1, d):
    """The limit ``k2 -> 0`` of the right-hand side of (7) (``d3 = 0``)."""
    return d.d1**2 / 2 + d.d2 + 1.5 * d.d1 * k1 - 2 * k1**2


def _b3(k1, d):
    """The right-hand side of (3)."""
    return k1 * (d.d1 * k1 + d.d1**2 / 8 + d.d2) / (2 * (k1 / 2 - d.d1))


def theorem1(
    gains: Validated[SOSMLGains | SOSMGains], delta, form: Validated[str] = "consistent"
) -> Theorem1Margins:
    """Margins of every Appendix inequality and required-positive denominator, per joint.

    Pure, ``jit``/``vmap``/``grad``-able; margins are never clipped. See the module
    docstring for the inequalities, their units, the correction and the SOSM limit.

    Args:
      gains: ``SOSMLGains`` (``k1..k4 = T1, T2, S1, S2``) or ``SOSMGains`` (``k1 = T``,
        ``k3 = S``, the STA limit); concrete gains must be finite and > 0.
      delta: ``(d1, d2, d3, d4)``, each a scalar or ``(n,)``, finite and >= 0.
      form: ``"consistent"`` (default: the unit-consistent inequality (4)) or
        ``"printed"`` (the Appendix as printed, for comparison).

    Returns:
      :class:`Theorem1Margins`; ``.ok`` is a boolean per joint.

    Raises:
      ValueError: a concrete gain that is not finite and > 0, a bound that is negative or not
        finite, or an unknown ``form``.

    Example:
      >>> import momobs_jax as mo
      >>> bool(mo.theorem1(mo.SOSMLGains(80., 10.0, 1600., 80.), (0., 0., 0., 0.)).ok)
      False
      >>> bool(mo.theorem1(mo.SOSMLGains(80., 10.0, 7e4, 80.), (0., 0., 0., 0.)).ok)
      True

      The paper's set 1 sits just outside: at ``delta = 0``, ``p1 - p2 = (T1/2)(S1 - T1^2/4)``
      must be > 0, i.e. ``T1 < 2 sqrt(S1) = 17.889``, and its ``T1 = 17.9``:

      >>> m = mo.theorem1(mo.PAPER_GAINS[1]["SOSML"], (0.0, 0.0, 0.0, 0.0))
      >>> bool(m.ok), round(float(m.p1_minus_p2), 2), round(17.9 / 2 * (80 - 17.9**2 / 4), 2)
      (False, -0.92, -0.92)
    """
    _check_form(form)
    d = Delta(*(jnp.asarray(x) for x in as_delta(delta)))
    n1, n2, n3, n4 = appendix_names(gains, "theorem1")
    for name in gains._fields:
        check_positive(f"gains.{name}", getattr(gains, name))
    k1, k3 = jnp.asarray(getattr(gains, n1)), jnp.asarray(getattr(gains, n3))
    sosm = n2 is None  # the SOSM: the limits k2, k4 -> 0 (module docstring)
    k2, k4 = (jnp.zeros_like(k1) if n is None else jnp.asarray(getattr(gains, n)) for n in (n2, n4))
    den1 = k1 / 2 - d.d1
    p1, p2 = _p(k1, k3, d)
    den2 = p1 - p2
    p3 = k2 - 2 * d.d3
    m1 = k1 - _b1(d)
    m2 = k2 - (3 / 8 * d.d3 + 0.25 * jnp.sqrt(9 / 4 * d.d3**2 + 8 * d.d4))
    m3 = k3 - _b3(k1, d)
    m5 = p3
    if sosm:
        # limits k2, k4 -> 0 (module docstring)
        m4 = -k1 * d.d4 / (2 * den1)
        m6 = jnp.where(d.d3 > 0, 0.0, -d.d4)
        m7 = k3 - jnp.where(d.d3 > 0, -jnp.inf, _b7_sosm(k1, d))
        strict = (m1, m3, m7, den1, den2)
        loose = (m2, m4, m5, m6, p3)
        ok = _all([m > 0 for m in strict] + [m >= 0 for m in loose])
    else:
        m4 = k4 - _b4(k1, k2, p1, p2, d, form)
        m6 = k4 - _b6(k2, d)
        m7 = k3 - _b7(k1, k2, d)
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
# the parametrisation in ``tuning/``. Only S2's bound depends on the form.


def _b1(d):
    """The right-hand side of (1)."""
    return 2 * jnp.maximum(jnp.asarray(d.d1), jnp.sqrt(jnp.asarray(d.d2)))


def bound_T1(delta):
    """Lower bound on ``k1 = T1``: (1), and ``k1 > 4 d1`` so that ``p1 - p2`` grows with ``k3``
    (then ``p1 - p2 > 0`` is a lower bound on ``S1``; for ``d1 = 0`` this adds nothing)."""
    d = as_delta(delta)
    return jnp.maximum(_b1(d), 4 * jnp.asarray(d.d1))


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
    d = Delta(*(jnp.asarray(x) for x in as_delta(delta)))
    k1, k2 = jnp.asarray(T1), jnp.asarray(T2)
    # p1 - p2 = p1(k3 = 0) - p2 + 2 (k1/4 - d1) k3
    p1_0, p2 = _p(k1, jnp.zeros_like(k1), d)
    bp = (p2 - p1_0) / (2 * (k1 / 4 - d.d1))
    b7 = _b7_sosm(k1, d) if sosm else _b7(k1, k2, d)
    return jnp.maximum(jnp.maximum(_b3(k1, d), bp), b7)


def bound_S2(T1, T2, S1, delta, form: str = "consistent"):
    """Lower bound on ``k4 = S2`` given the other three gains: (4) (in ``form``) and (6)."""
    _check_form(form)
    d = Delta(*(jnp.asarray(x) for x in as_delta(delta)))
    k1, k2, k3 = jnp.asarray(T1), jnp.asarray(T2), jnp.asarray(S1)
    p1, p2 = _p(k1, k3, d)
    return jnp.maximum(_b4(k1, k2, p1, p2, d, form), _b6(k2, d))
