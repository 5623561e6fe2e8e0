"""What a tuning step may reach: certified, Euler-stable gains, by backtracking.

Under ``constraint="certificate"`` every iterate of every start is, on every joint,

- certified by :func:`momobs_jax.certify` at the problem's ``delta`` (a Lyapunov matrix and
  S-procedure multipliers that the float64 check accepts), and
- stable under explicit Euler at the sample period (:func:`momobs_jax.discrete_stability`),
  for the explicit observer (backward Euler is stable for any gains);
- with a pole ``region`` (a linear observer's ``[observer] pole_decay``, ``pole_damping``,
  ``pole_bandwidth``), its error map's poles inside it (:func:`momobs_jax.observers.poles.
  in_region`), under every constraint.

After each optimiser step, :func:`accept` tries the step and, per start and joint, halves it
until the gains are feasible (``halvings`` times; then the joint does not move). The
certificate is carried along: each trial first re-checks the carried one at the new gains
(:func:`momobs_jax.verify_certificate`, no search: after a small step it usually holds), and
re-centres it by a few Newton steps (``certify(..., start=...)``, a fraction of a full
search) only on the rows where it does not. Every step length is tried at once, so a step
costs one batched check and at most one batched re-centring. The certified set of a gain is
not convex, but the feasible iterates are connected to the start: the tuner moves within the
component of the certified set it starts in, and keeps the best iterate on the exact loss
(never worse than its start). ``constraint="none"`` keeps only the Euler check (the
reference of the price of the guarantee); ``"theorem1"`` needs no check (its
parametrisation satisfies Theorem 1).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from momobs_jax.observers.poles import PoleRegion, in_region
from momobs_jax.observers.registry import observer_spec
from momobs_jax.observers.stability import discrete_stability
from momobs_jax.theory.certify import Certificate, certify, verify_certificate
from momobs_jax.tuning.parametrize import check_constraint, to_gains


class Carried(NamedTuple):
    """The certificate every start carries, per joint: ``P`` ``(S, n, 3, 3)``, ``tau`` ``(S, n,
    16)`` in the caller's units (NaN where the constraint has none: the first-order observer,
    ``constraint`` other than ``"certificate"``)."""

    P: np.ndarray
    tau: np.ndarray


def _flat(gains, shape):
    """Gains broadcast to ``shape`` and flattened (one row per start and joint)."""
    return type(gains)(*(np.broadcast_to(np.asarray(x, float), shape).ravel() for x in gains))


def _flat_delta(delta, shape):
    return tuple(np.broadcast_to(np.asarray(x, float), shape).ravel() for x in delta)


def uses_certificate(gains, constraint: str) -> bool:
    """True where the tuner carries a certificate: ``"certificate"`` and gains Theorem 1
    covers (SOSM, SOSML)."""
    return constraint == "certificate" and observer_spec(gains).appendix is not None


def check(gains, delta, dt, constraint: str, discretization: str, start: Carried | None = None,
          ordered: bool = False, region: PoleRegion | None = None):  # fmt: skip
    """``(ok, carried)`` of gains ``(..., S, n)``: feasible per entry, and the certificate
    found. With ``start`` (broadcast to the gains), the carried certificate is re-checked
    first and re-centred only where it does not hold; ``ordered``: the leading axis lists
    trials in order of preference, and a trial after one the carried certificate proves is
    not searched (its verdict is the check's alone: :func:`accept` takes the first);
    ``region``: a linear observer's poles must lie in it."""
    check_constraint(constraint)
    shape = np.broadcast_shapes(*(np.shape(x) for x in gains))
    ok = np.ones(shape, bool)
    if constraint != "theorem1" and discretization == "explicit":
        ok &= np.broadcast_to(np.asarray(discrete_stability(gains, dt).ok), shape)
    if region is not None:
        ok &= np.broadcast_to(in_region(gains, dt, region), shape)
    none = np.full((*shape, 3, 3), np.nan), np.full((*shape, 16), np.nan)
    if not uses_certificate(gains, constraint):
        return ok, Carried(*none)
    flat = _flat(gains, shape)
    d = _flat_delta(delta, shape)
    if start is None:
        cert = certify(flat, d)
        assert cert.tau is not None  # certify always returns the multipliers
        P, tau, certified = cert.P, cert.tau, cert.ok
    else:
        # the carried certificate first (a float64 check, no search): after a small step it
        # usually still holds; only the rows where it does not are re-centred
        P0 = np.broadcast_to(start.P, (*shape, 3, 3)).reshape(-1, 3, 3)
        tau0 = np.broadcast_to(start.tau, (*shape, 16)).reshape(-1, 16)
        certified = np.asarray(verify_certificate(flat, d, P0, tau0).ok)
        P, tau = P0.copy(), tau0.copy()
        wanted = (~certified & ok.ravel()).reshape(shape)  # (Euler-unstable rows are out)
        if ordered:  # nothing after the first trial the carried certificate proves
            proven = certified.reshape(shape)
            wanted &= np.cumsum(proven, axis=0) - proven == 0
        redo = wanted.ravel()
        if redo.any():
            sub = type(flat)(*(x[redo] for x in flat))
            begin = Certificate(ok=None, P=P0[redo], rate=None, tau=tau0[redo])  # type: ignore[arg-type]
            cert = certify(sub, tuple(x[redo] for x in d), start=begin)
            assert cert.tau is not None
            certified[redo], P[redo], tau[redo] = cert.ok, cert.P, cert.tau
    ok &= certified.reshape(shape)
    return ok, Carried(P.reshape(*shape, 3, 3), tau.reshape(*shape, 16))


def start_certificates(params, delta, dt, constraint, discretization, names,
                       region: PoleRegion | None = None) -> Carried:  # fmt: skip
    """The starts' certificates (a full search); ``ValueError`` naming each start and joint
    that is not feasible (a start must be: the tuner never leaves the feasible set)."""
    gains = to_gains(jax.tree.map(np.asarray, params), delta, constraint)
    ok, carried = check(gains, delta, dt, constraint, discretization, region=region)
    if not np.all(ok):
        bad = [f"{names[s]} (joint {j}: {why})"
               for (s, j), why in zip(np.argwhere(~ok)[:6],
                                      reasons(gains, delta, dt, constraint, discretization,
                                              region, ~ok), strict=False)]  # fmt: skip
        raise ValueError(
            f"start(s) outside constraint = {constraint!r}: {', '.join(bad)}; give starts "
            "inside it (momobs_jax.tuning.starts) or lower the Lipschitz bound"
        )
    return carried


def reasons(gains, delta, dt, constraint, discretization, region, bad) -> list[str]:
    """Why each entry of ``gains`` where ``bad`` is not feasible, in ``argwhere`` order: the
    first check it fails (Euler stability, the pole region, the certificate)."""
    stable, _ = check(gains, delta, dt, "none", discretization)
    placed = (np.ones_like(stable) if region is None else
              np.broadcast_to(in_region(gains, dt, region), stable.shape))  # fmt: skip
    out = []
    for idx in map(tuple, np.argwhere(bad)):
        if not stable[idx]:
            out.append(f"unstable under explicit Euler at dt = {dt:g} s")
        elif not placed[idx]:
            out.append(f"poles outside the region {_region_text(region)}")
        else:
            out.append("not certified for this delta")
    return out


def _region_text(region) -> str:
    return (f"(decay >= {region.decay:g} 1/s, damping >= {region.damping:g}, "
            f"|s| <= {region.bandwidth:g} rad/s)")  # fmt: skip


def accept(old, candidate, carried: Carried, delta, dt, constraint: str, discretization: str,
           halvings: int = 3, region: PoleRegion | None = None):  # fmt: skip
    """The step from parameters ``old`` to ``candidate`` (leaves ``(S, n)``), shortened per
    start and joint to the largest of ``1, 1/2, ..., 2**-halvings`` whose gains are feasible
    (0 where none is). Every trial length is checked in one batch (:func:`check`,
    ``ordered``). Returns ``(params, carried, alpha)``; ``carried`` the certificates of the
    new parameters."""
    if constraint == "theorem1":
        return candidate, carried, np.ones(np.shape(jax.tree.leaves(old)[0]))
    old = jax.tree.map(lambda x: np.asarray(x, float), old)
    step = jax.tree.map(lambda c, o: np.asarray(c, float) - o, candidate, old)
    lengths = 0.5 ** np.arange(halvings + 1)
    trials = jax.tree.map(lambda o, s: o + lengths[:, None, None] * s, old, step)  # (H, S, n)
    ok, found = check(to_gains(trials, delta, constraint), delta, dt, constraint,
                      discretization, start=carried, ordered=True, region=region)  # fmt: skip
    first = np.argmax(ok, axis=0)  # (S, n): the longest feasible trial
    moved = ok.any(axis=0)
    alpha = np.where(moved, lengths[first], 0.0)
    pick = lambda x: np.take_along_axis(  # noqa: E731  (S, n, ...) at each entry's trial
        x, first.reshape(1, *first.shape, *(1,) * (x.ndim - 3)), 0)[0]  # fmt: skip
    P = np.where(moved[..., None, None], pick(found.P), carried.P)
    tau = np.where(moved[..., None], pick(found.tau), carried.tau)
    params = jax.tree.map(lambda o, s, c: (o + alpha * s).astype(np.asarray(c).dtype),
                          old, step, candidate)  # fmt: skip
    return params, Carried(P, tau), alpha
