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
from momobs_jax.observers.registry import Observer, observer_spec
from momobs_jax.theory.stability import warn_unstable


class Stats(NamedTuple):
    """Accumulated statistics, each ``(B, n)`` (or ``(S, B, n)`` with a seed axis)."""

    sse: jax.Array
    quiet_s: jax.Array
    quiet_ss: jax.Array
    first: jax.Array  # sample index of the first detection in the onset window; T if none
    alarms: jax.Array  # quiet samples above the threshold


def _accumulate(acc, est, k, tr, wt, wq, wo, thr, never):
    sse, qs, qq, first, alarms = acc
    over = jnp.abs(est) > thr
    sse = sse + wt * (est - tr) ** 2
    qs, qq = qs + wq * est, qq + wq * est**2
    first = jnp.minimum(first, jnp.where(over & (wo > 0), k, never))
    alarms = alarms + jnp.where(over, wq, 0 * wq)
    return sse, qs, qq, first, alarms


def stats_scan(observer: Observer, gains, inputs: ObserverInput, truth, track, quiet, onset,
               threshold, dt) -> Stats:  # fmt: skip
    """Reference path: one gain set (the observer's gain pytree, ``(n,)`` leaves), one
    trajectory, one scan of the observer's own ``step``."""
    T = inputs.p.shape[0]
    dtype = inputs.p.dtype
    never = jnp.asarray(T, dtype)

    def body(carry, x):
        state, acc = carry
        tau, beta, p, tr, wt, wq, wo, k = x
        state, est = observer.step(gains, state, ObserverInput(tau, beta, p), dt)
        return (state, _accumulate(acc, est.tau_ext, k, tr, wt, wq, wo, threshold, never)), None

    z = jnp.zeros_like(inputs.p[0])
    init = (observer.init(gains, ObserverInput(*(x[0] for x in inputs))), (z, z, z, z + never, z))
    ks = jnp.arange(T, dtype=dtype)
    xs = (inputs.tau, inputs.beta, inputs.p, truth, track, quiet, onset, ks)
    (_, acc), _ = jax.lax.scan(body, init, xs)
    return Stats(*acc)


