"""Where the tuner starts: the paper's set 1 and Theorem 1's smallest gains, inside the
constraint.

Under ``constraint="certificate"`` a start must be feasible (:mod:`momobs_jax.tuning.feasible`:
certified on every joint at the problem's ``delta``, Euler-stable for the explicit observer).
The candidates, in order:

- ``paper set 1``: the paper's set 1 as published, where it is feasible;
- ``paper set 1 rescaled``: where set 1 is not certified, the same gains in another unit of
  ``p~`` (``T1 -> sqrt(a) T1``, ``S1 -> a S1``, the linear gains unchanged: the inclusion keeps
  its form, ``d1 -> sqrt(a) d1``, ``d2 -> a d2``), with the smallest ``a`` (a power of
  ``sqrt 2``) that certifies it: set 1's shape, scaled to the problem's Lipschitz bound, and
  as Euler-stable as set 1;
- ``Theorem 1 x s``: :func:`momobs_jax.min_feasible_gains` times each safety factor ``s``
  (Theorem 1's sets are certified; their ``S2`` grows like ``T2^2``, so explicit Euler may
  reject them);
- ``best of the swept family`` (with a ``batch``): on each joint, the feasible member of
  :func:`family` (a coarse grid around the Lipschitz bound) with the lowest exact loss of that
  joint. The loss is a sum over joints and each joint's observer sees its own inputs only,
  so the best of a family per joint costs one batched evaluation. A gradient method moves
  within one basin, and the exact observer's loss is far from convex in the gains (the
  implicit observer, sliding on ``p~ = 0`` most of the time, has almost no gradient in
  ``T1``): the sweep finds the basin, the gradient the point in it.

A candidate that is not feasible is left out, with the reason. Under ``"theorem1"`` the
candidates are set 1 and the Theorem 1 sets, projected onto Theorem 1's set by the
parametrisation; under ``"none"``, those that are Euler-stable.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax.observers.gains import PAPER_GAINS, SOSMGains, SOSMLGains
from momobs_jax.observers.registry import default_gains, spec_named
from momobs_jax.theory.design import min_feasible_gains
from momobs_jax.tuning.feasible import check, reasons


class Starts(NamedTuple):
    """The feasible starts (``gains``, with their ``names``) and the candidates left out
    (``skipped``: ``(name, reason)`` pairs)."""

    gains: list
    names: list[str]
    skipped: list[tuple[str, str]]


def _per_joint(gains, n: int):
    return type(gains)(*(jnp.broadcast_to(jnp.asarray(x, float), (n,)) for x in gains))


def rescaled(gains, a):
    """``gains`` in a unit of ``p~`` ``a`` times smaller (module docstring)."""
    if isinstance(gains, SOSMLGains):
        return gains._replace(S1=gains.S1 * a, T1=gains.T1 * np.sqrt(a))
    if isinstance(gains, SOSMGains):
        return gains._replace(S=gains.S * a, T=gains.T * np.sqrt(a))
    return gains


def _rescaled_to_certify(gains, delta, dt, discretization, n, most: int = 40, chunk: int = 8):
    """Set 1 rescaled by the smallest ``a = 2^(k/2)``, ``k = 1..most``, that certifies every
    joint (per joint: each its own ``a``); None where no such ``a`` does. The scales are
    checked ``chunk`` at a time (one batched certificate search each), smallest first."""
    base = _per_joint(gains, n)
    a = np.full(n, np.nan)  # each joint's smallest certifying scale (NaN: none yet)
    for k0 in range(1, most + 1, chunk):
        scales = 2 ** (np.arange(k0, min(k0 + chunk, most + 1)) / 2)
        trial = rescaled(base, jnp.asarray(np.repeat(scales[:, None], n, 1)))  # (chunk, n)
        ok, _ = check(trial, delta, dt, "certificate", discretization)
        a = np.where(np.isnan(a) & ok.any(axis=0), scales[np.argmax(ok, axis=0)], a)
        if not np.isnan(a).any():
            return rescaled(base, jnp.asarray(a))
    return None


def _batch(gains):
    return type(gains)(*(jnp.asarray(x)[None] for x in gains))


def _reason(gains, delta, dt, constraint, discretization, region=None) -> str | None:
    """Why ``gains`` is not a feasible start (None: it is): the first check a joint fails."""
    one = _batch(gains)
    ok, _ = check(one, delta, dt, constraint, discretization, region=region)
    if ok.all():
        return None
    why = reasons(one, delta, dt, constraint, discretization, region, ~ok)
    bad = np.nonzero(~ok[0])[0].tolist()
    return f"{why[0]} on joint(s) {bad}"


def reference_gains(kind: str, n: int, dt: float):
    """``(name, gains)`` the tuner measures itself against: the paper's set 1 for the built-in
    observers, else the observer's registered default (:func:`momobs_jax.default_gains`)."""
    paper = PAPER_GAINS[1].get(kind)
    if paper is not None:
        return "paper set 1", _per_joint(paper, n)
    return "default gains", _per_joint(default_gains(kind, n, dt), n)


