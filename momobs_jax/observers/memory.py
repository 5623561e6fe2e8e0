"""How many lanes (gain sets) of one :func:`momobs_jax.observe_stats` call fit in memory, and
the call run chunk by chunk.

A call's bytes are modelled as a :class:`Footprint`: ``fixed`` bytes whatever the lanes (the
signals and their copies), ``work`` bytes per lane while that lane's chunk runs (its gains,
states, tangents, the temporaries XLA keeps, its outputs) and ``kept`` bytes per lane that
stay for the whole call once the lane axis is split into chunks (its gains and its share of
the results). The whole call needs ``fixed + B * work``; in chunks of ``c`` lanes it needs
``fixed + B * kept + c * work``. :func:`lanes_per_chunk` picks the largest ``c`` that fits
:data:`SAFETY` times the device's free memory (:func:`free_bytes`).

What XLA keeps per lane is measured, not guessed: :func:`measured` compiles the call at two
small lane counts and fits ``memory_analysis()``'s argument + output + temporary bytes with a
line. The Pallas kernel's buffers are all explicit (:func:`kernel_footprint`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Hashable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from momobs_jax.observers.accumulate import SMOOTH, rows_needed
from momobs_jax.observers.inputs import ObserverInput

#: the fraction of the free memory one call may plan to use (allocator slack, other buffers)
SAFETY = 0.85
#: bound on what XLA keeps per lane, in multiples of :func:`carry_bytes` (the tests check
#: the measured bytes against it); a call whose bound fits is not measured at all
BOUND = 32


class Footprint(NamedTuple):
    """Bytes of one call: ``fixed`` + ``work`` per lane (unchunked); ``kept`` per lane stays
    allocated across chunks."""

    fixed: int
    work: int
    kept: int

    def total(self, lanes: int, chunk: int | None = None) -> int:
        """Bytes of the call on ``lanes`` gain sets, in chunks of ``chunk`` (``None``: one)."""
        if chunk is None or chunk >= lanes:
            return self.fixed + lanes * self.work
        return self.fixed + lanes * self.kept + chunk * self.work


def free_bytes(device=None) -> int | None:
    """Bytes free on ``device`` (default: JAX's first device): ``bytes_limit - bytes_in_use``
    of its allocator (GPUs), else the host's available RAM (CPU); ``None`` if unknown."""
    dev = jax.devices()[0] if device is None else device
    try:
        stats = dev.memory_stats()
    except Exception:  # some backends do not implement it
        stats = None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    if dev.platform != "cpu":
        return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def carry_bytes(*, seeds, joints, itemsize, gain_fields, state_leaves, sums, directions, smooth):
    """The bytes per lane nothing can avoid: its gains, and per seed its observer state, its
    sums and, for each tangent direction, the state's and the smooth sums' tangents."""
    per_seed = state_leaves + sums + directions * (state_leaves + smooth)
    return itemsize * joints * (gain_fields + seeds * per_seed)


def kept_bytes(*, seeds, joints, itemsize, gain_fields, outputs):
    """The bytes per lane that stay while the chunks run: its gains and its results."""
    return itemsize * joints * (gain_fields + seeds * outputs)


def kernel_footprint(*, seeds, samples, joints, itemsize, gain_fields, rows, outputs):
    """The Pallas kernel's buffers (the state lives in registers): per lane the gains and
    their float32 copies padded to ``npad`` joints, the padded float32 results and their
    ``(S, B, n)`` slices; fixed, the signals and their padded float32 rows."""
    npad = max(8, 1 << (joints - 1).bit_length())
    tpad = 1 << (samples - 1).bit_length()
    work = (itemsize * joints * gain_fields + 4 * npad * gain_fields
            + seeds * outputs * (4 * npad + itemsize * joints))  # fmt: skip
    signals = seeds * samples * (itemsize * joints * 4 + itemsize * 3 + 4 * joints * 3)
    fixed = signals + seeds * tpad * npad * 4 * rows
    return Footprint(fixed, work, kept_bytes(seeds=seeds, joints=joints, itemsize=itemsize,
                                             gain_fields=gain_fields, outputs=outputs))  # fmt: skip


class Plan(NamedTuple):
    """What a call chose: ``chunk`` of its ``lanes`` gain sets at a time, in ``chunks``
    chunks, from ``footprint`` (``None`` where a bound fitted unmeasured, or
    ``chunk_lanes`` was given) and ``free`` bytes (``None``: unknown or not asked)."""

    lanes: int
    chunk: int
    chunks: int
    footprint: Footprint | None
    free: int | None


#: the last :class:`Plan` observe_stats made (benchmarks and tests read it; nothing else)
last_plan: Plan | None = None

_MEASURED: dict[Hashable, tuple[int, int]] = {}


def compiled_bytes(fn: Callable, *args) -> int:
    """Argument + output + temporary bytes of ``jax.jit(fn)`` compiled for ``args`` (arrays or
    ``jax.ShapeDtypeStruct``), less what the outputs alias."""
    m = jax.jit(fn).lower(*args).compile().memory_analysis()
    if m is None:
        raise NotImplementedError("this backend gives no memory_analysis()")
    used = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
    return int(used - m.alias_size_in_bytes)


def measured(key: Hashable, fn: Callable, args_at: Callable, lanes=(64, 128)) -> tuple[int, int]:
    """``(fixed, per lane)`` bytes of ``fn(*args_at(b))`` from its compiled memory at two lane
    counts ``b`` (a line through both), cached under ``key`` (shapes, dtypes, the statistics:
    whatever changes the compiled call)."""
    if key not in _MEASURED:
        b1, b2 = lanes
        m1, m2 = compiled_bytes(fn, *args_at(b1)), compiled_bytes(fn, *args_at(b2))
        per_lane = max(-(-(m2 - m1) // (b2 - b1)), 1)
        _MEASURED[key] = (max(m1 - b1 * per_lane, 0), per_lane)
    return _MEASURED[key]


def lanes_per_chunk(footprint: Footprint, lanes: int, free: int, *, what: str = "") -> int:
    """The gain sets per chunk: ``lanes`` if the whole call fits ``SAFETY * free`` bytes, else
    the largest chunk that does, balanced so the chunks are (nearly) equal.

    Raises:
      MemoryError: when even one lane per chunk does not fit (the results alone too large).
    """
    budget = int(SAFETY * free)
    if footprint.total(lanes) <= budget:
        return lanes
    fit = (budget - footprint.fixed - lanes * footprint.kept) // footprint.work
    if fit < 1:
        need = footprint.total(lanes, 1)
        raise MemoryError(
            f"observe_stats{what}: the results of {lanes} gain sets need {need / 2**30:.3g} GiB "
            f"even in chunks of one, more than {SAFETY:.0%} of the {free / 2**30:.3g} GiB free: "
            "split the gain sets or seeds over several calls, or keep fewer statistics="
        )
    chunks = -(-lanes // fit)
    return -(-lanes // chunks)


def in_chunks(path, chunk, g, *rest, directions=()):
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


def footprint(observer, fused, keep, directions, args, eps, scan, free):
    """The :class:`momobs_jax.Footprint` of one call (``args`` as the paths take
    them), or the lane count itself where a bound on it fits without measuring."""
    g, inputs = args[0], args[1]
    B = g[0].shape[0]
    S, T, n = inputs.p.shape
    dtype = jnp.dtype(inputs.p.dtype)
    smooth = [f for f in keep if f in SMOOTH]
    n_out = len(keep) + len(directions) * len(smooth)
    kept_out = n_out + (len(keep) if directions else 0)  # and the JVP's tangents
    common = dict(seeds=S, joints=n, itemsize=dtype.itemsize, gain_fields=len(g))
    kept = kept_bytes(outputs=kept_out, **common)
    if fused:
        fp = kernel_footprint(samples=T, rows=3 + len(rows_needed(keep)), outputs=n_out,
                                      **common)  # fmt: skip
        return fp._replace(kept=kept)
    one = jax.ShapeDtypeStruct((n,), dtype)
    state = jax.eval_shape(observer.init, type(g)(*(one for _ in g)), ObserverInput(one, one, one))
    leaves = -(-sum(x.size for x in jax.tree.leaves(state)) // n)
    carry = carry_bytes(state_leaves=leaves, sums=len(keep), directions=len(directions),
                                smooth=len(smooth), **common)  # fmt: skip
    signals = S * T * dtype.itemsize * (4 * n + 3)
    bound = Footprint(signals, BOUND * carry, kept)
    if bound.total(B) <= SAFETY * free:
        return B
    sds = lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x))  # noqa: E731
    rest = jax.tree.map(sds, tuple(args[1:]))

    def at(b):  # dt, then the arguments with b gain sets
        lanes = type(g)(*(jax.ShapeDtypeStruct((b, n), x.dtype) for x in g))
        return (jax.ShapeDtypeStruct((), dtype), lanes, *rest)

    key = (observer, keep, tuple(directions), eps, S, T, n, dtype.name, jax.default_backend())
    fn = lambda d, *a: scan(*a, directions=tuple(directions), dt=d)  # noqa: E731
    try:
        fixed, per_lane = measured(key, fn, at)
    except NotImplementedError:  # a backend without memory_analysis(): the bound
        return bound
    return Footprint(fixed, per_lane, kept)
