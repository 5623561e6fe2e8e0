"""Observer statistics accumulated in the loop: the scan path against observe() and the
metrics module, the Pallas kernel (interpret mode on the CPU) against the scan path bit for
bit, and the kernel's lowering to Triton for CUDA (what failed once on a real GPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax import metrics
from momobs_jax.observers.kernel import fused_call
from momobs_jax.observers.registry import observer_spec
from momobs_jax.observers.stats import observe_stats, stats_fused, stats_metrics

DT = 1e-3
T, N, B, S = 400, 7, 100, 3  # B not a multiple of the kernel block: padding is exercised


def _problem(dtype):
    rng = np.random.default_rng(0)
    t = np.arange(T) * DT
    tau_e = np.where(t[:, None] > 0.1, 5.0 * (np.arange(N) + 1) / N, 0.0)
    tau, beta = rng.normal(size=(S, T, N)), rng.normal(size=(S, T, N))
    p = np.concatenate(
        [np.zeros((S, 1, N)), np.cumsum((tau + beta + tau_e)[:, :-1], axis=1) * DT], axis=1
    )
    inputs = mo.ObserverInput(*(jnp.asarray(x, dtype) for x in (tau, beta, p)))
    S1 = rng.uniform(20, 200, (B, N))
    S2, T2 = rng.uniform(100, 2000, (B, N)), rng.uniform(10, 90, (B, N))
    sosml = mo.SOSMLGains(*(jnp.asarray(x, dtype) for x in (S1, 1.8 * np.sqrt(S1), S2, T2)))
    fo = mo.FirstOrderGains(jnp.asarray(rng.uniform(10, 100, (B, N)), dtype))
    w = lambda m: jnp.asarray(m, dtype)  # noqa: E731
    truth = jnp.broadcast_to(jnp.asarray(tau_e, dtype), (S, T, N))
    sosm = mo.SOSMGains(sosml.S1, sosml.T1)  # runs as the SOSML with S2 = T2 = 0 (registry)
    ffo = mo.FilteredFOGains(fo.K, jnp.asarray(rng.uniform(50, 300, (B, N)), dtype))
    mo2 = mo.SecondOrderGains(*(jnp.asarray(rng.uniform(*r, (B, N)), dtype)
                                for r in ((40, 200), (10, 50))))  # fmt: skip
    Q, R = np.exp(rng.uniform(np.log(1e-4), np.log(1e-1), (2, B, N))) * [[[1.0]], [[1e-4]]]
    eso = mo.ESOGains(jnp.asarray(rng.uniform(20, 150, (B, N)), dtype))
    dob = mo.DOBGains(fo.K)
    kf = mo.KalmanGains(jnp.asarray(Q, dtype), jnp.asarray(R, dtype))
    kfss = mo.SteadyKalmanGains(*(jnp.asarray(x, dtype) for x in mo.steady_kalman_gains(Q, R, DT)))
    return dict(
        sosml=sosml, sosm=sosm, fo=fo, ffo=ffo, mo2=mo2, eso=eso, dob=dob, kf=kf, kfss=kfss,
        inputs=inputs,
        truth=truth, t=t,
        track=w(t > 0.3), quiet=w(t < 0.1), onset=w((t >= 0.1) & (t < 0.2)),
    )  # fmt: skip


@pytest.fixture(scope="module")
def f32():
    return _problem(jnp.float32)


CASES = ["sosml", "sosm", "fo", "sosml_implicit", "ffo", "mo2", "eso", "dob", "kf", "kfss"]
#: the cases of the first-order family beyond FO, run in `make test` only where a
#: parametrisation is costly
LINEAR = ("ffo", "mo2", "eso", "dob", "kf", "kfss")


def _case(pb, which):
    """Gains and discretisation of a test case (the implicit SOSML runs the same gains)."""
    return pb[which.removesuffix("_implicit")], "implicit" if "implicit" in which else "explicit"


@pytest.mark.parametrize(
    "which",
    [c if c not in ("sosm", *LINEAR) else pytest.param(c, marks=pytest.mark.slow) for c in CASES],
)
def test_scan_statistics_equal_observe_and_the_metrics_module(which, x64):
    pb = _problem(jnp.float64)
    (gains, disc), inputs, truth, t = _case(pb, which), pb["inputs"], pb["truth"], pb["t"]
    threshold = 2.0
    stats = observe_stats(gains, inputs, truth, pb["track"], pb["quiet"], DT, onset=pb["onset"],
                          threshold=threshold, fused=False, discretization=disc)  # fmt: skip
    assert stats.sse.shape == (S, B, N)
    one = lambda g, x: mo.observe(g, x, DT, discretization=disc).tau_ext  # noqa: E731
    est = jax.vmap(lambda x: jax.vmap(lambda g: one(g, x))(gains))(inputs)
    got = stats_metrics(stats, pb["track"], pb["quiet"], onset_start=100, dt=DT)
    e, tr = est[1, 7], truth[1]  # one seed, one gain set, every joint (independent code)
    for j in range(N):
        want_rmse = metrics.rmse(e[:, j], tr[:, j], pb["track"])
        want_std = metrics.noise_std(e[:, j], pb["quiet"])
        want_fp = metrics.false_positive_rate(e[:, j], threshold, pb["quiet"])
        np.testing.assert_allclose(got["rmse"][1, 7, j], want_rmse, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(got["noise_std"][1, 7, j], want_std, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(got["false_alarm"][1, 7, j], want_fp, atol=1e-12)
        delay = metrics.detection_delay(e[:, j], t, threshold, t[100], window=0.1 - DT / 2)
        np.testing.assert_allclose(got["delay"][1, 7, j], delay, atol=1e-9)
    assert np.isfinite(got["delay"]).any() and not np.isfinite(got["delay"]).all()
    sse = jnp.sum((est - truth[:, None]) ** 2 * pb["track"][:, None], axis=2)
    np.testing.assert_allclose(stats.sse, sse, rtol=1e-8, atol=1e-15)


@pytest.mark.parametrize("which", CASES)
def test_fused_kernel_equals_scan_bit_for_bit_in_interpret_mode(which, f32):
    (gains, disc), inputs, truth = _case(f32, which), f32["inputs"], f32["truth"]
    kw = dict(onset=f32["onset"], threshold=3.0, discretization=disc)
    ref = observe_stats(gains, inputs, truth, f32["track"], f32["quiet"], DT, fused=False, **kw)
    spec = observer_spec(gains)
    observer, g = spec.observer(disc), spec.canonical(gains)
    w = [jnp.broadcast_to(f32[k], (S, T)) for k in ("track", "quiet", "onset")]
    got = stats_fused(
        observer, g, inputs, truth, *w, jnp.full(N, 3.0), DT, block=32, interpret=True
    )
    for a, b in zip(got, ref, strict=True):
        assert a.shape == (S, B, N)
        if which == "kf":
            # the time-varying Kalman filter's divisions round differently in the kernel
            # (dt a literal there): 1e-5 N·m on the estimates, as large as the scan's own
            # float32 error against float64 (4e-5 here), which the squared-error sums carry
            scale = float(np.abs(np.asarray(b)).max())
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=3e-3 * scale)
        elif disc == "explicit":
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        else:
            # the same step function, but XLA rounds it differently where dt is a literal (the
            # kernel) and where it is an argument (the scan): 1e-13 per sample; the implicit
            # observer is continuous, so that never grows into a different trajectory
            scale = max(1.0, float(np.abs(np.asarray(b)).max()))
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6 * scale)
    assert np.any(np.asarray(ref.first) < T)  # detections happen: the check is not vacuous
    # the next rows loaded ahead (prefetch) change no value
    ahead, _ = fused_call(observer, g, inputs, truth, *w, jnp.full(N, 3.0), DT, block=32,
                      prefetch=True, interpret=True)  # fmt: skip
    for a, b in zip(ahead, got, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize(
    "which", [c if c not in LINEAR else pytest.param(c, marks=pytest.mark.slow) for c in CASES]
)
def test_fused_kernel_lowers_to_triton_for_cuda(which, f32):
    """jax.export lowers for a CUDA target on any machine: the Pallas -> Triton lowering
    (which once failed on an H100 with an unsupported primitive) is checked here."""
    (gains, disc), inputs, truth = _case(f32, which), f32["inputs"], f32["truth"]
    fn = jax.jit(lambda g: observe_stats(g, inputs, truth, f32["track"], f32["quiet"], DT,
                                         onset=f32["onset"], fused=True,
                                         discretization=disc))  # fmt: skip
    check = [jax.export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
    text = jax.export.export(fn, platforms=["cuda"], disabled_checks=check)(gains).mlir_module()
    assert "__gpu$xla.gpu.triton" in text

    # the forward sensitivities (tangent states in the kernel) and a statistics subset lower too
    def total(g):  # and the small latency-bound program shape (8 gain sets, 1 warp)
        st = observe_stats(g, inputs, truth, f32["track"], f32["quiet"], DT, fused=True,
                           smoothing=1e-3, statistics=("rmse",), discretization=disc,
                           block=8, num_warps=1)  # fmt: skip
        return jnp.sum(st.sse)

    grad = jax.export.export(jax.jit(jax.grad(total)), platforms=["cuda"], disabled_checks=check)
    assert "__gpu$xla.gpu.triton" in grad(gains).mlir_module()

    def auto(g):  # kernel_shape's choice with tangents: 8 x 1, the next rows loaded ahead
        st = observe_stats(g, inputs, truth, f32["track"], f32["quiet"], DT, fused=True,
                           smoothing=1e-3, statistics=("rmse", "noise_std"),
                           discretization=disc, block="auto")  # fmt: skip
        return jnp.sum(st.sse) + jnp.sum(st.quiet_ss)

    grad = jax.export.export(jax.jit(jax.grad(auto)), platforms=["cuda"], disabled_checks=check)
    assert "__gpu$xla.gpu.triton" in grad(gains).mlir_module()


def test_kernel_shape_fills_the_gpu_with_few_lanes():
    from momobs_jax.observers.stats import kernel_shape

    def shape(*a, **k):  # (block, warps, prefetch)
        return tuple(kernel_shape(*a, **k))

    assert shape(1 << 20, 1, 7, cores=132) == (128, 4, False)  # throughput: measured best
    assert shape(1024, 64, 7, cores=132) == (128, 4, False)  # 512 programs already
    # a tuning step's 64 starts x 64 seeds: 64 programs of 128 would leave most SMs idle
    assert shape(64, 64, 7, cores=132) == (8, 1, False)
    # with tangents: 8 x 1 with the rows loaded ahead, at every size measured
    for lanes, seeds in ((1 << 20, 1), (1024, 64), (64, 64)):
        for d in (1, 4):
            assert shape(lanes, seeds, 7, cores=132, directions=d) == (8, 1, True)
    assert shape(64, 64, 7, cores=64) == (32, 4, False)
    assert shape(3, 1, 2, cores=132) == (8, 1, False)  # never below 8 gain sets
    f32 = {"p": jnp.zeros((2, 20, 3))}
    inputs = mo.ObserverInput(f32["p"], f32["p"], f32["p"])
    w = jnp.ones((20,))
    rng = np.random.default_rng(0)
    sig = jnp.asarray(rng.normal(size=(2, 20, 3)), jnp.float32)
    x = mo.ObserverInput(sig, sig * 0.5, jnp.cumsum(sig, axis=1) * DT)
    g = mo.SOSMLGains(*(jnp.full((5, 3), v, jnp.float32) for v in (80.0, 17.9, 1600.0, 80.0)))
    runs = [observe_stats(g, x, sig, w, w, DT, fused=True, interpret=True, block=b)
            for b in ("auto", 128)]  # fmt: skip
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for bad in (0, 12, "big", True):
        with pytest.raises(ValueError, match="block must be a power of two"):
            observe_stats(mo.FirstOrderGains(jnp.ones(4)), inputs, f32["p"], w, w, DT, block=bad)


def test_one_trajectory_sosm_and_bad_inputs(f32):
    inputs = mo.ObserverInput(*(x[0] for x in f32["inputs"]))
    truth, track, quiet = f32["truth"][0], f32["track"], f32["quiet"]
    g = f32["sosml"]
    one = observe_stats(g, inputs, truth, track, quiet, DT)  # CPU: the scan path by default
    seeded = observe_stats(g, f32["inputs"], f32["truth"], track, quiet, DT, fused=False)
    np.testing.assert_array_equal(one.sse, seeded.sse[0])
    assert one.sse.shape == (B, N)
    sosm = mo.SOSMGains(g.S1, g.T1)
    a = observe_stats(sosm, inputs, truth, track, quiet, DT)
    b = observe_stats(mo.SOSMLGains(g.S1, g.T1, 0 * g.S1, 0 * g.T1), inputs, truth, track,
                      quiet, DT)  # fmt: skip
    np.testing.assert_array_equal(a.sse, b.sse)
    with pytest.raises(TypeError, match="SOSMLGains, .*KalmanGains or SteadyKalmanGains"):
        observe_stats({"K": 1.0}, inputs, truth, track, quiet, DT)
    with pytest.raises(ValueError, match="truth must have the shape"):
        observe_stats(g, inputs, truth[:, :3], track, quiet, DT)
    with pytest.raises(ValueError, match="track must be"):
        observe_stats(g, inputs, truth, track[:10], quiet, DT)
    with pytest.raises(ValueError, match="gains.S1 must be finite and > 0"):
        observe_stats(mo.SOSMLGains(-g.S1, g.T1, g.S2, g.T2), inputs, truth, track, quiet, DT)
    with pytest.raises(ValueError, match="dt must be finite and > 0"):
        observe_stats(g, inputs, truth, track, quiet, 0.0)
    with pytest.raises(ValueError, match="gains.T1 must be finite and > 0"):
        observe_stats(mo.SOSMGains(g.S1, 0 * g.T1), inputs, truth, track, quiet, DT)
    with pytest.raises(ValueError, match="gains.S2 must be >= 0"):
        observe_stats(mo.SOSMLGains(g.S1, g.T1, -g.S2, g.T2), inputs, truth, track, quiet, DT)
    with pytest.raises(ValueError, match="truth contains NaN or inf"):
        observe_stats(g, inputs, truth.at[5, 2].set(jnp.nan), track, quiet, DT)


@pytest.mark.parametrize("fused", [False, True], ids=["scan", "kernel"])
def test_statistics_subset_is_bit_identical_to_the_full_call(fused, f32):
    """A subset skips the other sums (None) and leaves the kept ones bit for bit."""
    kw = dict(onset=f32["onset"], threshold=3.0, fused=fused, block=32, interpret=True)
    args = (f32["inputs"], f32["truth"], f32["track"], f32["quiet"], DT)
    for which in ("sosml", "fo", "sosml_implicit"):
        gains, disc = _case(f32, which)
        full = observe_stats(gains, *args, discretization=disc, **kw)
        for subset, fields in ((("rmse",), ("sse",)),
                               (("delay", "false_alarm"), ("first", "alarms")),
                               (("noise_std", "sse"), ("sse", "quiet_s", "quiet_ss"))):  # fmt: skip
            got = observe_stats(gains, *args, discretization=disc, statistics=subset, **kw)
            for name in got._fields:
                if name in fields:
                    np.testing.assert_array_equal(getattr(got, name), getattr(full, name))
                else:
                    assert getattr(got, name) is None
    m = stats_metrics(got, f32["track"], f32["quiet"], onset_start=100, dt=DT)
    assert set(m) == {"rmse", "noise_std"}
    with pytest.raises(ValueError, match="statistics must be a tuple of names among 'rmse'.*"
                                         "unknown: 'rsme'"):  # fmt: skip
        observe_stats(f32["sosml"], *args, statistics=("rsme",))
    with pytest.raises(ValueError, match="derivative must be 'forward'"):
        observe_stats(f32["sosml"], *args, derivative="reverse")


def _small(dtype):
    """2 seeds x 8 gain sets x 3 joints x 200 samples: the gradient tests' problem."""
    pb = _problem(dtype)
    cut = lambda x: x[:2, :200, :3]  # noqa: E731
    inputs = mo.ObserverInput(*(cut(x) for x in pb["inputs"]))
    lanes = lambda g: type(g)(*(x[:8, :3] for x in g))  # noqa: E731
    return dict(inputs=inputs, truth=cut(pb["truth"]), track=pb["track"][:200] + 0.5,
                quiet=pb["quiet"][:200], onset=pb["onset"][:200],
                **{k: lanes(pb[k]) for k in CASES if "implicit" not in k})  # fmt: skip


