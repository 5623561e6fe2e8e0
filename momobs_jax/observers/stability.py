"""Is explicit Euler at sample period ``dt`` stable for these gains? (docs/observers.md)

Every observer here is its continuous-time law stepped by explicit Euler, and explicit
Euler of a stable system is stable only for small enough ``gain * dt``. Each observer states
its own map (``ObserverSpec.stability`` in :mod:`momobs_jax.observers.registry`, defined
beside its step); for the built-in ones:

- **First order** (eqs. 5-6): ``r_{k+1} - tau_e = (1 - K dt) (r_k - tau_e)``, so the error
  decays iff ``|1 - K dt| < 1``, i.e. ``0 < K dt < 2`` (it rings for ``K dt > 1``).
- **SOSML** (eq. 10), linear part: the error ``x = (p~, sigma - tau_e)`` evolves by
  ``x_{k+1} = (I + dt A) x_k`` with ``A = [[-T2, 1], [-S2, 0]]`` plus the nonlinear terms.
  ``I + dt A`` has the characteristic polynomial ``z^2 - (2 - a) z + (1 - a + b)`` with
  ``a = dt T2``, ``b = dt^2 S2``; Jury's test puts both roots inside the unit circle iff
  ``0 < b < a`` and ``b > 2a - 4`` (so ``dt T2 < 4`` at best; critically damped gains
  ``S2 = T2^2 / 4`` need ``T2 < 4 / dt``). Outside, the linear terms make ``|p~|``
  grow geometrically and no sliding-mode term can hold it: the estimate diverges.
- **Nonlinear part** (``T1 |p~|^1/2 sgn p~``, ``S1 sgn p~``): explicit Euler of the
  super-twisting algorithm never diverges for any positive ``T1``, ``S1``; it converges to a
  band, ``|p~| = O(dt^2)`` and ``|sigma - tau_e| = O(dt)``, of width growing with the gains
  (Levant 2003, "Higher-order sliding modes, differentiation and output-feedback
  control", sect. 6): each step moves ``sigma`` by ``dt S1`` from the switching term, and
  the estimate chatters by one to two of those peak to peak (measured: ``S1 = 1e5, 1e6``
  at 1 kHz chatter by 101 and 2002 N). That band is chattering, not instability: it is
  reported (``chatter = dt S1``), not flagged;
  the SOSM (``S2 = T2 = 0``, no linear part) is therefore always reported stable, and with
  ``S2 = 0 < T2`` only the ``p~`` eigenvalue ``1 - dt T2`` is checked.

:func:`discrete_stability` returns the spectral radius per joint; :func:`warn_unstable`
is the eager warning that ``observe``, ``observe_stats``, studies and tuning issue.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import numpy as np

from momobs_jax._checks import as_numbers, is_concrete
from momobs_jax.observers.registry import OBSERVERS, observer_spec


class DiscretizationWarning(UserWarning):
    """Gains for which the explicit-Euler observer diverges at this sample period."""


class DiscreteStability(NamedTuple):
    """Explicit Euler's stability, per joint (leaves broadcast from the gains).

    Attributes:
      radius: spectral radius of the linear error map (FO ``|1 - K dt|``, SOSML
        ``max |eig(I + dt A)|``); NaN where there is no linear part (the SOSM).
      margin: ``1 - radius`` (> 0: the error decays); NaN for the SOSM.
      ok: True where stable (always True for the SOSM, see the module notes).
      chatter: ``dt S1`` (SOSM: ``dt S``), the order of the estimate's chattering
        amplitude from the switching term (N or N·m); 0 for the first order.
    """

    radius: np.ndarray
    margin: np.ndarray
    ok: np.ndarray
    chatter: np.ndarray


def discrete_stability(gains, dt) -> DiscreteStability:
    """Spectral radius of explicit Euler's error map for ``gains`` at sample period ``dt``.

    Args:
      gains: ``FirstOrderGains``, ``SOSMGains`` or ``SOSMLGains`` with concrete leaves (any
        shape that broadcasts: scalars, ``(n,)``, a batch).
      dt: the sample period (s), > 0.

    Returns:
      :class:`DiscreteStability`.

    Example:
      >>> import momobs_jax as mo
      >>> bool(discrete_stability(mo.FirstOrderGains(K=2001.0), 1e-3).ok)
      False
    """
    spec = observer_spec(gains)
    dt = float(as_numbers("dt", dt))
    leaves = [as_numbers(f"{type(gains).__name__}.{f}", g).astype(float) for f, g in
              zip(gains._fields, gains, strict=True)]  # fmt: skip
    # the recursion's own gains (the SOSM: the SOSML's with S2 = T2 = 0, no linear part)
    canonical = spec.canonical(type(gains)(*leaves))
    canonical = type(canonical)(*(np.asarray(x, float) for x in canonical))
    if spec.stability is None:  # nothing known: reported stable, as an observer without
        shape = np.broadcast_shapes(*(np.shape(x) for x in canonical))  # a linear part
        radius, chatter = np.full(shape, np.nan), np.zeros(shape)
    else:
        radius, chatter = spec.stability(canonical, dt)
    radius = np.asarray(radius, float)
    ok = np.where(np.isnan(radius), True, radius < 1.0)
    return DiscreteStability(radius, 1.0 - radius, ok, np.asarray(chatter, float))


def _advice(gains, dt) -> str:
    advice = observer_spec(gains).advice
    return "lower the gains or sample faster" if advice is None else advice(dt)


def warn_unstable(gains, dt, *, stacklevel: int = 2) -> DiscreteStability | None:
    """Warn (:class:`DiscretizationWarning`) if explicit Euler diverges for ``gains`` at
    ``dt``; silent on tracers (returns None then), on stable gains, and on gains or ``dt``
    that are not numbers (the callers' checks report those)."""
    if not all(is_concrete(x) for x in (*jax.tree.leaves(gains), dt)):
        return None
    if not any(isinstance(gains, cls) for cls in OBSERVERS):
        return None
    try:
        s = discrete_stability(gains, dt)
    except (TypeError, ValueError):
        return None
    bad = ~np.asarray(s.ok)
    if np.any(bad):
        where = "" if bad.ndim == 0 else f" at index {np.argwhere(bad)[:4].tolist()}"
        radius = np.nanmax(np.where(bad, s.radius, np.nan))
        warnings.warn(
            f"{type(gains).__name__}: explicit Euler at dt = {float(dt):g} s is unstable "
            f"(spectral radius {radius:.4g} >= 1{where}): the estimate diverges; "
            f"{_advice(gains, float(dt))}",
            DiscretizationWarning,
            stacklevel=stacklevel + 1,
        )
    return s


__all__ = ["DiscreteStability", "DiscretizationWarning", "discrete_stability", "warn_unstable"]
