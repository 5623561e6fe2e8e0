"""The three observers against closed forms and an independent numpy reference."""

import typing
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import euler_momentum, step_signal

import momobs_jax as mo
from momobs_jax.observers import first_order
from momobs_jax.observers.registry import (
    FIRST_ORDER,
    OBSERVERS,
    SLIDING_MODE,
    ObserverSpec,
    observer_spec,
    spec_named,
)

DT = 1e-3


def inputs_from(tau_ext, dtype=np.float64, tau=None):
    p = euler_momentum(tau_ext, DT, tau)
    tau = np.zeros_like(p) if tau is None else np.asarray(tau, np.float64)
    return mo.ObserverInput(
        jnp.asarray(tau, dtype), jnp.zeros(p.shape, dtype), jnp.asarray(p, dtype)
    )


def numpy_sosml(S1, T1, S2, T2, tau, beta, p, dt):
    """An independent, loop-based float64 implementation of eq. (10) (docs/observers.md)."""
    p_hat, sigma = p[0].copy(), np.zeros_like(p[0])
    out = np.empty_like(p)
    for k in range(p.shape[0]):
        e = p_hat - p[k]
        out[k] = sigma
        p_hat = p_hat + dt * (
            tau[k] + beta[k] - T1 * np.sqrt(np.abs(e)) * np.sign(e) - T2 * e + sigma
        )
        sigma = sigma - dt * (S1 * np.sign(e) + S2 * e)
    return out


def test_first_order_step_closed_form(x64):
    """FO to a step: r_k = A (1 - (1 - K dt)^(k - k0)) for k >= k0, exactly (eq. 6 in Euler)."""
    A, K, k0 = 7.5, 25.0, 100
    tau_ext = step_signal(1000, DT, A, k0 * DT)
    est = mo.observe(mo.FirstOrderGains(K), inputs_from(tau_ext), DT)
    k = np.arange(1000)
    expected = np.where(k >= k0, A * (1 - (1 - K * DT) ** np.maximum(k - k0, 0)), 0.0)
    assert est.tau_ext.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(est.tau_ext[:, 0]), expected, rtol=0, atol=1e-12)


def test_first_order_step_closed_form_float32():
    A, K, k0 = 7.5, 25.0, 100
    tau_ext = step_signal(1000, DT, A, k0 * DT)
    est = mo.observe(mo.FirstOrderGains(K), inputs_from(tau_ext, np.float32), DT)
    k = np.arange(1000)
    expected = np.where(k >= k0, A * (1 - (1 - K * DT) ** np.maximum(k - k0, 0)), 0.0)
    assert est.tau_ext.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(est.tau_ext[:, 0]), expected, rtol=0, atol=2e-4 * A)


def test_sosml_step_equals_numpy_reference(x64):
    """One step of the scan equals eq. (10) written in numpy, on random states and inputs
    (p~ away from 0, where the sign is unambiguous)."""
    rng = np.random.default_rng(0)
    n = 7
    S1, T1, S2, T2 = (rng.uniform(1, 100, n) for _ in range(4))
    p_hat, sigma, tau, beta, p = (rng.normal(size=n) for _ in range(5))
    gains = mo.SOSMLGains(*(jnp.asarray(x) for x in (S1, T1, S2, T2)))
    state = mo.SLIDING_MODE.init(gains, mo.ObserverInput(tau, beta, p_hat))._replace(
        sigma=jnp.asarray(sigma)
    )
    new, out = mo.SLIDING_MODE.step(gains, state, mo.ObserverInput(tau, beta, p), DT)
    e = p_hat - p
    ref_p_hat = p_hat + DT * (tau + beta - T1 * np.sqrt(np.abs(e)) * np.sign(e) - T2 * e + sigma)
    ref_sigma = sigma - DT * (S1 * np.sign(e) + S2 * e)
    np.testing.assert_allclose(new.p_hat, ref_p_hat, rtol=1e-14)
    np.testing.assert_allclose(new.sigma, ref_sigma, rtol=1e-14)
    np.testing.assert_allclose(out.tau_ext, sigma, rtol=0)