def stats_fused(observer: Observer, gains, inputs: ObserverInput, truth, track, quiet,
                onset, threshold, dt, *, block: int = 128, num_warps: int = 4,
                interpret: bool = False) -> Stats:  # fmt: skip
    """One Pallas kernel: each program observes ``block`` gain sets of one seed over the
    whole signal, the state and the sums in registers, stepping with the observer's own
    ``init``/``step`` (the functions :func:`momobs_jax.rollout` scans) on the loaded rows.

    Arguments as :func:`observe_stats` after normalisation: ``gains`` the observer's gain
    pytree with ``(B, n)`` leaves, signals ``(S, T, n)``, weights ``(S, T)``, ``threshold``
    ``(n,)``. Gain sets are padded to a multiple of ``block``, joints and time to powers of
    two (Triton blocks).
    ``interpret=True`` runs the kernel on any backend (the tests, on the CPU)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as pltriton

    B, n = gains[0].shape
    S, T = track.shape
    npad = max(8, 1 << (n - 1).bit_length())
    tpad = 1 << (T - 1).bit_length()  # the loop stops at T
    bpad = -(-B // block) * block
    f32 = jnp.float32
    # padded gain sets repeat the last one (their results are dropped); padded joints are 0
    lanes_g = [jnp.pad(x.astype(f32), ((0, bpad - B), (0, 0)), mode="edge") for x in gains]
    lanes_g = [jnp.pad(x, ((0, 0), (0, npad - n))) for x in lanes_g]
    rows = [x.astype(f32) for x in (inputs.tau, inputs.beta, inputs.p, truth)]
    # per-sample weights as (S, T, npad) rows too: a row load is all the kernel does
    rows += [jnp.broadcast_to(w.astype(f32)[:, :, None], (S, T, n)) for w in (track, quiet, onset)]
    sig = [jnp.pad(x, ((0, 0), (0, tpad - T), (0, npad - n))) for x in rows]
    thr = jnp.pad(jnp.asarray(threshold, f32)[None, :], ((0, 0), (0, npad - n)))
    dt32, never = float(dt), float(T)  # Python numbers: literals in the kernel

    def kernel(*refs):
        ng = len(lanes_g)
        gk = type(gains)(*(r[...] for r in refs[:ng]))
        tau_r, beta_r, p_r, tr_r, wt_r, wq_r, wo_r, thr_r = refs[ng : ng + 8]
        outs = refs[ng + 8 :]
        thr_k = thr_r[...]
        signals = (tau_r, beta_r, p_r)
        # the first sample on every lane, so that the state is (block, npad) from the start
        first = ObserverInput(
            *(jnp.broadcast_to(r[pl.ds(0, 1), :], (block, npad)) for r in signals)
        )
        z = jnp.zeros((block, npad), f32)

        def body(k, carry):
            state, acc = carry
            row = lambda ref: ref[pl.ds(k, 1), :]  # noqa: E731  (1, npad), broadcast over gains
            state, est = observer.step(gk, state, ObserverInput(*(row(r) for r in signals)), dt32)
            kf = k.astype(f32)
            acc = _accumulate(acc, est.tau_ext, kf, row(tr_r), row(wt_r), row(wq_r), row(wo_r),
                              thr_k, never)  # fmt: skip
            return state, acc

        init = (observer.init(gk, first), (z, z, z, z + never, z))
        _, acc = jax.lax.fori_loop(0, T, body, init)
        for ref, value in zip(outs, acc, strict=True):
            ref[...] = value

    lanes = pl.BlockSpec((block, npad), lambda s, i: (i, 0))
    whole = pl.BlockSpec((None, tpad, npad), lambda s, i: (s, 0, 0))
    one = pl.BlockSpec((1, npad), lambda s, i: (0, 0))
    out_spec = pl.BlockSpec((None, block, npad), lambda s, i: (s, i, 0))
    out = jax.ShapeDtypeStruct((S, bpad, npad), f32)
    res = pl.pallas_call(
        kernel,
        grid=(S, bpad // block),
        in_specs=[lanes] * len(lanes_g) + [whole] * 7 + [one],
        out_specs=[out_spec] * 5,
        out_shape=[out] * 5,
        interpret=interpret,
        compiler_params=None if interpret else pltriton.CompilerParams(num_warps=num_warps),
    )(*lanes_g, *sig, thr)
    return Stats(*(x[:, :B, :n] for x in res))


def observe_stats(gains, inputs: Validated[ObserverInput], truth, track, quiet, dt, *, onset=None,
                  threshold=3.0, fused=None, block=128, num_warps=4,
                  interpret=False, discretization="explicit") -> Stats:  # fmt: skip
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
      fused: ``True`` for the Pallas kernel, ``False`` for ``vmap(lax.scan)``; ``None``
        (default) picks the kernel on a GPU in float32 and the scan elsewhere. The kernel
        has no derivative of its own: under ``jax.grad``/``jvp`` the derivative (and the
        primal) come from the scan path, automatically.
      block, num_warps: the kernel's gain sets per program and warps per program.
      interpret: run the kernel in Pallas interpret mode (any backend, slow; for tests).
      discretization: ``"explicit"`` or ``"implicit"`` for the SOSM/SOSML, as in
        :func:`momobs_jax.observe` (both paths run the same step functions).

    Returns:
      :class:`Stats` with ``(B, n)`` leaves, ``(S, B, n)`` with a seed axis.
      :func:`stats_metrics` turns them into RMSE, noise std, delay and false-alarm rate.
    """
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
        fused = jax.default_backend() == "gpu" and dtype == jnp.float32
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    args = (type(g)(*(cast(x) for x in g)), inputs, truth, cast(track), cast(quiet), cast(onset),
            cast(threshold))  # fmt: skip
    one = functools.partial(stats_scan, observer)
    per_gain = jax.vmap(one, in_axes=(0,) + (None,) * 7)
    per_seed = jax.vmap(per_gain, in_axes=(None, 0, 0, 0, 0, 0, None, None))
    scan = lambda *a: per_seed(*a, cast(dt))  # noqa: E731
    if fused:

        @jax.custom_jvp
        def kernel(*a):
            return stats_fused(observer, *a, dt, block=block, num_warps=num_warps,
                               interpret=interpret)  # fmt: skip

        kernel.defjvp(lambda primals, tangents: jax.jvp(scan, primals, tangents))
        out = kernel(*args)
    else:
        out = scan(*args)
    return out if seeded else Stats(*(x[0] for x in out))


def stats_metrics(stats: Stats, track, quiet, onset_start: int | None, dt) -> dict:
    """Per gain set (and seed) and joint: ``rmse`` (tracking), ``noise_std`` (quiet
    window), ``delay`` (s from ``onset_start`` to the first detection, inf if none),
    ``false_alarm`` (fraction of quiet samples above the threshold). ``track``/``quiet``
    are the weights given to :func:`observe_stats` (``(T,)``)."""
    n_track, n_quiet = jnp.sum(jnp.asarray(track)), jnp.sum(jnp.asarray(quiet))
    mean = mean_of(stats.quiet_s, n_quiet, None)  # the sums were accumulated in the loop
    T = jnp.asarray(track).shape[-1]
    out = {
        "rmse": jnp.sqrt(mean_of(stats.sse, n_track, None)),
        "noise_std": jnp.sqrt(jnp.maximum(mean_of(stats.quiet_ss, n_quiet, None) - mean**2, 0.0)),
        "false_alarm": mean_of(stats.alarms, n_quiet, None),
    }
    if onset_start is not None:
        out["delay"] = jnp.where(stats.first < T, (stats.first - onset_start) * dt, np.inf)
    return out
