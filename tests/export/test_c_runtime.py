"""The C99 runtime (momobs_jax/export/c/momobs_observer.h) against the library's observers.

References: the library's own float64 observers, run two ways. (1) In the same operation
order: the library's ``step`` functions called sample by sample from Python, each jnp
operation dispatched on its own (IEEE arithmetic op by op, no fusion): the C double runtime
must equal it to 1e-12 over the whole run, chattering included (it is bit-identical here).
(2) ``observe`` under ``jit``, where XLA fuses the step and rounds differently: the FO (smooth)
still equals to 1e-12; the sliding-mode observers equal to 1e-12 until each joint's
chattering starts (the first sign change of p~), and afterwards agree in distribution (50 ms
window means and the chattering band). Inputs: a 7-joint explicit-Euler momentum plant
(fast lane) and arm7 simulated by MJX (slow lane). float64 only inside ``jax.enable_x64``.
"""

import ctypes
import hashlib
import json
import math
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_and_bump

import momobs_jax as mo
from momobs_jax.export import (
    ExportError,
    ObserverFriction,
    OnlineObserver,
    c_rollout,
    load_deployment,
    to_c_header,
)
from momobs_jax.export import runtime as rt
from momobs_jax.export.online import c_config

DT = 1e-3
FO = mo.FirstOrderGains(np.linspace(20.0, 80.0, 7))
SOSM = mo.SOSMGains(np.linspace(60.0, 100.0, 7), np.linspace(15.0, 20.0, 7))
SOSML = mo.SOSMLGains(np.linspace(60.0, 100.0, 7), np.linspace(15.0, 20.0, 7),
                      np.full(7, 1600.0), np.full(7, 80.0))  # fmt: skip
FFO = mo.FilteredFOGains(np.linspace(20.0, 80.0, 7), np.linspace(60.0, 300.0, 7))
MO2 = mo.SecondOrderGains(np.linspace(40.0, 200.0, 7), np.linspace(10.0, 60.0, 7))
ESO = mo.ESOGains(np.linspace(20.0, 120.0, 7))
DOB = mo.DOBGains(np.linspace(20.0, 80.0, 7))
KFSS = mo.steady_kalman_gains(6.25e-3 * np.geomspace(0.1, 10.0, 7), np.full(7, 1e-6), DT)
KF = mo.KalmanGains(6.25e-3 * np.geomspace(0.1, 10.0, 7), np.full(7, 1e-6))
ALL = {"FO": FO, "SOSM": SOSM, "SOSML": SOSML, "FFO": FFO, "MO2": MO2, "ESO": ESO, "DOB": DOB,
       "KFSS": KFSS, "KF": KF}  # fmt: skip


@pytest.fixture(scope="session")
def runtime(tmp_path_factory):
    """The runtime compiled once for the session, into a fresh cache folder."""
    return rt.load_runtime(directory=tmp_path_factory.mktemp("momobs_c_cache"))


def plant(T=1500, n=7, seed=0):
    """A 7-joint explicit-Euler momentum plant ``p_{k+1} = p_k + dt (tau + beta + tau_e)``
    with a torque present from sample 0 (a clean reaching phase), steps and sines."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    tau_e = rng.uniform(2, 6, n) + 3.0 * (t[:, None] >= rng.uniform(0.3, 0.6, n))
    tau_e = tau_e + 0.5 * np.sin(2 * np.pi * rng.uniform(0.5, 2, n) * t[:, None])
    tau = np.sin(3 * t[:, None] + rng.uniform(0, 3, n))
    beta = 0.3 * np.cos(2 * t[:, None] + rng.uniform(0, 3, n))
    drive = tau + beta + tau_e
    p = rng.normal(0, 0.1, n) + DT * np.concatenate([np.zeros((1, n)), np.cumsum(drive, 0)[:-1]])
    qd = 0.5 * np.sin(1.5 * t[:, None] + rng.uniform(0, 3, n))
    return tau, beta, p, qd, tau_e


@pytest.fixture(scope="module")
def synthetic():
    return plant()


def op_by_op(gains, tau, beta, p, dtype="float64"):
    """The library's observer stepped from Python, each jnp operation on its own (float64,
    or float32 with the gains and inputs rounded to float first, as the C `_f` run has
    them)."""
    from momobs_jax.observers.registry import observer_spec

    spec = observer_spec(gains)  # the SOSM runs as the SOSML with S2 = T2 = 0
    observer = spec.observer("explicit")
    with jax.enable_x64(dtype == "float64"):
        g = spec.canonical(type(gains)(*(jnp.asarray(np.asarray(x, dtype)) for x in gains)))
        x = mo.ObserverInput(*(jnp.asarray(np.asarray(a, dtype)) for a in (tau, beta, p)))
        state = observer.init(g, jax.tree_util.tree_map(lambda a: a[0], x))
        out, p_hat = [], []
        for k in range(tau.shape[0]):
            state, est = observer.step(g, state, jax.tree_util.tree_map(lambda a, k=k: a[k], x), DT)
            out.append(np.asarray(est.tau_ext))
            p_hat.append(np.asarray(est.p_hat))
    return np.array(out), np.array(p_hat)


def jitted(gains, tau, beta, p):
    with jax.enable_x64(True):
        x = mo.ObserverInput(*(jnp.asarray(a, jnp.float64) for a in (tau, beta, p)))
        est = jax.jit(mo.observe, static_argnums=2)(gains, x, DT)
        return np.asarray(est.tau_ext), np.asarray(est.p_hat)


def dep(gains, **kw):
    return load_deployment(gains, dt=DT, force=True, **kw)


def chattering_onset(p_hat, p):
    """Per joint, the first sample at which p~ changes sign (sliding starts)."""
    s = np.sign(p_hat - p)
    flips = s[1:] * s[:-1] < 0
    assert flips.any(0).all(), "every joint must reach its sliding regime in the run"
    return flips.argmax(0) + 1


@pytest.mark.parametrize(
    "kind",
    [
        "FO",
        pytest.param("SOSM", marks=pytest.mark.slow),
        "SOSML",
        "FFO",
        "MO2",
        "ESO",
        "DOB",
        "KFSS",
        "KF",
    ],  # fmt: skip
)
def test_c_equals_library_in_the_same_operation_order(runtime, synthetic, kind):
    tau, beta, p = (x[:500] for x in synthetic[:3])  # reaching, then 0.4 s of chattering
    c, _ = c_rollout(dep(ALL[kind]), tau, beta, p, runtime=runtime)
    ref, _ = op_by_op(ALL[kind], tau, beta, p)
    # bit-identical, chattering included: a change of operation order that moves one
    # rounding shows here even where it flips no sign decision (1e-12 would hide it)
    np.testing.assert_array_equal(c, ref)


@pytest.mark.parametrize("kind", ["FO", "FFO", "MO2", "ESO", "DOB", "KFSS", "KF"])
def test_c_linear_observers_equal_the_jitted_library(runtime, synthetic, kind):
    """The smooth observers: XLA's fused rounding stays within 1e-12 of the C runtime."""
    tau, beta, p, _, _ = synthetic
    c, _ = c_rollout(dep(ALL[kind]), tau, beta, p, runtime=runtime)
    ref, _ = jitted(ALL[kind], tau, beta, p)
    assert np.max(np.abs(c - ref)) <= 1e-12 * max(1.0, np.max(np.abs(ref)))