def test_sosml_trajectory_matches_numpy_reference(x64):
    """The whole scan against a loop written from eq. (10), several joints, on a signal
    that oscillates, steps and ramps. Identical until sliding starts; after that, float
    rounding decides signs at p~ ~ 1e-16 (docs/observers.md), so they agree within a
    chattering band (3 S1 dt) and in RMSE against the truth to 1 %."""
    rng = np.random.default_rng(0)
    t = np.arange(1500) * DT
    tau_ext = np.stack([5 * np.sin(3 * t), np.where(t > 0.4, -8.0, 0.0), 2 * t], axis=1)
    tau, beta = rng.normal(size=tau_ext.shape), rng.normal(size=tau_ext.shape)
    p = euler_momentum(tau_ext + beta, DT, tau)
    S1 = np.array([80.0, 40.0, 20.0])
    est = mo.observe(
        mo.SOSMLGains(S1=jnp.asarray(S1), T1=17.9, S2=1600.0, T2=80.0),
        mo.ObserverInput(jnp.asarray(tau), jnp.asarray(beta), jnp.asarray(p)),
        DT,
    )
    ref = numpy_sosml(S1, 17.9, 1600.0, 80.0, tau, beta, p, DT)
    got = np.asarray(est.tau_ext)
    np.testing.assert_allclose(got[:2], ref[:2], atol=1e-12)
    assert np.all(np.abs(got - ref) <= 3 * S1 * DT)
    rmse = lambda x: np.sqrt(np.mean((x[200:] - tau_ext[200:]) ** 2, axis=0))  # noqa: E731
    np.testing.assert_allclose(rmse(got), rmse(ref), rtol=0.01)


def test_sosm_rises_with_slope_S_then_converges(x64):
    """Claim 4: the SOSM rises linearly with slope S to a large step, then converges."""
    A, S, T = 20.0, 80.0, 22.4
    tau_ext = step_signal(2000, DT, A, 0.1)
    sigma = np.asarray(mo.observe(mo.SOSMGains(S, T), inputs_from(tau_ext), DT).tau_ext[:, 0])
    t = np.arange(2000) * DT
    rising = (t > 0.1) & (sigma > 0.1 * A) & (sigma < 0.9 * A)
    slope = np.polyfit(t[rising], sigma[rising], 1)[0]
    assert slope == pytest.approx(S, rel=0.05)
    # finite time: within a band of a few S dt from A after t_step + A/S (+ 20 %), for good
    t_reach = 0.1 + 1.2 * A / S
    assert np.max(np.abs(sigma[t > t_reach] - A)) < 3 * S * DT


@pytest.mark.parametrize("S1", [20.0, 80.0, 320.0])
@pytest.mark.parametrize("dt", [2e-3, 1e-3, 5e-4])
def test_sosml_converges_into_band_scaling_with_S1_dt(S1, dt, x64):
    """SOSML converges in finite time and chatters in a band proportional to S1 dt:
    measured peak-to-peak / (S1 dt) lies in [2, 3.1] over S1 x dt (16x and 4x ranges)."""
    A = 20.0
    n = int(round(2.0 / dt))
    t = np.arange(n) * dt
    tau_ext = np.where(t >= 0.1, A, 0.0)[:, None]
    p = euler_momentum(tau_ext, dt)
    inp = mo.ObserverInput(jnp.zeros(p.shape), jnp.zeros(p.shape), jnp.asarray(p))
    g = mo.SOSMLGains(S1, 1.9 * np.sqrt(S1), 1600.0, 80.0)
    sigma = np.asarray(mo.observe(g, inp, dt).tau_ext[:, 0])
    band = S1 * dt
    tail = sigma[t > 1.0]
    assert np.max(np.abs(tail - A)) <= 2.5 * band
    assert 1.5 * band <= np.ptp(tail) <= 3.5 * band


def test_sosml_rises_exponentially_far_from_origin(x64):
    """Claim 4, second half: SOSML far from the origin behaves like its linear part: the
    error log decays linearly (an exponential) in the first part of the rise."""
    A = 200.0
    tau_ext = step_signal(1000, DT, A, 0.1)
    g = mo.SOSMLGains(80.0, 17.9, 1600.0, 80.0)
    sigma = np.asarray(mo.observe(g, inputs_from(tau_ext), DT).tau_ext[:, 0])
    t = np.arange(1000) * DT
    window = (t > 0.15) & (t < 0.2)
    err = np.log(A - sigma[window])
    fit = np.polyfit(t[window], err, 1, full=True)
    resid = np.sqrt(fit[1][0] / window.sum())
    assert resid < 0.05  # straight line in log: exponential
    assert -fit[0][0] > 20.0  # decay rate of the critically damped linear part, ~T2/2 = 40 /s