@pytest.mark.parametrize(
    ("which", "dtype"),
    # every form in `make test` (slow: 5-6 s each, the edit loop has the scan tests)
    [pytest.param("sosml", "float32", marks=pytest.mark.slow)]
    + [pytest.param(c, "float32", marks=pytest.mark.slow) for c in CASES[1:]]
    + [pytest.param(c, "float64", marks=pytest.mark.slow) for c in ("sosml", "sosml_implicit")],
)
def test_forward_sensitivities_equal_the_scans_autodiff(which, dtype, request):
    """derivative='forward' (tangents carried in the loop: the scan, and the kernel in
    interpret mode) against JAX's reverse-mode autodiff of the plain scan, on the smoothed
    observer: jax.grad, jax.jvp along a random tangent, and jax.jacfwd, to 1e-4."""
    if dtype == "float64":
        request.getfixturevalue("x64")
    pb = _small(getattr(jnp, dtype))
    gains, disc = _case(pb, which)

    def total(g, derivative, fused=False, block=8):
        st = observe_stats(g, pb["inputs"], pb["truth"], pb["track"], pb["quiet"], DT,
                           onset=pb["onset"], smoothing=1e-3, derivative=derivative, fused=fused,
                           block=block, interpret=True, discretization=disc)  # fmt: skip
        return jnp.sum(st.sse) + 0.1 * jnp.sum(st.quiet_ss) + jnp.sum(st.quiet_s)

    ref = jax.grad(total)(gains, "autodiff")
    # the kernel computes in float32; its block "auto" (8 x 1, rows ahead) and 8 x 1 plain
    paths = [(False, 8), (True, 8), (True, "auto")] if dtype == "float32" else [(False, 8)]
    rng = np.random.default_rng(1)
    dg = type(gains)(*(jnp.asarray(rng.normal(size=x.shape), x.dtype) for x in gains))
    _, jvp_ref = jax.jvp(lambda g: total(g, "autodiff"), (gains,), (dg,))
    for fused, block in paths:
        got = jax.grad(total)(gains, "forward", fused, block)
        for a, b in zip(got, ref, strict=True):
            assert a.dtype == b.dtype
            scale = float(jnp.max(jnp.abs(b)))
            assert scale > 0
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * scale)
        _, jvp = jax.jvp(lambda g: total(g, "forward", fused, block), (gains,), (dg,))  # noqa: B023
        np.testing.assert_allclose(jvp, jvp_ref, rtol=1e-4)
    if which == "sosml":  # the whole (lane-diagonal) Jacobian of one sum, by jacfwd

        def sse(g, d):
            st = observe_stats(g, pb["inputs"], pb["truth"], pb["track"], pb["quiet"], DT,
                               smoothing=1e-3, derivative=d)  # fmt: skip
            return st.sse

        J = jax.jacfwd(sse)(gains, "forward").S1
        np.testing.assert_allclose(J, jax.jacrev(sse)(gains, "autodiff").S1, rtol=1e-4,
                                   atol=1e-4 * float(jnp.max(jnp.abs(J))))  # fmt: skip