@pytest.mark.parametrize("kind", ["KFSS", "KF"])
def test_c_float32_kalman_filters_equal_the_library_float32_op_by_op(runtime, synthetic, kind):
    """The `_f` step of the Kalman filters (KF's gains and covariance: two divisions a
    sample): bit-identical to the library's float32 step in the same operation order."""
    tau, beta, p = (x.astype(np.float32) for x in synthetic[:3])
    c, _ = c_rollout(dep(ALL[kind]), tau, beta, p, dtype="float32", runtime=runtime)
    ref, _ = op_by_op(ALL[kind], tau, beta, p, dtype="float32")
    assert c.dtype == ref.dtype == np.float32 and np.max(np.abs(ref)) > 1.0
    np.testing.assert_array_equal(c, ref)


def window_means(x, w=50):
    return x[: len(x) // w * w].reshape(-1, w, x.shape[1]).mean(1)


def band(x, w=50):
    """Peak-to-peak chattering inside each 50 ms window, around the window's trend."""
    win = x[: len(x) // w * w].reshape(-1, w, x.shape[1])
    detrended = win - np.linspace(win[:, 0], win[:, -1], w, axis=1)
    return np.median(np.ptp(detrended, axis=1), axis=0)


@pytest.mark.parametrize("kind", ["SOSM", "SOSML"])
def test_c_sliding_mode_vs_jitted_library(runtime, synthetic, kind):
    """Exact before chattering; equal in distribution after it (XLA rounds differently)."""
    tau, beta, p, _, _ = synthetic
    gains = ALL[kind]
    c, _ = c_rollout(dep(gains), tau, beta, p, runtime=runtime)
    ref, p_hat = jitted(gains, tau, beta, p)
    onset = chattering_onset(p_hat, p)
    assert np.all(onset > 20)  # a reaching phase of its own, long enough to mean something
    for j in range(7):
        assert np.max(np.abs(c[: onset[j], j] - ref[: onset[j], j])) <= 1e-12
    # after 0.25 s every joint slides; one sample may differ by a whole band, but the
    # estimate of tau_e over 50 ms and the band do not: a 1-ulp change of beta moves
    # window means by up to ~0.02 N·m here, so allow a quarter of the band.
    s1 = np.asarray(gains[0])
    tol = 0.25 * 2.5 * s1 * DT
    assert np.all(np.abs(window_means(c[250:]) - window_means(ref[250:])) <= tol)
    np.testing.assert_allclose(band(c[250:]), band(ref[250:]), rtol=0.25)


def test_float32_runtime_equals_library_float32(runtime, synthetic):
    """The `_f` functions: the C float run vs the library's float32 op-by-op run."""
    tau, beta, p, _, _ = synthetic
    x = [a.astype(np.float32) for a in (tau, beta, p)]
    c, _ = c_rollout(dep(FO), *x, dtype="float32", runtime=runtime)
    assert c.dtype == np.float32
    g = mo.FirstOrderGains(jnp.asarray(FO.K, jnp.float32))
    ref = np.asarray(mo.observe(g, mo.ObserverInput(*map(jnp.asarray, x)), DT).tau_ext)
    np.testing.assert_allclose(c, ref, rtol=0, atol=2e-4 * np.abs(ref).max())
    c64, _ = c_rollout(dep(FO), tau, beta, p, runtime=runtime)
    assert np.max(np.abs(c - c64)) > 0  # it really ran in float


def test_thresholds_and_friction(runtime, synthetic):
    tau, beta, p, qd, _ = synthetic
    th = np.linspace(3.0, 6.0, 7)
    fr = ObserverFriction(viscous=np.linspace(0.1, 0.7, 7), coulomb=0.4, v_c=0.05, offset=-0.2)
    c, flags = c_rollout(dep(FO, thresholds=th, friction=fr), tau, beta, p, qd, runtime=runtime)
    # friction compensation = the observer run on tau - tau_f (closed form of the model)
    tau_f = fr.viscous * qd + 0.4 * np.tanh(qd / 0.05) - 0.2
    ref, _ = jitted(FO, tau - tau_f, beta, p)
    assert np.max(np.abs(c - ref)) <= 1e-12
    np.testing.assert_array_equal(flags, np.abs(c) > th)
    assert flags.any() and not flags.all()
    with pytest.raises(ExportError, match="C runtime: a required pointer is NULL"):
        c_rollout(dep(FO, friction=fr), tau, beta, p, None, runtime=runtime)


def _observer_struct(runtime, dtype="float64"):
    """A ctypes mirror of ``momobs_d``/``_f`` (header layout), checked against the library's
    size."""
    M, real = runtime.max_joints, ctypes.c_double if dtype == "float64" else ctypes.c_float
    fields = [("cfg", runtime.config[dtype]), ("x", real * M), ("y", real * M), ("z", real * M),
              ("P11", real * M), ("P12", real * M), ("P22", real * M),
              ("qd_prev", real * M), ("qdd", real * M),
              ("ready", ctypes.c_int), ("started", ctypes.c_int),
              ("error_joint", ctypes.c_int)]  # fmt: skip
    cls = type("momobs_" + dtype[5], (ctypes.Structure,), {"_fields_": fields})
    assert ctypes.sizeof(cls) == runtime.observer_size[dtype]
    return cls()


def _init(runtime, gains=SOSML, **fields):
    cfg = c_config(dep(gains), "float64", runtime)
    for k, v in fields.items():
        if isinstance(v, tuple):  # (index, value) of an array field
            getattr(cfg, k)[v[0]] = v[1]
        else:
            setattr(cfg, k, v)
    obs = _observer_struct(runtime)
    status = runtime.lib.momobs_init_d(ctypes.addressof(obs), ctypes.addressof(cfg))
    return status, obs


@pytest.mark.parametrize(
    "fields, code",
    [
        ({}, 0),
        ({"dt": 0.0}, -4),
        ({"dt": -1e-3}, -4),
        ({"dt": math.nan}, -4),
        ({"dt": math.inf}, -4),
        ({"S1": (3, 0.0)}, -5),
        ({"T1": (0, -1.0)}, -5),
        ({"S2": (6, math.nan)}, -5),
        ({"T2": (2, math.inf)}, -5),
        ({"n": 0}, -3),
        ({"n": 10_000}, -3),
        ({"kind": 9}, -2),  # past enum momobs_kind
        ({"use_thresholds": 1}, -6),  # thresholds left at 0
        ({"use_friction": 1}, -7),  # v_c left at 0
    ],
)
def test_init_rejects_bad_config(runtime, fields, code):
    status, obs = _init(runtime, **fields)
    assert status == code and obs.ready == (code == 0)
    for value in fields.values():
        if isinstance(value, tuple) and code in (-5, -6, -7):
            assert obs.error_joint == value[0]  # the joint at fault


def test_init_rejects_fo_gain_and_names_joint(runtime):
    status, obs = _init(runtime, FO, K=(4, -25.0))
    assert status == -5 and obs.error_joint == 4 and not obs.ready
    assert rt.status_string(runtime, -5) == "every gain must be finite and > 0"
    # a step after a failed init is refused, not run on garbage
    buf = np.zeros(7)
    status = runtime.lib.momobs_step_dt_d(
        ctypes.addressof(obs), DT, *(buf.ctypes.data,) * 3, None, buf.ctypes.data, None
    )
    assert status == -8


@pytest.mark.parametrize("field, joint", [("K", 2), ("K2", 5)])
def test_init_rejects_a_kalman_noise_that_is_not_positive(runtime, field, joint):
    """KF reads Q as K and R as K2: either not finite and > 0 is MOMOBS_ERR_GAIN at its joint."""
    for bad in (0.0, -1e-6, math.nan, math.inf):
        status, obs = _init(runtime, KF, **{field: (joint, bad)})
        assert status == -5 and obs.error_joint == joint and not obs.ready
    assert _init(runtime, KF)[0] == 0


def test_online_observer_c_equals_numpy(runtime, synthetic):
    """OnlineObserver, one sample at a time, through ctypes and through numpy: the same
    numbers (bit for bit, chattering included), and the C rollout's."""
    tau, beta, p, qd, _ = synthetic
    th = np.full(7, 4.0)
    fr = ObserverFriction(viscous=0.2, coulomb=0.3, v_c=0.02, offset=0.1)
    for gains in (FO, SOSM, SOSML, FFO, MO2, ESO, DOB, KFSS, KF):
        for dtype in ("float64", "float32"):
            kw = dict(thresholds=th, friction=fr, force=True, dtype=dtype)
            a = OnlineObserver(gains, DT, backend="c", **kw)
            b = OnlineObserver(gains, DT, backend="numpy", **kw)
            assert (a.backend, b.backend) == ("c", "numpy")
            ra = [a.step_terms(tau[k], beta[k], p[k], qd=qd[k]) for k in range(400)]
            rb = [b.step_terms(tau[k], beta[k], p[k], qd=qd[k]) for k in range(400)]
            ea, eb = np.array([r.tau_ext for r in ra]), np.array([r.tau_ext for r in rb])
            assert ea.dtype == eb.dtype == np.dtype(dtype)
            np.testing.assert_array_equal(ea, eb)
            np.testing.assert_array_equal([r.flags for r in ra], [r.flags for r in rb])
            x = [v[:400].astype(dtype) for v in (tau, beta, p, qd)]
            roll, _ = c_rollout(a.deployment, *x, dtype=dtype, runtime=runtime)
            np.testing.assert_array_equal(ea, roll)
            a.reset()
            assert np.array_equal(a.step_terms(tau[0], beta[0], p[0], qd=qd[0]).tau_ext, ea[0])
            for obs in (a, b):  # the in-place path: write the inputs, step, read the outputs
                obs.reset()
                got = []
                for k in range(400):
                    for buf, v in zip(obs.inputs, (tau, beta, p, qd), strict=True):
                        buf[:] = v[k]
                    got.append(obs.step_inputs().tau_ext.copy())
                np.testing.assert_array_equal(got, ea)


def test_step_refuses_non_finite_samples(runtime, synthetic):
    """momobs_step_dt_d (checked, as every step is by default): a NaN/inf input (qd only
    with friction) is refused with MOMOBS_ERR_INPUT, naming the joint, before the state
    moves; on finite samples it equals momobs_step_unchecked_d bit for bit (and
    momobs_inputs_finite_d says which samples are which)."""
    tau, beta, p, qd, _ = synthetic
    fr = ObserverFriction(viscous=0.2, coulomb=0.3, v_c=0.02, offset=0.1)
    lib, d = runtime.lib, ctypes.addressof
    for kw in ({}, {"friction": fr}):
        _, checked = _init(runtime)
        _, plain = _init(runtime)
        cfg = c_config(dep(SOSML, **kw), "float64", runtime)
        assert lib.momobs_init_d(d(checked), d(cfg)) == lib.momobs_init_d(d(plain), d(cfg)) == 0
        out_c, out_p = np.zeros(7), np.zeros(7)
        for k in range(60):
            x = [np.array(a[k]) for a in (tau, beta, p, qd)]
            if k in (20, 21, 22, 23):  # one bad value in tau, beta, p, then qd
                x[k - 20][k % 7] = (math.nan, math.inf, -math.inf, math.nan)[k - 20]
            ptrs = [a.ctypes.data for a in x]
            state = (np.array(checked.x), np.array(checked.y), checked.started)
            st = lib.momobs_step_dt_d(d(checked), DT, *ptrs, out_c.ctypes.data, None)
            qd_read = "friction" in kw
            bad = k in (20, 21, 22) or (k == 23 and qd_read)
            assert lib.momobs_inputs_finite_d(d(checked), *ptrs) == (not bad)
            if bad:
                assert st == rt.STATUS_INPUT == -9 and checked.error_joint == k % 7
                np.testing.assert_array_equal(checked.x, state[0])
                np.testing.assert_array_equal(checked.y, state[1])
                continue
            assert st == lib.momobs_step_unchecked_d(d(plain), DT, *ptrs, out_p.ctypes.data,
                                                     None)  # fmt: skip
            np.testing.assert_array_equal(out_c, out_p)
        assert checked.started and np.max(np.abs(out_c)) > 0.1
    assert rt.status_string(runtime, -9) == "an input (tau, beta, p or qd) is NaN or infinite"


def push_plant(T=500, n=7, push_at=300, joint=3, dtype="float64"):
    """An explicit-Euler momentum plant with no external torque but a 20 N push on ``joint``
    from sample ``push_at`` on: what a detector with 5 N thresholds must flag."""
    rng = np.random.default_rng(1)
    t = np.arange(T) * DT
    tau_e = np.zeros((T, n))
    tau_e[push_at:, joint] = 20.0
    tau = np.sin(3 * t[:, None] + rng.uniform(0, 3, n))
    beta = 0.3 * np.cos(2 * t[:, None] + rng.uniform(0, 3, n))
    drive = tau + beta + tau_e
    p = 0.1 + DT * np.concatenate([np.zeros((1, n)), np.cumsum(drive, 0)[:-1]])
    return [a.astype(dtype) for a in (tau, beta, p)]


#: what a step must refuse although every input is finite: it overflows the update
HUGE = {"float64": 1e308, "float32": 3e38}
BAD_AT, BAD_JOINT, PUSH_AT = 100, 3, 300
TH = np.full(7, 5.0)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("kind", ["FO", "SOSML", "KF"])
def test_step_refuses_a_sample_that_would_overflow_the_state(runtime, kind, dtype):
    """A finite p = 1e308 (float64) or 3e38 (float32) at one sample: momobs_step_d refuses
    it with MOMOBS_ERR_OVERFLOW naming the joint, writes nothing (state, tau_ext, flags), and
    the run goes on as the C rollout that never saw the sample -- the 20 N push is flagged.
    The unchecked step (the independent witness of the fault) takes the sample in: every
    later estimate of that joint is NaN/inf, rc >= 0, and the push is never flagged."""
    sfx = "d" if dtype == "float64" else "f"
    lib, d = runtime.lib, ctypes.addressof
    tau, beta, p = push_plant(dtype=dtype)
    p[BAD_AT, BAD_JOINT] = HUGE[dtype]
    cfg = c_config(dep(ALL[kind], thresholds=TH), dtype, runtime)
    checked, plain = _observer_struct(runtime, dtype), _observer_struct(runtime, dtype)
    for obs in (checked, plain):
        assert getattr(lib, f"momobs_init_{sfx}")(d(obs), d(cfg)) == 0
    step = getattr(lib, f"momobs_step_{sfx}")
    unchecked = getattr(lib, f"momobs_step_unchecked_{sfx}")
    real = ctypes.c_double if dtype == "float64" else ctypes.c_float
    got, got_flags, raw, raw_flags = [], [], [], []
    out, flags = np.full(7, -7.0, dtype), np.full(7, 7, np.intc)
    for k in range(len(tau)):
        ptrs = [a[k].ctypes.data for a in (tau, beta, p)]
        state = (np.array(checked.x), np.array(checked.y))
        before = (out.copy(), flags.copy())
        st = step(d(checked), *ptrs, None, out.ctypes.data, flags.ctypes.data)
        if k == BAD_AT:
            assert st == rt.STATUS_OVERFLOW == -10 and checked.error_joint == BAD_JOINT
            np.testing.assert_array_equal(checked.x, state[0])
            np.testing.assert_array_equal(checked.y, state[1])
            np.testing.assert_array_equal(out, before[0])
            np.testing.assert_array_equal(flags, before[1])
        else:
            assert st >= 0 and checked.error_joint == -1
            got.append(out.copy())
            got_flags.append(flags.copy())
        o, f = np.zeros(7, dtype), np.zeros(7, np.intc)
        assert unchecked(d(plain), real(DT), *ptrs, None, o.ctypes.data, f.ctypes.data) >= 0
        raw.append(o)
        raw_flags.append(f)
    clean = [np.delete(a, BAD_AT, 0) for a in (tau, beta, p)]
    ref, ref_flags = c_rollout(dep(ALL[kind], thresholds=TH), *clean, dtype=dtype,
                               runtime=runtime)  # fmt: skip
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(np.array(got_flags, bool), ref_flags)
    j, push = BAD_JOINT, PUSH_AT - 1  # the push's first sample, one sample fewer before it
    assert not ref_flags[:push, j].any() and ref_flags[push:, j].any()  # the push is seen
    raw, raw_flags = np.array(raw), np.array(raw_flags, bool)
    assert not np.isfinite(raw[BAD_AT + 2 :, j]).any()  # poisoned for good, silently
    assert not raw_flags[PUSH_AT:, j].any()  # and the push is never flagged
    assert rt.status_string(runtime, -10) == (
        "the sample would make the observer's state or estimate NaN or infinite"
    )


def test_rollout_and_driver_steps_are_checked(runtime, tmp_path):
    """momobs_rollout (Python's c_rollout) and the stand-alone driver go through the
    checked momobs_step: the overflowing sample stops them with its reason, not with NaN."""
    tau, beta, p = push_plant()
    p[BAD_AT, BAD_JOINT] = 1e308
    with pytest.raises(ExportError, match=r"state or estimate NaN or infinite \(code -10\)"):
        c_rollout(dep(FO), tau, beta, p, runtime=runtime)
    (tmp_path / "momobs_gains.h").write_text(to_c_header(FO, dt=DT, force=True))
    exe = tmp_path / "driver"
    rt.compile_c(rt.find_compiler(), [rt.DRIVER_SOURCE], exe, shared=False,
                 extra=["-I", tmp_path])  # fmt: skip
    np.concatenate([tau, beta, p, np.zeros_like(p)], 1).astype("<f8").tofile(tmp_path / "in")
    res = subprocess.run([exe, tmp_path / "in", tmp_path / "out"], capture_output=True,
                         text=True)  # fmt: skip
    assert res.returncode == 1
    assert f"momobs_step_d at sample {BAD_AT}: the sample would make" in res.stderr
    assert f"(joint {BAD_JOINT})" in res.stderr
    assert not hasattr(runtime.lib, "momobs_step_checked_d")  # ABI 2: momobs_step_dt is it


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_online_observer_refuses_nan_and_overflow_alike_on_both_backends(backend, dtype):
    """OnlineObserver, C and numpy, float64 and float32: a NaN sample and a finite one that
    would overflow the state (p = 1e308 / 3e38) are refused by default with one line naming
    the field or the joint and its values, the same line on both backends; the state is
    unchanged, so the run equals the C rollout without those samples and flags the push."""
    tau, beta, p = push_plant(dtype=dtype)
    obs = OnlineObserver(SOSML, DT, backend=backend, thresholds=TH, force=True, dtype=dtype)
    assert obs.backend == backend
    huge, nan = p[BAD_AT].copy(), p[BAD_AT + 1].copy()
    huge[BAD_JOINT], nan[5] = HUGE[dtype], math.nan
    line = (
        f"sample refused: it would make the observer's state or estimate NaN or infinite at "
        f"joint {BAD_JOINT} (tau {tau[BAD_AT, BAD_JOINT]:.6g}, beta "
        f"{beta[BAD_AT, BAD_JOINT]:.6g}, p {HUGE[dtype]:.6g}: a value too large); the "
        "observer's state is unchanged"
    )
    got, flags = [], []
    for k in range(len(tau)):
        if k in (BAD_AT, BAD_AT + 1):
            bad = huge if k == BAD_AT else nan
            for call in ("step_terms", "step_terms_dt", "step_inputs"):
                with pytest.raises(ExportError) as err:
                    if call == "step_inputs":
                        for buf, v in zip(obs.inputs[:3], (tau[k], beta[k], bad), strict=True):
                            buf[:] = v
                        obs.step_inputs()
                    else:
                        kw = {"dt": DT} if call == "step_terms_dt" else {}
                        obs.step_terms(tau[k], beta[k], bad, **kw)
                if k == BAD_AT:
                    assert str(err.value) == line
                else:
                    assert str(err.value).startswith("p must be finite: joint 5 is nan")
            continue
        est = obs.step_terms(tau[k], beta[k], p[k])
        got.append(est.tau_ext)
        flags.append(est.flags)
    clean = [np.delete(a, [BAD_AT, BAD_AT + 1], 0) for a in (tau, beta, p)]
    ref, ref_flags = c_rollout(obs.deployment, *clean, dtype=dtype)
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(flags, ref_flags)
    assert ref_flags[PUSH_AT - 2 :, BAD_JOINT].any()


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_online_observer_refuses_bad_samples_and_keeps_its_state(synthetic, backend):
    """Wrong sizes, NaN/inf and bad dt raise a one-line error naming the argument, on both
    backends and both C paths (the fast one and the converting one), and leave the state
    as it was: the run goes on exactly as the C rollout that never saw the bad samples."""
    tau, beta, p, qd, _ = synthetic
    th = np.full(7, 4.0)
    fr = ObserverFriction(viscous=0.2, coulomb=0.3, v_c=0.02, offset=0.1)
    obs = OnlineObserver(SOSML, DT, backend=backend, thresholds=th, friction=fr, force=True)
    assert obs.backend == backend
    nan_beta = np.array(beta[5])
    nan_beta[3] = math.nan
    inf_qd = list(qd[5])
    inf_qd[6] = -math.inf
    bad = [
        ((tau[5][:6], beta[5], p[5]), {}, r"tau must hold 7 values .*shape \(6,\)"),
        ((tau[5], beta[5][:1], p[5]), {}, r"beta must hold 7 values .*shape \(1,\)"),
        ((tau[5], beta[5], 0.5), {}, r"p must hold 7 values .*shape \(\)"),
        ((tau[5], beta[5], np.ones((7, 7))), {}, r"p must hold 7 values .*shape \(7, 7\)"),
        ((tau[5], ["a"] * 7, p[5]), {}, "beta must be 7 numbers"),
        ((tau[5], nan_beta, p[5]), {}, "beta must be finite: joint 3 is nan"),
        ((tau[5].tolist(), nan_beta, p[5]), {"dt": DT}, "beta must be finite: joint 3 is nan"),
        ((tau[5], beta[5], p[5]), {"qd": inf_qd}, "qd must be finite: joint 6 is -inf"),
        (
            (tau[5], beta[5], p[5]),
            {},
            "friction compensation and state-dependent thresholds need qd",
        ),
    ]
    dts = ((0.0, "0.0"), (-DT, "-0.001"), (math.nan, "nan"), (math.inf, "inf"),
           ("1e-3", "'1e-3'"), (True, "True"), (np.array([DT]), "array"))  # fmt: skip
    bad += [((tau[5], beta[5], p[5]), {"dt": dt}, rf"dt must be finite and > 0 \(s\), got {v}")
            for dt, v in dts]  # fmt: skip
    got = []
    for k in range(40):
        if k == 5:
            for args, kw, match in bad:
                kw = {"qd": qd[5], **kw}
                if match.startswith("friction"):
                    kw.pop("qd")
                with pytest.raises(ExportError, match=match):
                    obs.step_terms(*args, **kw)
            for buf, v in zip(obs.inputs, (tau[5], nan_beta, p[5], qd[5]), strict=True):
                buf[:] = v
            with pytest.raises(ExportError, match="beta must be finite: joint 3 is nan"):
                obs.step_inputs()
        got.append(obs.step_terms(tau[k], beta[k], p[k], qd=qd[k]).tau_ext)
    ref, _ = c_rollout(obs.deployment, tau[:40], beta[:40], p[:40], qd[:40])
    np.testing.assert_array_equal(got, ref)


def test_online_observer_outputs_and_accepted_inputs(synthetic):
    """step_terms returns arrays of its own (the next step leaves them alone); step_inputs
    returns the reused buffers, as documented. Lists, (1, n) and (n, 1) inputs and a dt of
    its own give the numbers of (n,) float64 arrays and the C rollout's."""
    tau, beta, p, _, _ = synthetic
    th = np.full(7, 4.0)
    a = OnlineObserver(SOSML, DT, backend="c", thresholds=th, force=True)
    b = OnlineObserver(SOSML, DT, backend="c", thresholds=th, force=True)
    kept, ra, rb = [], [], []
    for k in range(300):
        est = a.step_terms(tau[k], beta[k], p[k])
        kept.append((est, est.tau_ext.copy(), est.flags.copy()))
        shaped = (tau[k].tolist(), beta[k][None, :], p[k][:, None])
        rb.append(b.step_terms(*shaped, dt=DT if k % 2 else None))
        ra.append(est)
    for est, x, f in kept:  # not overwritten by the 299 steps that followed
        np.testing.assert_array_equal(est.tau_ext, x)
        np.testing.assert_array_equal(est.flags, f)
    roll, roll_flags = c_rollout(a.deployment, tau[:300], beta[:300], p[:300])
    for r in (ra, rb):
        np.testing.assert_array_equal([e.tau_ext for e in r], roll)
        np.testing.assert_array_equal([e.flags for e in r], roll_flags)
    assert roll_flags.any() and not roll_flags.all()
    first, second = a.step_inputs(), a.step_inputs()
    assert first.tau_ext is second.tau_ext and first.flags is second.flags  # reused
    # a dt of each sample's own (a measured period; numpy float64 or Python float) is the
    # one used: the C path equals the numpy backend fed the same periods, not the fixed-dt run
    dts = DT * (1 + 0.3 * np.sin(np.arange(300)))
    c = OnlineObserver(SOSML, DT, backend="c", thresholds=th, force=True)
    m = OnlineObserver(SOSML, DT, backend="numpy", thresholds=th, force=True)
    period = [dts[k] if k % 2 else float(dts[k]) for k in range(300)]
    rc = [c.step_terms(tau[k], beta[k], p[k], dt=period[k]).tau_ext for k in range(300)]
    rm = [m.step_terms(tau[k], beta[k], p[k], dt=period[k]).tau_ext for k in range(300)]
    np.testing.assert_array_equal(rc, rm)
    assert np.max(np.abs(np.array(rc) - roll)) > 1e-3
    c.reset()
    for k in range(300):  # the in-place path with the same periods
        for buf, v in zip(c.inputs[:3], (tau, beta, p), strict=True):
            buf[:] = v[k]
        np.testing.assert_array_equal(c.step_inputs(dt=period[k]).tau_ext, rc[k])


def test_cache_is_reused_and_rebuilt_when_tampered(tmp_path):
    lib = rt.build_library(directory=tmp_path)
    meta = json.loads(lib.with_suffix(".json").read_text())
    assert meta["flags"][: len(rt.CFLAGS)] == list(rt.CFLAGS)
    mtime = lib.stat().st_mtime_ns
    assert rt.build_library(directory=tmp_path) == lib and lib.stat().st_mtime_ns == mtime
    lib.write_bytes(lib.read_bytes() + b"tampered")  # not the library that was built
    assert rt.build_library(directory=tmp_path) == lib
    assert hashlib.sha256(lib.read_bytes()).hexdigest() == meta["library_sha256"]


def test_generated_header_and_driver_program(runtime, synthetic, tmp_path):
    """`momobs export --to c` compiles with the driver under -Werror -pedantic, and the
    program's estimates and flags equal the runtime's through Python."""
    tau, beta, p, qd, _ = synthetic
    th = np.linspace(3.0, 6.0, 7)
    (tmp_path / "momobs_gains.h").write_text(to_c_header(SOSML, dt=DT, thresholds=th, force=True))
    exe = tmp_path / "driver"
    rt.compile_c(rt.find_compiler(), [rt.DRIVER_SOURCE], exe, shared=False,
                 extra=["-I", tmp_path])  # fmt: skip
    rows = np.concatenate([tau, beta, p, qd], axis=1)
    rows.astype("<f8").tofile(tmp_path / "in.bin")
    subprocess.run([exe, tmp_path / "in.bin", tmp_path / "out.bin"], check=True)
    raw = (tmp_path / "out.bin").read_bytes()
    T = len(tau)
    est = np.frombuffer(raw[: T * 7 * 8], "<f8").reshape(T, 7)
    flags = np.frombuffer(raw[T * 7 * 8 :], np.uint8).reshape(T, 7).astype(bool)
    ref, ref_flags = c_rollout(dep(SOSML, thresholds=th), tau, beta, p, runtime=runtime)
    np.testing.assert_array_equal(est, ref)
    np.testing.assert_array_equal(flags, ref_flags)
    # a header with a gain the runtime rejects makes the program fail with the message
    bad = to_c_header(SOSML, dt=DT, force=True).replace("{60.0,", "{-60.0,")
    (tmp_path / "momobs_gains.h").write_text(bad)
    rt.compile_c(rt.find_compiler(), [rt.DRIVER_SOURCE], exe, shared=False,
                 extra=["-I", tmp_path])  # fmt: skip
    res = subprocess.run([exe, tmp_path / "in.bin", tmp_path / "o2.bin"], capture_output=True,
                         text=True)  # fmt: skip
    assert res.returncode == 1 and "every gain must be finite and > 0 (joint 0)" in res.stderr


def test_kalman_filter_exports_to_the_c_header_and_driver(runtime, synthetic, tmp_path):
    """`momobs export GAINS --to c` of a KF gains file: Q and R land in K and K2 under
    MOMOBS_KF, and the driver's run equals the runtime's through Python."""
    from momobs_jax.apps.cli import main

    tau, beta, p, qd, _ = synthetic
    record = {"observer": "KF", "joints": 7, "discretization": "explicit",
              "Q": KF.Q.tolist(), "R": KF.R.tolist()}  # fmt: skip
    (tmp_path / "kf.json").write_text(json.dumps(record))
    header = tmp_path / "momobs_gains.h"
    args = ["export", str(tmp_path / "kf.json"), "--to", "c", "--dt", str(DT), "--force"]
    assert main([*args, "--out", str(header)]) == 0
    text = header.read_text()
    assert "#define MOMOBS_GAINS_KIND MOMOBS_KF" in text
    assert "#define MOMOBS_GAINS_K {" in text and "#define MOMOBS_GAINS_K2 {" in text
    exe = tmp_path / "driver"
    rt.compile_c(rt.find_compiler(), [rt.DRIVER_SOURCE], exe, shared=False,
                 extra=["-I", tmp_path])  # fmt: skip
    np.concatenate([tau, beta, p, qd], axis=1).astype("<f8").tofile(tmp_path / "in.bin")
    subprocess.run([exe, tmp_path / "in.bin", tmp_path / "out.bin"], check=True)
    est = np.frombuffer((tmp_path / "out.bin").read_bytes()[: len(tau) * 7 * 8], "<f8")
    ref, _ = c_rollout(dep(KF), tau, beta, p, runtime=runtime)
    np.testing.assert_array_equal(est.reshape(len(tau), 7), ref)


@pytest.fixture(scope="module")
def arm7_run():
    """arm7 along a sinusoid with a load hanging from link 7 and a bump on joint 4 (MJX,
    float64): the observers' inputs on the measured state."""
    with jax.enable_x64(True):
        arm7 = mo.load_robot("arm7")
        dt = arm7.dt
        ref, dist = load_and_bump(arm7)
        traj = mo.simulate(arm7, ref, dist, jax.random.PRNGKey(0), wrench_body="link7")
        x = arm7.observer_input(traj.q_mes, traj.qd_mes, traj.tau_mes)
        assert x.p.dtype == jnp.float64
        measured = [np.asarray(a) for a in (traj.q_mes, traj.qd_mes, traj.tau_mes)]
        return dt, [np.asarray(a) for a in x], np.asarray(traj.tau_ext), arm7, measured


@pytest.mark.slow
def test_c_runtime_on_arm7_trajectory(runtime, arm7_run):
    dt, (tau, beta, p), tau_ext, _, _ = arm7_run
    assert dt == DT
    c_fo, _ = c_rollout(dep(FO), tau, beta, p, runtime=runtime)
    assert np.max(np.abs(c_fo - jitted(FO, tau, beta, p)[0])) <= 1e-12
    assert np.max(np.abs(tau_ext)) > 2.0  # the observers have something to estimate
    for gains in (SOSM, SOSML):
        c, _ = c_rollout(dep(gains), tau, beta, p, runtime=runtime)
        assert np.max(np.abs(c - op_by_op(gains, tau, beta, p)[0])) <= 1e-12
        ref, _ = jitted(gains, tau, beta, p)
        s1 = np.asarray(gains[0])
        tol = 0.25 * 2.5 * s1 * DT
        assert np.all(np.abs(window_means(c[300:]) - window_means(ref[300:])) <= tol)


@pytest.mark.slow
def test_online_observer_with_the_robots_dynamics(runtime, arm7_run):
    """step(q, qd, tau): M, C^T qd, g and the passive torque from the robot at each sample
    (its single-sample functions, jitted), then the C runtime: equal to the runtime fed the
    library's vmapped robot.observer_input on the same measured signals (FO, float64)."""
    dt, (tau_k, beta, p), _, arm7, (q, qd, tau) = arm7_run
    T = 200  # the load hangs from link 7 from sample 100
    with jax.enable_x64(True):
        obs = OnlineObserver(FO, dt, robot=arm7, backend="c", force=True)
        online = np.array([obs.step(q[k], qd[k], tau[k]).tau_ext for k in range(T)])
    ref, _ = c_rollout(dep(FO), tau_k[:T], beta[:T], p[:T], runtime=runtime)
    assert np.max(np.abs(ref)) > 0.1
    assert np.max(np.abs(online - ref)) <= 1e-10


def test_runtime_kinds_are_the_headers_enum_and_the_registrys():
    """``runtime.KINDS`` is ``enum momobs_kind`` as momobs_observer.h declares it, and every
    observer the registry gives a C kind names one of them, with fields of the config struct."""
    import re

    from momobs_jax.observers.registry import KINDS, c_observers, c_runtime

    header = rt.HEADER.read_text()
    body = re.search(r"enum momobs_kind \{([^}]*)\}", header).group(1)
    enum = {k.strip(): int(v) for k, v in (item.split("=") for item in body.split(","))}
    assert rt.KINDS == enum
    assert c_observers() == ("FO", "SOSM", "SOSML", "FFO", "MO2", "ESO", "DOB", "KF", "KFSS")
    fields = {name for name, _ in rt.load_runtime().config["float64"]._fields_}
    for name in c_observers():
        kind, to_config = c_runtime(name)
        assert kind in enum and set(to_config.values()) <= fields
        assert set(to_config) == set(KINDS[name]._fields)
