"""Observer statistics without storing the estimate: the time loop accumulates the metrics.

For large gain sweeps (``B`` gain sets observing one trajectory, SPEC section 2), the
``(B, T, n)`` estimate need not exist: :func:`observe_stats` runs the SOSML/SOSM recursion
and accumulates, per gain set and joint,

    sse      = sum_k track_k (sigma_k - tau_e,k)^2       (tracking)
    quiet_s  = sum_k quiet_k sigma_k,   quiet_ss = sum_k quiet_k sigma_k^2   (noise)

Two paths give the same numbers: the reference, ``vmap`` over gain sets of one
``lax.scan`` (:func:`stats_scan`), and, on GPUs, one Pallas kernel holding the whole time
loop with the state in registers (:func:`stats_fused`). The dynamics (``inputs``) are
computed once and shared by every gain set.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from momobs_jax._gains import SOSMGains, SOSMLGains, as_sosml
from momobs_jax._inputs import ObserverInput
from momobs_jax._switching import sqrt_sign


class Stats(NamedTuple):
    """Accumulated statistics, each ``(B, n)``."""

    sse: jax.Array
    quiet_s: jax.Array
    quiet_ss: jax.Array


def _step(g, e_state, tau, beta, p, dt):
    p_hat, sigma = e_state
    e = p_hat - p
    p_hat_dot = tau + beta - g.T1 * sqrt_sign(e) - g.T2 * e + sigma  # eq. (10a)
    sigma_dot = -g.S1 * jnp.sign(e) - g.S2 * e  # eq. (10b)
    return p_hat + dt * p_hat_dot, sigma + dt * sigma_dot


def stats_scan(gains: SOSMLGains, inputs: ObserverInput, truth, track, quiet, dt) -> Stats:
    """Reference path: one gain set (leaves ``(n,)``), one ``lax.scan``."""

    def body(carry, x):
        p_hat, sigma, sse, qs, qq = carry
        tau, beta, p, tr, wt, wq = x
        sse = sse + wt * (sigma - tr) ** 2
        qs, qq = qs + wq * sigma, qq + wq * sigma**2
        p_hat, sigma = _step(gains, (p_hat, sigma), tau, beta, p, dt)
        return (p_hat, sigma, sse, qs, qq), None

    z = jnp.zeros_like(inputs.p[0])
    init = (inputs.p[0], z, z, z, z)
    xs = (inputs.tau, inputs.beta, inputs.p, truth, track, quiet)
    (_, _, sse, qs, qq), _ = jax.lax.scan(body, init, xs)
    return Stats(sse, qs, qq)


def stats_fused(gains: SOSMLGains, inputs: ObserverInput, truth, track, quiet, dt, *,
                block: int = 128, interpret: bool = False) -> Stats:  # fmt: skip
    """One Pallas kernel: each program observes ``block`` gain sets over the whole signal.

    ``gains`` leaves are ``(B, n)``; ``B`` a multiple of ``block``; joints padded to a power
    of two inside. ``interpret=True`` runs the kernel on any backend (tests on the CPU)."""
    from jax.experimental import pallas as pl

    B, n = gains.S1.shape
    T = inputs.p.shape[0]
    npad = max(8, 1 << (n - 1).bit_length())
    if B % block:
        raise ValueError(f"the number of gain sets ({B}) must be a multiple of block = {block}")
    tpad = 1 << (T - 1).bit_length()  # Triton blocks are powers of two; the loop stops at T
    pad = lambda x: jnp.pad(x, ((0, 0), (0, npad - n)))  # noqa: E731
    g = [pad(x.astype(jnp.float32)) for x in (gains.S1, gains.T1, gains.S2, gains.T2)]
    rows = [x.astype(jnp.float32) for x in (inputs.tau, inputs.beta, inputs.p, truth)]
    # the weights as (T, npad) rows too: a row load is all the kernel does (no slicing)
    rows += [jnp.broadcast_to(jnp.asarray(w, jnp.float32)[:, None], (T, n)) for w in (track, quiet)]
    sig = [jnp.pad(x, ((0, tpad - T), (0, npad - n))) for x in rows]
    dt32 = float(dt)  # a Python number: a literal in the kernel, not a captured array

    def kernel(s1_ref, t1_ref, s2_ref, t2_ref, tau_ref, beta_ref, p_ref, tr_ref, wt_ref, wq_ref,
               sse_ref, qs_ref, qq_ref):  # fmt: skip
        gk = SOSMLGains(s1_ref[...], t1_ref[...], s2_ref[...], t2_ref[...])
        p0 = jnp.broadcast_to(p_ref[pl.ds(0, 1), :], (block, npad))
        z = jnp.zeros((block, npad), jnp.float32)

        def body(k, carry):
            p_hat, sigma, sse, qs, qq = carry
            row = lambda ref: ref[pl.ds(k, 1), :]  # noqa: E731  (1, npad), broadcast over gains
            tau, beta, p, tr = row(tau_ref), row(beta_ref), row(p_ref), row(tr_ref)
            wt, wq = row(wt_ref), row(wq_ref)
            sse = sse + wt * (sigma - tr) ** 2
            qs, qq = qs + wq * sigma, qq + wq * sigma**2
            e = p_hat - p
            p_hat_dot = (
                tau + beta - gk.T1 * (jnp.sign(e) * jnp.sqrt(jnp.abs(e))) - gk.T2 * e + sigma
            )
            sigma_dot = -gk.S1 * jnp.sign(e) - gk.S2 * e
            return p_hat + dt32 * p_hat_dot, sigma + dt32 * sigma_dot, sse, qs, qq

        _, _, sse, qs, qq = jax.lax.fori_loop(0, T, body, (p0, z, z, z, z))
        sse_ref[...], qs_ref[...], qq_ref[...] = sse, qs, qq

    lanes = pl.BlockSpec((block, npad), lambda i: (i, 0))
    whole = pl.BlockSpec((tpad, npad), lambda i: (0, 0))
    out = jax.ShapeDtypeStruct((B, npad), jnp.float32)
    sse, qs, qq = pl.pallas_call(
        kernel,
        grid=(B // block,),
        in_specs=[lanes] * 4 + [whole] * 6,
        out_specs=[lanes] * 3,
        out_shape=[out] * 3,
        interpret=interpret,
    )(*g, *sig)
    return Stats(sse[:, :n], qs[:, :n], qq[:, :n])


def observe_stats(gains, inputs: ObserverInput, truth, track, quiet, dt, *, fused=None,
                  block: int = 128) -> Stats:  # fmt: skip
    """Tracking and noise statistics of ``B`` gain sets (SOSML or SOSM, leaves ``(B, n)``)
    on one trajectory, without storing any estimate.

    Args:
      gains: ``SOSMLGains`` / ``SOSMGains`` with leaves ``(B, n)`` (or ``(B,)``).
      inputs: ``ObserverInput``, ``(T, n)``; truth: ``(T, n)``; track, quiet: ``(T,)``.
      dt: sample period.
      fused: ``True`` for the Pallas kernel, ``False`` for ``vmap(lax.scan)``; ``None``
        (default) picks the kernel on a GPU when ``B`` is a multiple of ``block``.

    Returns:
      :class:`Stats` with ``(B, n)`` leaves. Noise std in the quiet window is
      ``sqrt(quiet_ss / m - (quiet_s / m)^2)`` with ``m = sum(quiet)``.
    """
    if not isinstance(gains, (SOSMGains, SOSMLGains)):
        raise TypeError("observe_stats covers the sliding-mode observers (SOSM, SOSML)")
    g = as_sosml(gains)
    n = inputs.p.shape[1]
    B = jnp.shape(g.S1)[0]
    g = SOSMLGains(*(jnp.broadcast_to(jnp.asarray(x).reshape(B, -1), (B, n)) for x in g))
    if fused is None:
        fused = jax.default_backend() == "gpu" and B % block == 0
    if fused:
        return stats_fused(g, inputs, truth, track, quiet, dt, block=block)
    dtype = inputs.p.dtype
    g = SOSMLGains(*(x.astype(dtype) for x in g))
    return jax.vmap(stats_scan, in_axes=(0, None, None, None, None, None))(
        g, inputs, truth, track, quiet, jnp.asarray(dt, dtype)
    )
