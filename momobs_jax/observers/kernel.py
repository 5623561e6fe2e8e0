"""The fused kernel of :func:`momobs_jax.observe_stats` and its program shapes.

One Pallas (Triton) kernel holds the whole time loop: each program observes a block of gain
sets of one seed, the state and the sums in registers, stepping with the observer's own
``init``/``step`` on the rows it loads (:mod:`momobs_jax.observers.accumulate`'s loop body), so
its numbers are those of the scan. :func:`kernel_shape` is the program shape as measured on
GPUs (benchmarks/RESULTS.md).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from momobs_jax.observers.accumulate import (
    FIELDS,
    SMOOTH,
    Stats,
    as_stats,
    loop_body,
    rows_needed,
    start_state,
    stats_fields,
)
from momobs_jax.observers.inputs import ObserverInput
from momobs_jax.observers.registry import Observer


def fused_call(observer, gains, inputs, truth, track, quiet, onset, threshold, dt, *, keep=FIELDS,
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
    names = ("tau", "beta", "p", *sorted(rows_needed(keep)))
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
            new = loop_body(observer, eps, keep, dirs, gk, rows, k.astype(f32), thr_k, never, dt32,
                        state_acc)  # fmt: skip
            return (new, load(jnp.minimum(k + 1, tpad - 1))) if prefetch else new

        init = start_state(observer, keep, dirs, gk, first, z, never)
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
    acc, _ = fused_call(observer, gains, inputs, truth, track, quiet, onset, threshold, dt,
                    keep=keep, eps=eps, block=block, num_warps=num_warps,
                    interpret=interpret)  # fmt: skip
    return as_stats(keep, acc)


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