def _scaled(base, n: int):
    """A family around ``base`` for an observer the tuner knows nothing else of: every gain
    times ``2^k``, ``k = -3..3``, and each gain alone times 1/4 and 4."""
    rows = [tuple(np.asarray(x, float) * f for x in base) for f in 2.0 ** np.arange(-3, 4)]
    for i in range(len(base)):
        for f in (0.25, 4.0):
            rows.append(tuple(np.asarray(x, float) * (f if j == i else 1.0)
                              for j, x in enumerate(base)))  # fmt: skip
    return type(base)(*(jnp.asarray(np.stack(x)) for x in zip(*rows, strict=True)))


def family(kind: str, delta, n: int, dt: float = 1e-3):
    """The swept family: gain sets ``(B, n)`` around the Lipschitz bound ``d2`` of each
    joint. ``S1 = max(d2, 1) x (1.1, 1.5, 2.5, 4)``, ``T1 = sqrt(S1) x (0.7, 1.4, 2.5)``;
    for the SOSML also ``T2 in (0.5, 3, 15, 60)`` 1/s with ``S2 / T2^2 in (0.5, 5, 50,
    500)`` (the certificate needs ``S2`` far above ``T2^2`` where ``T2`` is small); the
    first-order observer: ``K`` from 2 to 400 1/s; another observer: its default gains
    scaled (:func:`_scaled`)."""
    if kind not in ("FO", "SOSM", "SOSML"):
        return _scaled(reference_gains(kind, n, dt)[1], n)
    if kind == "FO":
        from momobs_jax.observers.gains import FirstOrderGains

        K = np.geomspace(2.0, 400.0, 24)
        return FirstOrderGains(K=jnp.asarray(np.repeat(K[:, None], n, 1)))
    d2 = np.maximum(np.broadcast_to(np.asarray(delta[1], float), (n,)), 1.0)
    rows: list[tuple] = []
    for f1, c1 in itertools.product((1.1, 1.5, 2.5, 4.0), (0.7, 1.4, 2.5)):
        S1 = f1 * d2
        T1 = c1 * np.sqrt(S1)
        if kind == "SOSM":
            rows.append((S1, T1))
            continue
        for T2, r in itertools.product((0.5, 3.0, 15.0, 60.0), (0.5, 5.0, 50.0, 500.0)):
            rows.append((S1, T1, np.full(n, r * T2**2), np.full(n, T2)))
    cls = SOSMGains if kind == "SOSM" else SOSMLGains
    return cls(*(jnp.asarray(np.stack(x)) for x in zip(*rows, strict=True)))