def test_vmap_over_1000_gain_sets_equals_loop_and_does_not_retrace():
    tau_ext = step_signal(400, DT, 5.0, 0.05)
    inp = inputs_from(tau_ext, np.float32)
    rng = np.random.default_rng(1)
    S1 = rng.uniform(10, 200, 1000).astype(np.float32)
    gains = mo.SOSMLGains(
        S1,
        1.8 * np.sqrt(S1),
        rng.uniform(100, 2000, 1000).astype(np.float32),
        rng.uniform(10, 90, 1000).astype(np.float32),
    )
    traces = []

    def run(g, x):
        traces.append(1)
        return mo.observe(g, x, DT).tau_ext

    batched = jax.jit(jax.vmap(run, in_axes=(0, None)))
    out = np.asarray(batched(gains, inp))
    single = jax.jit(run)
    loop = np.stack(
        [np.asarray(single(jax.tree.map(lambda a, i=i: a[i], gains), inp)) for i in range(1000)]
    )
    np.testing.assert_allclose(out, loop, rtol=1e-5, atol=1e-5)
    n_traces = len(traces)
    assert n_traces == 2  # one for the batched function, one for the single one
    batched(jax.tree.map(lambda a: a * 1.01, gains), inp._replace(p=inp.p * 2)).block_until_ready()
    assert len(traces) == n_traces  # new values, same shapes: no retrace


def test_vmap_over_inputs():
    taus = np.stack([step_signal(300, DT, a, 0.05) for a in (1.0, 2.0, 4.0)])
    ins = [inputs_from(x, np.float32) for x in taus]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *ins)
    g = mo.FirstOrderGains(25.0)
    out = jax.vmap(lambda x: mo.observe(g, x, DT).tau_ext)(batch)
    for i, x in enumerate(ins):
        np.testing.assert_allclose(out[i], mo.observe(g, x, DT).tau_ext, rtol=1e-6)


@pytest.mark.parametrize(
    "gains",
    [mo.FirstOrderGains(25.0), mo.SOSMGains(80.0, 22.4), mo.SOSMLGains(80.0, 17.9, 1600.0, 80.0)],
    ids=["FO", "SOSM", "SOSML"],
)
def test_dtype_kept_float32_and_float64(gains, strict_promotion):
    tau_ext = step_signal(50, DT, 1.0, 0.01)
    est = mo.observe(gains, inputs_from(tau_ext, np.float32), DT)
    assert all(x.dtype == jnp.float32 for x in est)
    with jax.enable_x64(True):
        est = mo.observe(gains, inputs_from(tau_ext, np.float64), DT)
        assert all(x.dtype == jnp.float64 for x in est)
        est = mo.observe(gains, inputs_from(tau_ext, np.float32), DT)  # x64 on, float32 data
        assert all(x.dtype == jnp.float32 for x in est)


@pytest.mark.parametrize(
    "gains",
    [mo.FirstOrderGains(25.0), mo.SOSMGains(80.0, 22.4), mo.SOSMLGains(80.0, 17.9, 1600.0, 80.0)],
    ids=["FO", "SOSM", "SOSML"],
)
def test_no_drift_over_1e5_float32_steps(gains):
    """A constant external torque of 10 N for 10^5 float32 samples (100 s at 1 kHz), twice:
    a mass held still against it (p = 0) and a mass oscillating (p = 0.5 sin(2 pi t)).
    Bound held: over the last 10 s the estimate stays within 1e-3 * A + 2 S1 dt of A, and its
    mean over the last 10 s differs from that over 10-20 s by less than 1e-4 * A."""
    A, n = 10.0, 100_000
    t = np.arange(n) * DT
    for p in (np.zeros(n), 0.5 * np.sin(2 * np.pi * t)):
        p = p[:, None]
        tau = np.empty_like(p)
        tau[:-1] = np.diff(p, axis=0) / DT - A  # the motor torque that makes the plant do that
        tau[-1] = -A
        inp = mo.ObserverInput(
            jnp.asarray(tau, jnp.float32),
            jnp.zeros((n, 1), jnp.float32),
            jnp.asarray(p, jnp.float32),
        )
        est = np.asarray(
            jax.jit(lambda x, g=gains: mo.observe(g, x, DT).tau_ext)(inp)[:, 0], np.float64
        )
        band = 2 * getattr(gains, "S1", getattr(gains, "S", 0.0)) * DT
        late, early = est[t > 90], est[(t > 10) & (t < 20)]
        assert np.max(np.abs(late - A)) < 1e-3 * A + band
        assert abs(late.mean() - early.mean()) < 1e-4 * A


