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
from momobs_jax.metrics import stats_metrics
from momobs_jax.observers import kernel as _kernel
from momobs_jax.observers import memory as _memory
from momobs_jax.observers.accumulate import (
    DERIVATIVES,
    FIELDS,
    METRICS,
    SMOOTH,
    Stats,
    as_stats,
    scan_one,
    stats_fields,
    stats_scan,
)
from momobs_jax.observers.implicit import check_discretization
from momobs_jax.observers.inputs import ObserverInput
from momobs_jax.observers.kernel import KernelShape, fused_call, kernel_shape, stats_fused
from momobs_jax.observers.nonlinearities import check_eps
from momobs_jax.observers.registry import observer_spec
from momobs_jax.observers.stability import warn_unstable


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
        one = lambda g, *r: scan_one(observer, g, *r, cast(dt), directions=directions, **kw)  # noqa: E731
        per_gain = jax.vmap(one, in_axes=(0,) + (None,) * 6)
        per_seed = jax.vmap(per_gain, in_axes=(None, 0, 0, 0, 0, 0, None))
        return per_seed(*a)

    auto = block == "auto"
    if auto:
        block, num_warps = _kernel.kernel_shape(B, S, n)[:2]
    if not isinstance(block, int) or isinstance(block, bool) or block < 1 or block & (block - 1):
        raise ValueError(f"block must be a power of two >= 1 or 'auto', got {block!r}")

    def kernel(*a, directions=()):
        shape = KernelShape(block, num_warps)
        if auto:
            shape = _kernel.kernel_shape(a[0][0].shape[0], S, n, directions=len(directions))
        return fused_call(observer, *a, dt, directions=directions, block=shape.block,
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
            fp = _memory.footprint(observer, path_fused, keep, directions, a, smoothing, scan, free)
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
            return _memory.in_chunks(path, c, *a, directions=directions)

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
    stats = as_stats(keep, out)
    return stats if seeded else Stats(*(None if x is None else x[0] for x in stats))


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


__all__ = [
    "DERIVATIVES",
    "FIELDS",
    "KernelShape",
    "METRICS",
    "SMOOTH",
    "Stats",
    "kernel_shape",
    "observe_stats",
    "stats_fields",
    "stats_fused",
    "stats_metrics",
    "stats_scan",
]
