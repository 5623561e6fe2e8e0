"""What an observer's time loop accumulates, and the reference path that runs it.

:class:`Stats` holds, per gain set, seed and joint, the sums of :func:`momobs_jax.observe_stats`
(module docstring of :mod:`momobs_jax.observers.stats`); the accumulators add one sample to
them (and, for forward sensitivities, to their tangents); :func:`stats_scan` is the
reference path: ``vmap`` over gain sets (and seeds) of one ``lax.scan`` of the observer's own
``init``/``step``. The fused kernel (:mod:`momobs_jax.observers.kernel`) runs the same loop
body.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from momobs_jax.observers.inputs import ObserverInput
from momobs_jax.observers.registry import Observer


class Stats(NamedTuple):
    """Accumulated statistics, each ``(B, n)`` (or ``(S, B, n)`` with a seed axis); a
    statistic left out of ``observe_stats(..., statistics=...)`` is ``None``."""

    sse: jax.Array | None
    quiet_s: jax.Array | None
    quiet_ss: jax.Array | None
    first: jax.Array | None  # sample index of the first detection in the onset window; T if none
    alarms: jax.Array | None  # quiet samples above the threshold


FIELDS = Stats._fields
SMOOTH = ("sse", "quiet_s", "quiet_ss")  # differentiable in the gains (first, alarms: steps)
METRICS = {  # stats_metrics' names -> the sums each one needs
    "rmse": ("sse",),
    "noise_std": ("quiet_s", "quiet_ss"),
    "delay": ("first",),
    "false_alarm": ("alarms",),
}
DERIVATIVES = ("forward", "autodiff")


def stats_fields(statistics) -> tuple[str, ...]:
    """The :class:`Stats` fields to accumulate for ``statistics`` (``None``: all), in the
    fields' order. Names are :func:`stats_metrics`' (``"rmse"``, ``"noise_std"``,
    ``"delay"``, ``"false_alarm"``) or the fields themselves (``"sse"``...).

    Raises:
      ValueError: an unknown name, or none at all (the message lists the known ones).
    """
    if statistics is None:
        return FIELDS
    names = (statistics,) if isinstance(statistics, str) else tuple(statistics)
    known = tuple(METRICS) + FIELDS
    bad = [s for s in names if s not in known]
    if bad or not names:
        raise ValueError(
            f"statistics must be a tuple of names among {', '.join(map(repr, known))}, "
            f"got {statistics!r}" + (f" (unknown: {', '.join(map(repr, bad))})" if bad else "")
        )
    wanted = {f for s in names for f in METRICS.get(s, (s,))}
    return tuple(f for f in FIELDS if f in wanted)


def rows_needed(keep) -> set[str]:
    """The per-sample rows the kept sums read (besides the observer's inputs)."""
    rows = set()
    if "sse" in keep:
        rows |= {"truth", "track"}
    if {"quiet_s", "quiet_ss", "alarms"} & set(keep):
        rows.add("quiet")
    if "first" in keep:
        rows.add("onset")
    return rows


def accumulate(keep, acc, est, k, r, thr, never):
    """Add sample ``k`` (estimate ``est``, rows ``r``) to the kept sums ``acc``."""
    a = dict(zip(keep, acc, strict=True))
    if "first" in a or "alarms" in a:
        over = jnp.abs(est) > thr
    if "sse" in a:
        a["sse"] = a["sse"] + r["track"] * (est - r["truth"]) ** 2
    if "quiet_s" in a:
        a["quiet_s"] = a["quiet_s"] + r["quiet"] * est
    if "quiet_ss" in a:
        a["quiet_ss"] = a["quiet_ss"] + r["quiet"] * est**2
    if "first" in a:
        a["first"] = jnp.minimum(a["first"], jnp.where(over & (r["onset"] > 0), k, never))
    if "alarms" in a:
        a["alarms"] = a["alarms"] + jnp.where(over, r["quiet"], 0 * r["quiet"])
    return tuple(a[f] for f in keep)


def accumulate_tangent(keep, dacc, est, dest, r):
    """The tangents of the smooth sums (``keep`` among :data:`SMOOTH`) along ``dest``."""
    a = dict(zip(keep, dacc, strict=True))
    if "sse" in a:
        a["sse"] = a["sse"] + r["track"] * (2 * (est - r["truth"]) * dest)
    if "quiet_s" in a:
        a["quiet_s"] = a["quiet_s"] + r["quiet"] * dest
    if "quiet_ss" in a:
        a["quiet_ss"] = a["quiet_ss"] + r["quiet"] * (2 * est * dest)
    return tuple(a[f] for f in keep)


def along(gains, i):
    """``g -> gains`` with field ``i`` replaced by ``g``: the one gain a direction moves (the
    other fields stay constants, so their tangents cost nothing)."""
    return lambda g: type(gains)(*(g if j == i else x for j, x in enumerate(gains)))


def loop_body(observer, eps, keep, directions, gains, rows, k, thr, never, dt, state_acc):
    """One sample of the recursion, shared by the scan and the kernel: the observer's
    ``step``, the kept sums, and for each direction (a gain field's index: a unit tangent of
    that gain on every lane; or a gain pytree of tangents) the state's tangent (``jax.jvp``
    of the same ``step``) and the smooth sums' tangents."""
    smooth = tuple(f for f in keep if f in SMOOTH)
    state, acc, dstates, daccs = state_acc
    x = ObserverInput(rows["tau"], rows["beta"], rows["p"])

    def step(g, s):
        return observer.step(g, s, x, dt, eps)

    new, est = step(gains, state)
    acc = accumulate(keep, acc, est.tau_ext, k, rows, thr, never)
    out_s, out_a = [], []
    for i, ds, da in zip(directions, dstates, daccs, strict=True):
        if isinstance(i, int):
            moved = along(gains, i)
            unit = jnp.ones_like(gains[i])
            _, (ds, dest) = jax.jvp(lambda g, s: step(moved(g), s), (gains[i], state), (unit, ds))  # noqa: B023
        else:  # a tangent of every gain field (the kernel's one direction per program)
            _, (ds, dest) = jax.jvp(step, (gains, state), (i, ds))
        out_s.append(ds)
        out_a.append(accumulate_tangent(smooth, da, est.tau_ext, dest.tau_ext, rows))
    return new, acc, tuple(out_s), tuple(out_a)


def start_state(observer, keep, directions, gains, first, z, never):
    """The carry before sample 0: the observer's ``init`` (and its tangents), zero sums."""
    init = lambda g: observer.init(g, first)  # noqa: E731
    zero = {"sse": z, "quiet_s": z, "quiet_ss": z, "first": z + never, "alarms": z}
    smooth = tuple(f for f in keep if f in SMOOTH)
    state = init(gains)
    unit = lambda i: jnp.ones_like(gains[i])  # noqa: E731
    dstates = tuple(jax.jvp(lambda g, i=i: init(along(gains, i)(g)), (gains[i],), (unit(i),))[1]
                    if isinstance(i, int) else jax.jvp(init, (gains,), (i,))[1]
                    for i in directions)  # fmt: skip
    daccs = tuple(tuple(z for _ in smooth) for _ in directions)
    return state, tuple(zero[f] for f in keep), dstates, daccs


def scan_one(observer, gains, inputs, truth, track, quiet, onset, threshold, dt, *, keep=FIELDS,
          eps=None, directions=()):  # fmt: skip
    T = inputs.p.shape[0]
    dtype = inputs.p.dtype
    never = jnp.asarray(T, dtype)
    dirs = tuple(directions)
    signals = dict(tau=inputs.tau, beta=inputs.beta, p=inputs.p, truth=truth, track=track,
                   quiet=quiet, onset=onset)  # fmt: skip
    xs = {name: signals[name] for name in ("tau", "beta", "p", *sorted(rows_needed(keep)))}
    xs["k"] = jnp.arange(T, dtype=dtype)

    def body(carry, r):
        return loop_body(observer, eps, keep, dirs, gains, r, r["k"], threshold, never, dt,
                     carry), None  # fmt: skip

    z = jnp.zeros_like(inputs.p[0])
    first = ObserverInput(*(x[0] for x in inputs))
    (_, acc, _, daccs), _ = jax.lax.scan(body, start_state(observer, keep, dirs, gains, first, z,
                                                      never), xs)  # fmt: skip
    return acc, daccs


def stats_scan(observer: Observer, gains, inputs: ObserverInput, truth, track, quiet, onset,
               threshold, dt, *, statistics=None, eps=None) -> Stats:  # fmt: skip
    """Reference path: one gain set (the observer's gain pytree, ``(n,)`` leaves), one
    trajectory, one scan of the observer's own ``step`` (``eps``: its smoothing)."""
    keep = stats_fields(statistics)
    acc, _ = scan_one(observer, gains, inputs, truth, track, quiet, onset, threshold, dt,
                   keep=keep, eps=eps)  # fmt: skip
    return as_stats(keep, acc)


def as_stats(keep, values) -> Stats:
    d = dict(zip(keep, values, strict=True))
    return Stats(*(d.get(f) for f in FIELDS))