def swept_start(kind: str, delta, dt, n: int, constraint: str, discretization: str, batch,
                weights, chunk: int = 8, region=None):  # fmt: skip
    """On each joint, the feasible member of :func:`family` with the lowest exact loss of that
    joint (:func:`momobs_jax.tuning.loss.joint_losses`, gain sets a few at a time); None
    where no member is feasible on some joint. Returns ``(gains, losses)``: the start and
    the family's ``(B, n)`` exact losses.

    Feasibility is checked in order of loss, ``chunk`` members of each joint's ranking at a
    time, until every joint has its member: the same pick as checking the whole family,
    for the price of the few members ranked above it (the certificate's search dominates
    the cost, the losses are one batched evaluation)."""
    from momobs_jax.tuning.loss import joint_losses

    fam = family(kind, delta, n, dt)
    per = jax.jit(lambda g: joint_losses(g, batch, dt, weights, discretization))
    losses = np.asarray(jax.lax.map(per, fam, batch_size=8), dtype=float)
    leaves = [np.asarray(x, float) for x in fam]
    order = np.argsort(np.where(np.isfinite(losses), losses, np.inf), axis=0, kind="stable")
    cols = np.arange(n)
    pick = np.full(n, -1)
    for lo in range(0, len(losses), chunk):
        rows = order[lo : lo + chunk]  # (c, n): the next members of each joint's ranking
        ok, _ = check(type(fam)(*(x[rows, cols] for x in leaves)), delta, dt, constraint,
                      discretization, region=region)  # fmt: skip
        ok &= np.isfinite(losses[rows, cols])
        first = np.argmax(ok, axis=0)
        found = (pick < 0) & ok[first, cols]
        pick[found] = rows[first, cols][found]
        if np.all(pick >= 0):
            return type(fam)(*(jnp.asarray(x[pick, cols]) for x in leaves)), losses
    return None, losses


def choose_starts(kind: str, delta, dt, n: int, constraint: str, discretization: str,
                  safety=(1.05, 1.3, 2.0), batch=None, weights=None,
                  region=None) -> Starts:  # fmt: skip
    """The tuner's starts for an observer ``kind`` (``"FO"``, ``"SOSM"``, ``"SOSML"``) at
    ``delta`` (per joint, ``(n,)`` leaves) and sample period ``dt`` (module docstring);
    ``batch`` and ``weights`` (the problem's): add the best of the swept family; ``region``:
    a linear observer's pole region (every start inside it).

    Raises:
      ValueError: no candidate is feasible (the message says why each was left out).
    """
    name, paper = reference_gains(kind, n, dt)
    candidates = [(name, paper)]
    if spec_named(kind).appendix is not None:
        if constraint == "certificate" and _reason(candidates[0][1], delta, dt, "certificate",
                                                   discretization) is not None:  # fmt: skip
            scaled = _rescaled_to_certify(PAPER_GAINS[1][kind], delta, dt, discretization, n)
            if scaled is not None:
                candidates.append(("paper set 1 rescaled", scaled))
        for s in safety:
            g = min_feasible_gains(delta, s, sosm=kind == "SOSM")
            candidates.append((f"Theorem 1 x {s:g}", _per_joint(g, n)))
    if constraint == "theorem1":
        return Starts([g for _, g in candidates], [m for m, _ in candidates], [])
    if batch is not None:
        from momobs_jax.tuning.loss import DEFAULT_WEIGHTS

        best, _ = swept_start(kind, delta, dt, n, constraint, discretization, batch,
                              weights if weights is not None else DEFAULT_WEIGHTS,
                              region=region)  # fmt: skip
        if best is not None:
            candidates.append(("best of the swept family", best))
    chosen, names, skipped = [], [], []
    for name, g in candidates:
        why = _reason(g, delta, dt, constraint, discretization, region)
        if why is None:
            chosen.append(g)
            names.append(name)
        else:
            skipped.append((name, why))
    if not chosen:
        reasons = "; ".join(f"{m}: {w}" for m, w in skipped)
        raise ValueError(
            f"no start is feasible under constraint = {constraint!r} ({reasons}); lower the "
            "Lipschitz bound, sample faster, or use constraint = 'theorem1'"
        )
    return Starts(chosen, names, skipped)