def test_first_order_p_hat_tracks_momentum(x64):
    """FO's ``p_hat`` (p0 + I) and ``r = K (p - p_hat)`` are consistent (eq. 5)."""
    tau_ext = step_signal(300, DT, 3.0, 0.05)
    inp = inputs_from(tau_ext)
    est = mo.observe(mo.FirstOrderGains(25.0), inp, DT)
    np.testing.assert_allclose(est.tau_ext, 25.0 * (inp.p - est.p_hat), atol=1e-12)


@pytest.mark.slow  # eager MJX: ~20 s of op-by-op compiles
def test_point_mass_dynamics_through_mjx():
    robot = mo.point_mass(2.5)
    assert robot.nv == 1
    q, qd = jnp.array([0.3]), jnp.array([1.7])
    np.testing.assert_allclose(robot.mass_matrix(q), [[2.5]], rtol=1e-6)
    np.testing.assert_allclose(robot.gravity(q), [0.0], atol=1e-9)
    np.testing.assert_allclose(robot.coriolis_transpose(q, qd), [0.0], atol=1e-9)
    inp = robot.observer_input(jnp.ones((5, 1)), jnp.full((5, 1), 2.0), jnp.full((5, 1), 0.5))
    np.testing.assert_allclose(inp.p, 5.0, rtol=1e-6)
    np.testing.assert_allclose(inp.tau, 0.5, rtol=1e-6)
    np.testing.assert_allclose(inp.beta, 0.0, atol=1e-9)


# --- the registry: one entry per gain type ----------------------------------------------
def test_the_registry_holds_every_gain_type_once():
    from momobs_jax.observers.gains import GainPytree

    # the built-in types, and a protocol for user-registered ones
    assert set(typing.get_args(mo.Gains)) - {GainPytree} == set(OBSERVERS)
    assert all(isinstance(g, GainPytree) for g in mo.PAPER_GAINS[1].values())
    for spec in OBSERVERS.values():  # each built-in carries its facts
        g = spec.default(3, 1e-3)
        assert isinstance(g, spec.gains) and bool(np.all(mo.discrete_stability(g, 1e-3).ok))
        assert spec.stability is not None and spec.kernel
        # the C runtime runs every built-in observer (the Kalman filters included)
        assert spec.c_kind is not None
    names = [s.name for s in OBSERVERS.values()]
    assert names == [*mo.PAPER_GAINS[1], "FFO", "MO2", "ESO", "DOB", "KF", "KFSS"]
    for spec in OBSERVERS.values():
        assert spec_named(spec.name) is spec
        example = mo.PAPER_GAINS[1].get(spec.name, spec.default(1, 1e-3))
        assert observer_spec(example) is spec
        canon = spec.canonical(example)
        assert spec.may_be_zero == tuple(f for f in ("S2", "T2") if f in canon._fields)
    sosm = observer_spec(mo.SOSMGains(80.0, 22.4))
    assert (
        sosm.observer("explicit") is SLIDING_MODE and sosm.observer("implicit") is not SLIDING_MODE
    )
    assert spec_named("FO").observer("implicit") is FIRST_ORDER  # one form: FO ignores it
    assert mo.SOSMLGains(80.0, 22.4, 0.0, 0.0) == sosm.canonical(mo.SOSMGains(80.0, 22.4))


class _Other(NamedTuple):
    K: float


