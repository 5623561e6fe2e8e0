"""observe_stats split over its gain sets when the whole call would not fit in memory: chunked
results bit-identical to the whole call (scan, and the kernel in Pallas interpret mode),
derivatives equal, the bytes estimate (momobs_jax.observers.memory) measured from XLA's own
memory_analysis and the automatic split when the device is said to have little memory."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.observers import memory as _memory
from momobs_jax.observers.stats import Stats

DT = 1e-3
T, N, B, S = 120, 7, 13, 2  # B prime: no chunk size divides it (the last chunk overlaps)


def _problem(T=T, B=B, S=S):
    rng = np.random.default_rng(3)
    t = np.arange(T) * DT
    tau_e = np.where(t[:, None] > 0.03, 5.0 * (np.arange(N) + 1) / N, 0.0)
    tau, beta = rng.normal(size=(S, T, N)), rng.normal(size=(S, T, N))
    p = np.concatenate(
        [np.zeros((S, 1, N)), np.cumsum((tau + beta + tau_e)[:, :-1], axis=1) * DT], axis=1
    )
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    S1 = rng.uniform(20, 200, (B, N))
    sosml = mo.SOSMLGains(*map(f, (S1, 1.8 * np.sqrt(S1), rng.uniform(100, 2000, (B, N)),
                                    rng.uniform(10, 90, (B, N)))))  # fmt: skip
    return dict(
        SOSML=sosml, FO=mo.FirstOrderGains(f(rng.uniform(10, 100, (B, N)))),
        inputs=mo.ObserverInput(f(tau), f(beta), f(p)),
        truth=f(np.broadcast_to(tau_e, (S, T, N))), track=f(t > 0.06),
        quiet=f(t < 0.05),  # past the onset: alarms counted too
        onset=f((t >= 0.03) & (t < 0.08)),
    )  # fmt: skip


@pytest.fixture(scope="module")
def pb():
    return _problem()


def _stats(pb, gains, **kw):
    return mo.observe_stats(gains, pb["inputs"], pb["truth"], pb["track"], pb["quiet"], DT,
                            onset=pb["onset"], threshold=1.5, **kw)  # fmt: skip


def _same(a, b):
    for name, x, y in zip(a._fields, a, b, strict=True):
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)


@pytest.mark.parametrize("kind", ["SOSML", pytest.param("FO", marks=pytest.mark.slow)])
def test_chunked_statistics_are_bit_identical_to_the_whole_call(kind, pb):
    whole = _stats(pb, pb[kind], fused=False)
    assert np.any(np.asarray(whole.first) < T) and np.any(np.asarray(whole.alarms) > 0)
    for chunk in (1, 5, 6, 12, B, 100):  # 13 = 2*5 + 3 = 2*6 + 1 = 12 + 1: overlapping last
        _same(_stats(pb, pb[kind], fused=False, chunk_lanes=chunk), whole)
        assert _memory.last_plan.chunks == -(-B // chunk)
    # chunks of 4: the CPU's code for 4 lanes rounds a sum's last bit unlike for 13 lanes
    # (so do unchunked calls on 4 lanes); the chunked call is the calls on its chunks, bit
    # for bit (chunks from 0, 4, 8 and the last from B - 4), and the whole call to round-off
    got = _stats(pb, pb[kind], fused=False, chunk_lanes=4)
    parts = [_stats(pb, jax.tree.map(lambda x, s=s: x[s : s + 4], pb[kind]), fused=False)
             for s in (0, 4, 8, 9)]  # fmt: skip
    stitched = Stats(*(np.concatenate([p[i][:, :4] for p in parts[:2]] + [parts[2][i][:, :1],
                                                                          parts[3][i]], axis=1)
                       for i in range(5)))  # fmt: skip
    _same(got, stitched)
    for x, y in zip(got, whole, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6)
    if kind == "FO":
        return
    _same(_stats(pb, pb[kind], fused=False, chunk_lanes=5, statistics=("rmse",)),
          _stats(pb, pb[kind], fused=False, statistics=("rmse",)))  # fmt: skip
    # inside a caller's jit, and under a caller's vmap (over two sets of B gain sets)
    jitted = jax.jit(lambda g: _stats(pb, g, fused=False, chunk_lanes=5))
    _same(jitted(pb[kind]), whole)
    two = jax.tree.map(lambda x: jnp.stack([x, x[::-1]]), pb[kind])
    both = jax.vmap(lambda g: _stats(pb, g, fused=False, chunk_lanes=5))(two)
    reverse = jax.tree.map(lambda x: x[::-1], pb[kind])
    _same(jax.tree.map(lambda x: x[1], both), _stats(pb, reverse, fused=False))


def test_chunked_kernel_in_interpret_mode_is_bit_identical(pb):
    kw = dict(fused=True, interpret=True, block=4)
    _same(_stats(pb, pb["SOSML"], chunk_lanes=6, **kw), _stats(pb, pb["SOSML"], **kw))


@pytest.mark.parametrize("kind,derivative", [("SOSML", "forward"), ("FO", "autodiff")])
def test_gradients_through_the_chunked_call_equal_the_whole_call(kind, derivative, pb):
    def total(g, chunk):
        st = mo.observe_stats(g, pb["inputs"], pb["truth"], pb["track"] + 0.5, pb["quiet"], DT,
                              smoothing=1e-3, fused=False, derivative=derivative,
                              chunk_lanes=chunk)  # fmt: skip
        return jnp.sum(st.sse) + jnp.sum(st.quiet_ss)

    want = jax.grad(total)(pb[kind], None)
    got = jax.grad(total)(pb[kind], 4)  # round-off: sums of per-sample tangents cancel, and 4
    for name, x, y in zip(want._fields, got, want, strict=True):  # lanes round unlike 13
        y = np.asarray(y)
        assert np.all(y != 0), name
        np.testing.assert_allclose(np.asarray(x), y, rtol=1e-6, atol=1e-6 * np.abs(y).max(),
                                   err_msg=name)  # fmt: skip


def test_one_gain_set(pb):
    one = jax.tree.map(lambda x: x[4:5], pb["SOSML"])
    whole = _stats(pb, pb["SOSML"], fused=False)
    got = _stats(pb, one, fused=False, chunk_lanes=1)
    _same(got, jax.tree.map(lambda x: x[:, 4:5], whole))


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "4", np.float32(4.0)])
def test_chunk_lanes_must_be_a_positive_integer(bad, pb):
    with pytest.raises(ValueError, match=r"chunk_lanes must be None \(automatic\) or a positive"):
        _stats(pb, pb["FO"], fused=False, chunk_lanes=bad)


def test_compiled_bytes_of_a_known_call():
    """argument + output bytes of an elementwise call: 4 bytes per float32, in and out."""
    x = jax.ShapeDtypeStruct((1000,), jnp.float32)
    assert _memory.compiled_bytes(lambda x: jnp.sin(x) * 2, x) == 8000
    assert _memory.compiled_bytes(lambda x: x.sum(), x) >= 4004


def _plan(pb, gains, free, **kw):
    """The plan observe_stats makes for ``gains`` when the device has ``free`` bytes (traced
    only: ``jax.eval_shape`` runs nothing)."""
    pretend = lambda device=None: free  # noqa: E731
    old, _memory.free_bytes = _memory.free_bytes, pretend
    try:
        jax.eval_shape(lambda g: _stats(pb, g, fused=False, **kw), gains)
    finally:
        _memory.free_bytes = old
    return _memory.last_plan


def _measured(pb, gains, **kw):
    """The measured footprint (the plan for a device of 1 byte, which cannot be made)."""
    with pytest.raises(MemoryError, match="observe_stats: the results of"):
        _plan(pb, gains, 1, **kw)
    assert _memory.last_plan.chunks == 0
    return _memory.last_plan.footprint


def test_measured_bytes_per_lane_are_within_the_bound_and_linear(pb):
    """What XLA keeps per lane (two compiles) is at least the state and sums and at most the
    unmeasured bound; the line through 64 and 128 lanes predicts a 300-lane call's bytes."""
    for kind, kw, dirs in [("SOSML", {}, 0), ("FO", {}, 0), ("SOSML", {"statistics": "rmse"}, 0)]:
        fp = _measured(pb, pb[kind], **kw)
        leaves = 2 if kind == "SOSML" else 1
        sums = 1 if kw else 5
        size = dict(seeds=S, joints=N, itemsize=4, gain_fields=len(pb[kind]))
        carry = _memory.carry_bytes(state_leaves=leaves, sums=sums, directions=dirs, smooth=0,
                                    **size)  # fmt: skip
        assert carry <= fp.work <= _memory.BOUND * carry, (kind, kw, fp, carry)
    g300 = jax.tree.map(lambda x: jnp.tile(x, (24, 1))[:300], pb["SOSML"])
    fp = _measured(pb, pb["SOSML"])
    sig = {k: pb[k] for k in ("inputs", "truth", "track", "quiet", "onset")}
    whole = _memory.compiled_bytes(  # the signals as arguments, as measured
        lambda g, sig: _stats(sig, g, fused=False, chunk_lanes=300), g300, sig
    )
    assert abs(fp.total(300) - whole) <= 0.05 * whole, (fp.total(300), whole)


