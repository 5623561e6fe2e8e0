"""Observer statistics without storing the estimate: the time loop accumulates the metrics.

For large sweeps (``B`` gain sets observing one trajectory, or each of ``S`` noise seeds'
trajectories, docs/observers.md) the ``(B, T, n)`` estimate need not exist:
:func:`observe_stats` runs the observer recursion and accumulates, per gain set, seed and
joint,

    sse      = sum_k track_k (tau^_k - tau_e,k)^2                    (tracking)
    quiet_s  = sum_k quiet_k tau^_k,  quiet_ss = sum_k quiet_k tau^_k^2   (noise)
    first    = min {k : onset_k > 0 and |tau^_k| > threshold}, else T   (detection)
    alarms   = sum_k quiet_k [|tau^_k| > threshold]                   (false alarms)

Two paths give the same numbers: the reference, ``vmap`` over gain sets (and seeds) of one
``lax.scan`` (:func:`stats_scan`), and, on GPUs, one Pallas (Triton) kernel holding the
whole time loop with the state in registers (:func:`stats_fused`). Both run the observers'
own ``init``/``step`` (:mod:`momobs_jax.observers.first_order`, ``sliding_mode``,
``implicit``: the functions :func:`momobs_jax.observe` scans), so the maths is written
once. The dynamics (``inputs``) are computed once per trajectory and shared by every gain set;
:func:`stats_metrics` turns the sums into RMSE, noise std, detection delay and false-alarm
rate.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax import _memory
from momobs_jax._checks import (
    as_numbers,
    check_finite,
    check_float_dtype,
    check_positive,
    is_concrete,
)
from momobs_jax._types import Validated
from momobs_jax.metrics import mean_of
from momobs_jax.observers.implicit import check_discretization
from momobs_jax.observers.inputs import ObserverInput
from momobs_jax.observers.nonlinearities import check_eps
from momobs_jax.observers.registry import Observer, observer_spec
from momobs_jax.theory.stability import warn_unstable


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


def _needs(keep) -> set[str]:
    """The per-sample rows the kept sums read (besides the observer's inputs)."""
    rows = set()
    if "sse" in keep:
        rows |= {"truth", "track"}
    if {"quiet_s", "quiet_ss", "alarms"} & set(keep):
        rows.add("quiet")
    if "first" in keep:
        rows.add("onset")
    return rows


def _accumulate(keep, acc, est, k, r, thr, never):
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


def _accumulate_tangent(keep, dacc, est, dest, r):
    """The tangents of the smooth sums (``keep`` among :data:`SMOOTH`) along ``dest``."""
    a = dict(zip(keep, dacc, strict=True))
    if "sse" in a:
        a["sse"] = a["sse"] + r["track"] * (2 * (est - r["truth"]) * dest)
    if "quiet_s" in a:
        a["quiet_s"] = a["quiet_s"] + r["quiet"] * dest
    if "quiet_ss" in a:
        a["quiet_ss"] = a["quiet_ss"] + r["quiet"] * (2 * est * dest)
    return tuple(a[f] for f in keep)


def _along(gains, i):
    """``g -> gains`` with field ``i`` replaced by ``g``: the one gain a direction moves (the
    other fields stay constants, so their tangents cost nothing)."""
    return lambda g: type(gains)(*(g if j == i else x for j, x in enumerate(gains)))


def _loop(observer, eps, keep, directions, gains, rows, k, thr, never, dt, state_acc):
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
    acc = _accumulate(keep, acc, est.tau_ext, k, rows, thr, never)
    out_s, out_a = [], []
    for i, ds, da in zip(directions, dstates, daccs, strict=True):
        if isinstance(i, int):
            moved = _along(gains, i)
            unit = jnp.ones_like(gains[i])
            _, (ds, dest) = jax.jvp(lambda g, s: step(moved(g), s), (gains[i], state), (unit, ds))  # noqa: B023
        else:  # a tangent of every gain field (the kernel's one direction per program)
            _, (ds, dest) = jax.jvp(step, (gains, state), (i, ds))
        out_s.append(ds)
        out_a.append(_accumulate_tangent(smooth, da, est.tau_ext, dest.tau_ext, rows))
    return new, acc, tuple(out_s), tuple(out_a)


def _start(observer, keep, directions, gains, first, z, never):
    """The carry before sample 0: the observer's ``init`` (and its tangents), zero sums."""
    init = lambda g: observer.init(g, first)  # noqa: E731
    zero = {"sse": z, "quiet_s": z, "quiet_ss": z, "first": z + never, "alarms": z}
    smooth = tuple(f for f in keep if f in SMOOTH)
    state = init(gains)
    unit = lambda i: jnp.ones_like(gains[i])  # noqa: E731
    dstates = tuple(jax.jvp(lambda g, i=i: init(_along(gains, i)(g)), (gains[i],), (unit(i),))[1]
                    if isinstance(i, int) else jax.jvp(init, (gains,), (i,))[1]
                    for i in directions)  # fmt: skip
    daccs = tuple(tuple(z for _ in smooth) for _ in directions)
    return state, tuple(zero[f] for f in keep), dstates, daccs


def _scan(observer, gains, inputs, truth, track, quiet, onset, threshold, dt, *, keep=FIELDS,
          eps=None, directions=()):  # fmt: skip
    T = inputs.p.shape[0]
    dtype = inputs.p.dtype
    never = jnp.asarray(T, dtype)
    dirs = tuple(directions)
    signals = dict(tau=inputs.tau, beta=inputs.beta, p=inputs.p, truth=truth, track=track,
                   quiet=quiet, onset=onset)  # fmt: skip
    xs = {name: signals[name] for name in ("tau", "beta", "p", *sorted(_needs(keep)))}
    xs["k"] = jnp.arange(T, dtype=dtype)

    def body(carry, r):
        return _loop(observer, eps, keep, dirs, gains, r, r["k"], threshold, never, dt,
                     carry), None  # fmt: skip

    z = jnp.zeros_like(inputs.p[0])
    first = ObserverInput(*(x[0] for x in inputs))
    (_, acc, _, daccs), _ = jax.lax.scan(body, _start(observer, keep, dirs, gains, first, z,
                                                      never), xs)  # fmt: skip
    return acc, daccs


def stats_scan(observer: Observer, gains, inputs: ObserverInput, truth, track, quiet, onset,
               threshold, dt, *, statistics=None, eps=None) -> Stats:  # fmt: skip
    """Reference path: one gain set (the observer's gain pytree, ``(n,)`` leaves), one
    trajectory, one scan of the observer's own ``step`` (``eps``: its smoothing)."""
    keep = stats_fields(statistics)
    acc, _ = _scan(observer, gains, inputs, truth, track, quiet, onset, threshold, dt,
                   keep=keep, eps=eps)  # fmt: skip
    return _as_stats(keep, acc)


def _as_stats(keep, values) -> Stats:
    d = dict(zip(keep, values, strict=True))
    return Stats(*(d.get(f) for f in FIELDS))


def _fused(observer, gains, inputs, truth, track, quiet, onset, threshold, dt, *, keep=FIELDS,
           eps=None, directions=(), block=128, num_warps=4, prefetch=False,
           interpret=False):  # fmt: skip
    """The kernel (see :func:`stats_fused`). ``prefetch``: the rows of sample k + 1 are
    loaded before sample k is computed, so that the load's latency hides behind the step
    (the same values, hence the same results)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as pltriton

    B, n = gains[0].shape
    S, T = track.shape
    npad = max(8, 1 << (n - 1).bit_length())
    tpad = 1 << (T - 1).bit_length()  # the loop stops at T
    bpad = -(-B // block) * block
    f32 = jnp.float32
    smooth = tuple(f for f in keep if f in SMOOTH)
    lane = lambda x: jnp.pad(  # noqa: E731
        jnp.pad(jnp.asarray(x, f32), ((0, bpad - B), (0, 0)), mode="edge"),
        ((0, 0), (0, npad - n)),
    )
    # padded gain sets repeat the last one (their results are dropped); padded joints are 0
    lanes_g = [lane(x) for x in gains]
    signals = dict(tau=inputs.tau, beta=inputs.beta, p=inputs.p, truth=truth)
    # per-sample weights as (S, T, npad) rows too: a row load is all the kernel does
    for name, w in (("track", track), ("quiet", quiet), ("onset", onset)):
        signals[name] = jnp.broadcast_to(jnp.asarray(w, f32)[:, :, None], (S, T, n))
    names = ("tau", "beta", "p", *sorted(_needs(keep)))
    sig = [jnp.pad(jnp.asarray(signals[k], f32), ((0, 0), (0, tpad - T), (0, npad - n)))
           for k in names]  # fmt: skip
    thr = jnp.pad(jnp.asarray(threshold, f32)[None, :], ((0, 0), (0, npad - n)))
    dt32, never = float(dt), float(T)  # Python numbers: literals in the kernel
    n_out = len(keep) + len(directions) * len(smooth)

    def kernel(*refs):
        ng, ns = len(lanes_g), len(names)
        gk = type(gains)(*(r[...] for r in refs[:ng]))
        dirs = tuple(directions)
        row_refs = dict(zip(names, refs[ng : ng + ns], strict=True))
        thr_k = refs[ng + ns][...]
        outs = refs[ng + ns + 1 :]
        # the first sample on every lane, so that the state is (block, npad) from the start
        first = ObserverInput(
            *(jnp.broadcast_to(row_refs[r][pl.ds(0, 1), :], (block, npad))
              for r in ("tau", "beta", "p"))
        )  # fmt: skip
        z = jnp.zeros((block, npad), f32)

        def load(k):  # (1, npad) rows of sample k
            return {name: ref[pl.ds(k, 1), :] for name, ref in row_refs.items()}

        def body(k, carry):
            state_acc, rows = carry if prefetch else (carry, load(k))
            new = _loop(observer, eps, keep, dirs, gk, rows, k.astype(f32), thr_k, never, dt32,
                        state_acc)  # fmt: skip
            return (new, load(jnp.minimum(k + 1, tpad - 1))) if prefetch else new

        init = _start(observer, keep, dirs, gk, first, z, never)
        carry = jax.lax.fori_loop(0, T, body, (init, load(0)) if prefetch else init)
        _, acc, _, daccs = carry[0] if prefetch else carry
        values = list(acc) + [x for da in daccs for x in da]
        for ref, value in zip(outs, values, strict=True):
            ref[...] = value

    lanes = pl.BlockSpec((block, npad), lambda s, i: (i, 0))
    whole = pl.BlockSpec((None, tpad, npad), lambda s, i: (s, 0, 0))
    one = pl.BlockSpec((1, npad), lambda s, i: (0, 0))
    out_spec = pl.BlockSpec((None, block, npad), lambda s, i: (s, i, 0))
    out = jax.ShapeDtypeStruct((S, bpad, npad), f32)
    res = pl.pallas_call(
        kernel,
        grid=(S, bpad // block),
        in_specs=[lanes] * len(lanes_g) + [whole] * len(sig) + [one],
        out_specs=[out_spec] * n_out,
        out_shape=[out] * n_out,
        interpret=interpret,
        compiler_params=None if interpret else pltriton.CompilerParams(num_warps=num_warps),
    )(*lanes_g, *sig, thr)
    m = len(smooth)
    res = [x[:, :B, :n] for x in res]
    return res[: len(keep)], [res[len(keep) + i * m : len(keep) + (i + 1) * m]
                              for i in range(len(directions))]  # fmt: skip


def stats_fused(observer: Observer, gains, inputs: ObserverInput, truth, track, quiet,
                onset, threshold, dt, *, statistics=None, eps=None, block: int = 128,
                num_warps: int = 4, interpret: bool = False) -> Stats:  # fmt: skip
    """One Pallas kernel: each program observes ``block`` gain sets of one seed over the
    whole signal, the state and the sums in registers, stepping with the observer's own
    ``init``/``step`` (the functions :func:`momobs_jax.rollout` scans) on the loaded rows.

    Arguments as :func:`observe_stats` after normalisation: ``gains`` the observer's gain
    pytree with ``(B, n)`` leaves, signals ``(S, T, n)``, weights ``(S, T)``, ``threshold``
    ``(n,)``. Gain sets are padded to a multiple of ``block``, joints and time to powers of
    two (Triton blocks); only the rows the kept ``statistics`` read are loaded.
    ``interpret=True`` runs the kernel on any backend (the tests, on the CPU)."""
    keep = stats_fields(statistics)
    acc, _ = _fused(observer, gains, inputs, truth, track, quiet, onset, threshold, dt,
                    keep=keep, eps=eps, block=block, num_warps=num_warps,
                    interpret=interpret)  # fmt: skip
    return _as_stats(keep, acc)


class KernelShape(NamedTuple):
    """The kernel's program shape: gain sets per program, warps per program, and whether
    the next sample's rows are loaded ahead (``prefetch``)."""

    block: int
    num_warps: int
    prefetch: bool = False


def kernel_shape(lanes: int, seeds: int, joints: int, cores: int | None = None,
                 directions: int = 0) -> KernelShape:  # fmt: skip
    """The kernel's :class:`KernelShape` for ``lanes`` gain sets x ``seeds`` and
    ``directions`` tangent directions, as measured (benchmarks/RESULTS.md, "The kernel's
    program shape"; H200 and H100, 2026-12-21):

    - with tangents (forward sensitivities, a tuning step): 8 gain sets x 1 warp per
      program, the next sample's rows loaded ahead (``prefetch``), the directions in one
      program: 3.6-3.9x the 128 x 4 program at 8-64 gain sets x 64 seeds, 1.5-1.6x at
      65,536-131,072 lanes. Splitting the directions over programs lost (0.7x at many
      lanes, and behind the unsplit small program at few);
    - without: 128 gain sets x 4 warps (throughput does not depend on it at 10^6 lanes),
      unless that gives fewer than two programs per GPU core (``cores``: the device's
      ``core_count``, e.g. 132 SMs): a sequential loop over few lanes is latency bound, so
      the block halves (down to 8 gain sets, 1.6-1.8x at 8-64 gain sets x 64 seeds) until
      there are, with the warps cut so that each thread keeps >= 2 elements."""
    if directions > 0:
        return KernelShape(8, 1, True)
    if cores is None:
        cores = int(getattr(jax.devices()[0], "core_count", 0) or 132)
    npad = max(8, 1 << (joints - 1).bit_length())
    block = 128
    while block > 8 and seeds * -(-lanes // block) < 2 * cores:
        block //= 2
    return KernelShape(block, max(1, min(4, block * npad // 64)))


def observe_stats(gains, inputs: Validated[ObserverInput], truth, track, quiet, dt, *, onset=None,
                  threshold=3.0, statistics=None, smoothing=None, derivative="forward",
                  fused=None, block="auto", num_warps=4, interpret=False,
                  discretization="explicit", chunk_lanes=None) -> Stats:  # fmt: skip
    """Tracking, noise and detection statistics of ``B`` gain sets on one trajectory, or on
    each of ``S`` trajectories (noise seeds), without storing any estimate.

    Args:
      gains: ``FirstOrderGains`` / ``SOSMGains`` / ``SOSMLGains`` with leaves ``(B, n)`` or
        ``(B,)`` (one gain per set, every joint).
      inputs: ``ObserverInput`` with ``(T, n)`` leaves, or ``(S, T, n)`` for ``S`` seeds;
        computed once, shared by every gain set.
      truth: the true external torque, the shape of ``inputs.p``.
      track, quiet: ``(T,)`` or ``(S, T)`` weights (1 where the sample counts): tracking
        error, and the contact-free window (noise, false alarms).
      dt: sample period (s).
      onset: ``(T,)`` or ``(S, T)``: the detection window (``first``); default none.
      threshold: detection threshold, a scalar or ``(n,)``.
      statistics: which sums to accumulate, a tuple of :func:`stats_metrics`' names
        (``"rmse"``, ``"noise_std"``, ``"delay"``, ``"false_alarm"``) or of
        :class:`Stats` fields; ``None`` (default) all of them. The others are ``None`` in
        the result and cost nothing (their rows are not even loaded); the kept ones are
        bit-identical to the full call's.
      smoothing: ``None`` (exact observer) or the width (N·s) of the smooth surrogate of
        the SOSM/SOSML's ``sgn`` and ``|.|^1/2 sgn``, as in :func:`momobs_jax.observe`
        (for gradients; the implicit and first-order observers ignore it).
      derivative: how ``jax.jvp``/``jax.grad``/``jax.jacfwd`` differentiate with respect to
        the gains. ``"forward"`` (default): the tangent states of every gain field (one
        direction per field, 1 to 4) are carried alongside the states in the same loop, in
        the kernel's registers or the scan's carry, so the derivatives cost one pass and
        memory O(lanes), not a reverse-mode tape of O(T lanes); every gain set and joint
        is an independent observer, so those per-lane sensitivities are the whole
        Jacobian, and any transform (``grad``, ``vmap``, ``jit``) composes with it. For
        derivatives with respect to the signals (``inputs``, ``truth``, weights, threshold)
        the scan path's own forward mode is used. ``"autodiff"``: JAX differentiates the
        scan (reverse mode stores the trajectory); the kernel's derivative then comes from
        the scan.
      fused: ``True`` for the Pallas kernel, ``False`` for ``vmap(lax.scan)``; ``None``
        (default) picks the kernel on a GPU in float32 and the scan elsewhere.
      block, num_warps: the kernel's gain sets per program and warps per program;
        ``block="auto"`` (default): :func:`kernel_shape`'s choice per call (and per chunk),
        as measured: 128 x 4 for a large sweep, smaller programs when few lanes would leave
        the GPU's cores idle, 8 x 1 with the next rows loaded ahead when the call carries
        forward sensitivities (``benchmarks/kernel_shape.py``). An integer block (a power
        of two) with ``num_warps`` forces a shape. The results do not depend on the shape
        (bit-identical in every measured case).
      interpret: run the kernel in Pallas interpret mode (any backend, slow; for tests).
      discretization: ``"explicit"`` or ``"implicit"`` for the SOSM/SOSML, as in
        :func:`momobs_jax.observe` (both paths run the same step functions).
      chunk_lanes: gain sets per chunk. ``None`` (default): the whole call at once if it fits
        the device's free memory, else the gain sets in the fewest chunks that fit, one after
        the other (:mod:`momobs_jax._memory` estimates the bytes per gain set, measuring
        what XLA keeps on the scan path); an int forces chunks of that many. The choice
        depends on shapes only (static under ``jit``). Chunked results are the calls on each
        chunk alone, bit for bit, and so the whole call's wherever XLA compiles a gain set's
        arithmetic alike at both sizes (on the CPU most sizes: docs/observers.md);
        derivatives equal to round-off.

    Raises:
      MemoryError: with ``chunk_lanes=None``, when even chunks of one gain set would not fit
        (the results alone too large): split the call.

    Returns:
      :class:`Stats` with ``(B, n)`` leaves, ``(S, B, n)`` with a seed axis (``None`` for
      the statistics left out). :func:`stats_metrics` turns them into RMSE, noise std,
      delay and false-alarm rate.
    """
    keep = stats_fields(statistics)
    check_eps(smoothing)
    if chunk_lanes is not None and (
        isinstance(chunk_lanes, bool) or not isinstance(chunk_lanes, (int, np.integer))
        or chunk_lanes < 1
    ):  # fmt: skip
        raise ValueError(
            f"chunk_lanes must be None (automatic) or a positive integer (gain sets per chunk), "
            f"got {chunk_lanes!r}"
        )
    if derivative not in DERIVATIVES:
        raise ValueError(
            f"derivative must be 'forward' (tangents carried in the loop) or 'autodiff' (JAX "
            f"differentiates the scan), got {derivative!r}"
        )
    for field, x in zip(getattr(gains, "_fields", ()), gains, strict=False):
        if is_concrete(x):
            as_numbers(f"gains.{field}", x)
    check_discretization(discretization)
    spec = observer_spec(gains)
    observer, g = spec.observer(discretization), spec.canonical(gains)
    if not isinstance(inputs, ObserverInput):
        raise TypeError(f"inputs must be a momobs_jax.ObserverInput, got {type(inputs).__name__}")
    for field, x in zip(inputs._fields, inputs, strict=True):
        check_float_dtype(f"inputs.{field}", x)
    check_float_dtype("truth", truth)
    if is_concrete(dt):
        as_numbers("dt", dt)
    p = jnp.asarray(inputs.p)
    if p.ndim not in (2, 3):
        raise ValueError(f"inputs must be (T, n) or (S, T, n), got shape {p.shape}")
    seeded = p.ndim == 3
    if not seeded:
        inputs = ObserverInput(*(jnp.asarray(x)[None] for x in inputs))
    S, T, n = inputs.p.shape
    if T < 1 or n < 1 or S < 1:
        raise ValueError(
            f"inputs need at least one seed, sample and joint, got (S, T, n) = {(S, T, n)}"
        )
    for name, x in (("inputs.tau", inputs.tau), ("inputs.beta", inputs.beta)):
        if jnp.shape(x) != (S, T, n):
            raise ValueError(f"{name} has shape {jnp.shape(x)}, inputs.p {(S, T, n)}")
    truth = jnp.asarray(truth)
    if truth.shape != p.shape:
        raise ValueError(f"truth must have the shape of inputs.p {p.shape}, got {truth.shape}")
    truth = truth.reshape(S, T, n)

    def weights(name, w):
        w = jnp.asarray(w)
        if w.shape not in ((T,), (S, T)):
            raise ValueError(f"{name} must be ({T},) or ({S}, {T}), got shape {w.shape}")
        return jnp.broadcast_to(w, (S, T))

    track, quiet = weights("track", track), weights("quiet", quiet)
    onset = jnp.zeros((S, T)) if onset is None else weights("onset", onset)
    g0 = jnp.asarray(g[0])
    if g0.ndim not in (1, 2) or (g0.ndim == 2 and g0.shape[1] not in (1, n)):
        raise ValueError(f"gain leaves must be (B,) or (B, {n}), got shape {g0.shape}")
    B = g0.shape[0]
    g = type(g)(*(jnp.broadcast_to(jnp.asarray(x).reshape(B, -1), (B, n)) for x in g))
    for name, x in zip(g._fields, g, strict=True):
        if name not in spec.may_be_zero:
            check_positive(f"gains.{name}", x)
        elif is_concrete(x) and not np.all(np.asarray(x) >= 0):
            raise ValueError(f"gains.{name} must be >= 0 everywhere (0 gives the SOSM)")
    check_positive("dt", dt)
    if discretization == "explicit":  # backward Euler is stable for any gains > 0
        warn_unstable(gains, dt)
    for name, x in (("inputs.tau", inputs.tau), ("inputs.beta", inputs.beta),
                    ("inputs.p", inputs.p), ("truth", truth)):  # fmt: skip
        check_finite(name, x)
    threshold = jnp.broadcast_to(jnp.asarray(threshold), (n,))
    dtype = inputs.p.dtype
    if fused is None:
        fused = jax.default_backend() == "gpu" and dtype == jnp.float32 and spec.kernel
    elif fused and not spec.kernel:
        raise ValueError(
            f"fused=True: observer {spec.name} was registered without kernel=True (its step "
            "may not run in the fused kernel); use fused=None or False"
        )
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    args = (type(g)(*(cast(x) for x in g)), inputs, truth, cast(track), cast(quiet), cast(onset),
            cast(threshold))  # fmt: skip
    kw = dict(keep=keep, eps=smoothing)

    def scan(*a, directions=(), dt=dt):  # vmap over gain sets, then seeds, of one scan
        one = lambda g, *r: _scan(observer, g, *r, cast(dt), directions=directions, **kw)  # noqa: E731
        per_gain = jax.vmap(one, in_axes=(0,) + (None,) * 6)
        per_seed = jax.vmap(per_gain, in_axes=(None, 0, 0, 0, 0, 0, None))
        return per_seed(*a)

    auto = block == "auto"
    if auto:
        block, num_warps = kernel_shape(B, S, n)[:2]
    if not isinstance(block, int) or isinstance(block, bool) or block < 1 or block & (block - 1):
        raise ValueError(f"block must be a power of two >= 1 or 'auto', got {block!r}")

    def kernel(*a, directions=()):
        shape = KernelShape(block, num_warps)
        if auto:
            shape = kernel_shape(a[0][0].shape[0], S, n, directions=len(directions))
        return _fused(observer, *a, dt, directions=directions, block=shape.block,
                      num_warps=shape.num_warps, prefetch=shape.prefetch,
                      interpret=interpret, **kw)  # fmt: skip

    def lanes(path_fused, directions, a):  # gain sets per chunk: static (shapes are)
        free = fp = None
        if chunk_lanes is not None:
            c = min(int(chunk_lanes), B)
        elif (free := _memory.free_bytes()) is None:
            c = B
        else:  # the arguments already allocated (an eager call) are in use and counted in fp
            free += sum(x.nbytes for x in jax.tree.leaves(a) if is_concrete(x))
            fp = _footprint(observer, path_fused, keep, directions, a, smoothing, scan, free)
            if not isinstance(fp, int):  # the plan so far, should no chunk fit (MemoryError)
                _memory.last_plan = _memory.Plan(B, 0, 0, fp, free)
            c = fp if isinstance(fp, int) else _memory.lanes_per_chunk(fp, B, free)
            c = c // block * block if path_fused and block < c < B else c  # whole programs
        _memory.last_plan = _memory.Plan(B, c, -(-B // c), None if isinstance(fp, int) else fp,
                                         free)  # fmt: skip
        return c

    def chunked(path, path_fused):
        def call(*a, directions=()):
            c = lanes(path_fused, directions, a)
            return _in_chunks(path, c, *a, directions=directions)

        return call

    run = chunked(kernel, True) if fused else chunked(scan, False)
    scan_c = chunked(scan, False)
    primal = lambda *a: tuple(run(*a)[0])  # noqa: E731
    plain_scan = lambda *a: tuple(scan_c(*a)[0])  # noqa: E731
    if derivative == "autodiff" and not fused:
        out = plain_scan(*args)
    else:
        f = jax.custom_jvp(primal)
        if derivative == "autodiff":  # the kernel: the scan's derivative (and primal)
            f.defjvp(lambda primals, tangents: jax.jvp(plain_scan, primals, tangents))
        else:
            f.defjvp(functools.partial(_forward_jvp, run, plain_scan, keep), symbolic_zeros=True)
        out = f(*args)
    stats = _as_stats(keep, out)
    return stats if seeded else Stats(*(None if x is None else x[0] for x in stats))


def _in_chunks(path, chunk, g, *rest, directions=()):
    """``path(g, *rest)`` on the gain sets in chunks of ``chunk``, one after the other.

    A ``fori_loop`` over the chunks inside the traced call (not a Python loop at the edge):
    one compiled chunk whatever their number, run in order by construction (XLA cannot
    overlap two chunks' temporaries), each chunk's results written in place into the
    ``(S, B, n)`` results (no concatenated copy). The last chunk starts at ``B - chunk``, so
    every chunk has the same shape: it recomputes a few lanes of the one before and writes
    the same numbers (every lane is independent), so no padding and no slicing copy."""
    B = g[0].shape[0]
    if chunk >= B:
        return path(g, *rest, directions=directions)
    part = lambda gi: path(gi, *rest, directions=directions)  # noqa: E731
    shapes = jax.eval_shape(part, jax.tree.map(lambda x: x[:chunk], g))
    zeros = jax.tree.map(lambda s: jnp.zeros((s.shape[0], B, *s.shape[2:]), s.dtype), shapes)

    def body(i, results):
        start = jnp.minimum(i * chunk, B - chunk)
        res = part(jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, start, chunk), g))
        return jax.tree.map(lambda r, x: jax.lax.dynamic_update_slice_in_dim(r, x, start, 1),
                            results, res)  # fmt: skip

    return jax.lax.fori_loop(0, -(-B // chunk), body, zeros)


def _footprint(observer, fused, keep, directions, args, eps, scan, free):
    """The :class:`momobs_jax._memory.Footprint` of one call (``args`` as the paths take
    them), or the lane count itself where a bound on it fits without measuring."""
    g, inputs = args[0], args[1]
    B = g[0].shape[0]
    S, T, n = inputs.p.shape
    dtype = jnp.dtype(inputs.p.dtype)
    smooth = [f for f in keep if f in SMOOTH]
    n_out = len(keep) + len(directions) * len(smooth)
    kept_out = n_out + (len(keep) if directions else 0)  # and the JVP's tangents
    common = dict(seeds=S, joints=n, itemsize=dtype.itemsize, gain_fields=len(g))
    kept = _memory.kept_bytes(outputs=kept_out, **common)
    if fused:
        fp = _memory.kernel_footprint(samples=T, rows=3 + len(_needs(keep)), outputs=n_out,
                                      **common)  # fmt: skip
        return fp._replace(kept=kept)
    one = jax.ShapeDtypeStruct((n,), dtype)
    state = jax.eval_shape(observer.init, type(g)(*(one for _ in g)), ObserverInput(one, one, one))
    leaves = -(-sum(x.size for x in jax.tree.leaves(state)) // n)
    carry = _memory.carry_bytes(state_leaves=leaves, sums=len(keep), directions=len(directions),
                                smooth=len(smooth), **common)  # fmt: skip
    signals = S * T * dtype.itemsize * (4 * n + 3)
    bound = _memory.Footprint(signals, _memory.BOUND * carry, kept)
    if bound.total(B) <= _memory.SAFETY * free:
        return B
    sds = lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x))  # noqa: E731
    rest = jax.tree.map(sds, tuple(args[1:]))

    def at(b):  # dt, then the arguments with b gain sets
        lanes = type(g)(*(jax.ShapeDtypeStruct((b, n), x.dtype) for x in g))
        return (jax.ShapeDtypeStruct((), dtype), lanes, *rest)

    key = (observer, keep, tuple(directions), eps, S, T, n, dtype.name, jax.default_backend())
    fn = lambda d, *a: scan(*a, directions=tuple(directions), dt=d)  # noqa: E731
    try:
        fixed, per_lane = _memory.measured(key, fn, at)
    except NotImplementedError:  # a backend without memory_analysis(): the bound
        return bound
    return _memory.Footprint(fixed, per_lane, kept)


def _forward_jvp(run, plain_scan, keep, primals, tangents):
    """The custom JVP of ``observe_stats(..., derivative="forward")``: one pass carrying one
    tangent direction per gain field with a nonzero tangent (a unit tangent on every lane),
    then ``d stats = sum_f (d stats / d g_f) * d g_f`` lane by lane, linear in the tangents
    (so ``jax.grad`` transposes it)."""
    zero = jax.custom_derivatives.SymbolicZero
    dg = tangents[0]
    signal_tangents = jax.tree.leaves(tangents[1:], is_leaf=lambda x: isinstance(x, zero))
    if any(not isinstance(t, zero) for t in signal_tangents):
        # derivatives with respect to the signals: the scan's own forward mode
        dense = [jax.tree.map(lambda p, t: jnp.zeros_like(p) if isinstance(t, zero) else t, p, t,
                              is_leaf=lambda x: isinstance(x, zero))
                 for p, t in zip(primals, tangents, strict=True)]  # fmt: skip
        return jax.jvp(plain_scan, primals, tuple(dense))
    live = [i for i, t in enumerate(dg) if not isinstance(t, zero)]
    out, sens = run(*primals, directions=tuple(live))
    smooth = [f for f in keep if f in SMOOTH]
    tangent = []
    for f, value in zip(keep, out, strict=True):
        if f not in SMOOTH:
            tangent.append(jnp.zeros_like(value))
            continue
        m = smooth.index(f)
        tangent.append(sum(sens[d][m] * dg[i] for d, i in enumerate(live)))
    return tuple(out), tuple(tangent)


def stats_metrics(stats: Stats, track, quiet, onset_start: int | None, dt) -> dict:
    """Per gain set (and seed) and joint: ``rmse`` (tracking), ``noise_std`` (quiet
    window), ``delay`` (s from ``onset_start`` to the first detection, inf if none),
    ``false_alarm`` (fraction of quiet samples above the threshold). ``track``/``quiet``
    are the weights given to :func:`observe_stats` (``(T,)``); a metric whose sums were left
    out (``statistics=...``) is absent."""
    n_track, n_quiet = jnp.sum(jnp.asarray(track)), jnp.sum(jnp.asarray(quiet))
    T = jnp.asarray(track).shape[-1]
    out = {}
    if stats.sse is not None:
        out["rmse"] = jnp.sqrt(mean_of(stats.sse, n_track, None))
    if stats.quiet_s is not None and stats.quiet_ss is not None:
        mean = mean_of(stats.quiet_s, n_quiet, None)  # the sums were accumulated in the loop
        out["noise_std"] = jnp.sqrt(
            jnp.maximum(mean_of(stats.quiet_ss, n_quiet, None) - mean**2, 0.0)
        )
    if stats.alarms is not None:
        out["false_alarm"] = mean_of(stats.alarms, n_quiet, None)
    if onset_start is not None and stats.first is not None:
        out["delay"] = jnp.where(stats.first < T, (stats.first - onset_start) * dt, np.inf)
    return out