def test_an_unknown_gain_type_is_one_type_error_listing_the_known_ones():
    x = inputs_from(step_signal(20, DT, 1.0, 0.01), np.float32)
    known = (
        r"^gains must be FirstOrderGains, SOSMGains, SOSMLGains, FilteredFOGains, "
        r"SecondOrderGains, ESOGains, DOBGains, KalmanGains or SteadyKalmanGains, got _Other; "
        r"build them"
    )
    calls = [
        lambda: mo.observe(_Other(25.0), x, DT),
        lambda: mo.observe_stats(_Other(jnp.ones(2)), x, x.p, jnp.ones(20), jnp.ones(20), DT),
        lambda: mo.discrete_stability(_Other(25.0), DT),
        lambda: mo.check_gains(_Other(25.0)),
    ]
    for call in calls:
        with pytest.raises(TypeError, match=known):
            call()
    covered = r"^theorem1 needs SOSMLGains or SOSMGains \(the gains Theorem 1 covers\), got "
    for g in (_Other(25.0), mo.FirstOrderGains(25.0)):
        with pytest.raises(TypeError, match=covered + type(g).__name__):
            mo.theorem1(g, (0, 0, 0, 0))
    with pytest.raises(ValueError, match=r"^observer must be 'FO', .*'KF' or 'KFSS', got 'X'"):
        spec_named("X")


class _TimeConstantGains(NamedTuple):
    """A first-order observer given by its time constant ``1 / K`` (s): a new gain type."""

    tau_c: float


def test_a_new_gain_type_needs_one_registry_entry(monkeypatch, x64):
    spec = ObserverSpec(
        name="FOtc", gains=_TimeConstantGains, explicit=FIRST_ORDER, implicit=None,
        canonical=lambda g: mo.FirstOrderGains(K=1.0 / jnp.asarray(g.tau_c)), may_be_zero=(),
        appendix=None, example="_TimeConstantGains(tau_c=0.04)",
        stability=first_order.euler_stability, kernel=True,  # on the canonical (FO) gains
    )  # fmt: skip
    monkeypatch.setitem(OBSERVERS, _TimeConstantGains, spec)
    A, tau_c, k0 = 7.5, 0.04, 100
    x = inputs_from(step_signal(400, DT, A, k0 * DT))
    est = mo.observe(_TimeConstantGains(tau_c), x, DT)
    k = np.arange(400)
    closed = np.where(k >= k0, A * (1 - (1 - DT / tau_c) ** np.maximum(k - k0, 0)), 0.0)
    np.testing.assert_allclose(np.asarray(est.tau_ext[:, 0]), closed, rtol=0, atol=1e-12)
    # observe_stats, scan and kernel, on three time constants, equal the FO of K = 1 / tau_c
    tcs = jnp.asarray([[0.02], [0.04], [0.1]], jnp.float32)
    x32 = mo.ObserverInput(*(a.astype(jnp.float32) for a in x))
    w = jnp.asarray(k >= 200, jnp.float32)
    args = (x32, x32.tau + A * w[:, None], w, 1 - w, DT)
    want = mo.observe_stats(mo.FirstOrderGains(1.0 / tcs), *args, fused=False)
    for fused in (False, True):
        got = mo.observe_stats(_TimeConstantGains(tcs), *args, fused=fused, interpret=True, block=8)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not bool(mo.discrete_stability(_TimeConstantGains(1e-4), DT).ok)  # K dt = 10 > 2
    assert bool(mo.discrete_stability(_TimeConstantGains(0.04), DT).ok)


def test_unrolled_loop_gives_the_same_estimates_and_unroll_is_checked():
    """``observe(..., unroll=k)`` runs k samples per loop iteration (the tuner's GPU loss):
    the same arithmetic, so the same estimates; a nonsense unroll is refused by name."""
    rng = np.random.default_rng(3)
    p = np.cumsum(rng.normal(size=(203, 2)), 0).astype(np.float32) * 1e-3
    x = mo.ObserverInput(tau=0 * p, beta=0 * p, p=p)
    for g in (mo.FirstOrderGains(K=25.0), mo.PAPER_GAINS[1]["SOSML"]):
        for form in ("explicit", "implicit"):
            one = mo.observe(g, x, 1e-3, discretization=form).tau_ext
            eight = mo.observe(g, x, 1e-3, discretization=form, unroll=8).tau_ext
            np.testing.assert_allclose(eight, one, rtol=1e-6, atol=1e-7)
    for bad in (0, -3):
        with pytest.raises(ValueError, match=rf"unroll must be >= 1, got {bad}$"):
            mo.observe(mo.FirstOrderGains(K=25.0), x, 1e-3, unroll=bad)
    with pytest.raises((TypeError, ValueError), match="unroll"):  # the type checker, or ours
        mo.observe(mo.FirstOrderGains(K=25.0), x, 1e-3, unroll=2.5)  # type: ignore[arg-type]