@pytest.mark.slow
def test_forward_derivatives_with_respect_to_the_signals_come_from_the_scan(f32, x64):
    """Tangents on the signals (here truth) fall back to the scan's own forward mode: equal
    to reverse mode, and to central differences."""
    pb = _small(jnp.float64)

    def total(truth, derivative):
        st = observe_stats(pb["sosml"], pb["inputs"], truth, pb["track"], pb["quiet"], DT,
                           smoothing=1e-3, derivative=derivative)  # fmt: skip
        return jnp.sum(st.sse)

    g_fwd = jax.grad(total)(pb["truth"], "forward")
    g_rev = jax.grad(total)(pb["truth"], "autodiff")
    np.testing.assert_allclose(g_fwd, g_rev, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(g_rev))))
    h, bump = 1e-4, jnp.zeros_like(pb["truth"]).at[1, 150, 2].set(1e-4)
    fd = (total(pb["truth"] + bump, "forward") - total(pb["truth"] - bump, "forward")) / (2 * h)
    np.testing.assert_allclose(g_fwd[1, 150, 2], fd, rtol=1e-6)


def test_gradients_through_the_fused_path_equal_finite_differences(f32):
    """jax.grad through the kernel (its own forward sensitivities) equals the scan path's
    gradient, and central differences."""
    inputs = mo.ObserverInput(*(x[0, :200] for x in f32["inputs"]))
    truth, track, quiet = f32["truth"][0, :200], f32["track"][:200], f32["quiet"][:200]
    fo = jax.tree.map(lambda x: x[:4], f32["fo"])

    def total(g, fused, derivative="forward"):
        st = observe_stats(g, inputs, truth, track + 1.0, quiet, DT, fused=fused, block=8,
                           interpret=True, derivative=derivative)  # fmt: skip
        return jnp.sum(st.sse) + jnp.sum(st.quiet_ss)

    g_fused = jax.grad(total)(fo, True).K
    g_scan = jax.grad(total)(fo, False, "autodiff").K
    np.testing.assert_allclose(np.asarray(g_fused), np.asarray(g_scan), rtol=1e-5)
    assert np.all(np.abs(np.asarray(g_scan)) > 0)
    h = 1e-2
    bump = jnp.zeros_like(fo.K).at[1, 2].set(h)
    fd = (total(mo.FirstOrderGains(fo.K + bump), False)
          - total(mo.FirstOrderGains(fo.K - bump), False)) / (2 * h)  # fmt: skip
    np.testing.assert_allclose(g_fused[1, 2], fd, rtol=2e-2)