def test_estimate_grows_with_lanes_and_samples():
    fps = [_measured(pb, pb["SOSML"]) for pb in (_problem(T=t) for t in (40, 80, 160))]
    for a, b in zip(fps, fps[1:], strict=False):
        assert a.fixed < b.fixed and a.work <= b.work, (a, b)
        assert a.total(1000) < b.total(1000)
    totals = [fps[0].total(b) for b in (1, 10, 100, 1000)]
    assert totals == sorted(totals) and len(set(totals)) == 4
    # chunks keep the results apart from the chunk's own: worth it below B (work-kept)/work
    chunked = [fps[0].total(1000, c) for c in (1, 10, 100, 999)]
    assert chunked == sorted(chunked) and chunked[2] < fps[0].total(1000) < chunked[3]


def test_automatic_split_when_the_device_has_little_memory(pb):
    big = _plan(pb, pb["SOSML"], 1 << 40)  # a bound that fits: nothing measured, one chunk
    assert (big.chunk, big.chunks, big.footprint) == (B, 1, None)
    fp = _measured(pb, pb["SOSML"])
    free = int(fp.total(B, 5) / _memory.SAFETY) + 1  # room for chunks of 5, not 6 lanes
    plan = _plan(pb, pb["SOSML"], free)
    assert (plan.chunks, plan.chunk) == (3, 5) and plan.free == free
    assert fp.total(B, plan.chunk) <= _memory.SAFETY * free < fp.total(B)
    # an eager call's arguments are already in use: given back to the free bytes (the
    # footprint counts them), at least the gains and signals, at most those and the weights
    held = sum(x.nbytes for x in jax.tree.leaves((pb["SOSML"], pb["inputs"], pb["truth"])))
    weights = 3 * S * T * 4 + N * 4  # the (S, T) weights and the threshold, as cast
    old = _memory.free_bytes
    try:
        _memory.free_bytes = lambda device=None: free
        _stats(pb, pb["SOSML"], fused=False)
        credit = _memory.last_plan.free - free
        assert held <= credit <= held + weights, (credit, held)
        _memory.free_bytes = lambda device=None: free - credit  # the same plan as traced
        got = _stats(pb, pb["SOSML"], fused=False)
        assert (_memory.last_plan.chunks, _memory.last_plan.chunk) == (3, 5)
    finally:
        _memory.free_bytes = old
    _same(got, _stats(pb, pb["SOSML"], fused=False))
    with pytest.raises(MemoryError, match="observe_stats: the results of 13 gain sets need"):
        _plan(pb, pb["SOSML"], int(fp.total(B, 1) / _memory.SAFETY) - 1)


def test_free_bytes_of_this_host():
    free = _memory.free_bytes()
    with open("/proc/meminfo") as f:
        total = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemTotal"))
    assert free is not None and 0 < free <= total
