"""State-dependent thresholds deployed: the C runtime (double and float), OnlineObserver's two
backends, the C header with the driver program, the ROS 2 parameters and the calibration file
all evaluate momobs_jax.detection's rule: flags equal to the library's float64 alarms, the
double runtime's equal to them sample for sample, bad values refused by name."""

import ctypes
import json
import math
import subprocess

import jax
import numpy as np
import pytest
import yaml
from test_c_runtime import DT, FO, SOSML, plant

import momobs_jax as mo
from momobs_jax import detection
from momobs_jax.export import (
    ExportError,
    OnlineObserver,
    c_rollout,
    calibration_record,
    franka_cpp,
    load_deployment,
    to_c_header,
    to_ros2,
)
from momobs_jax.export import runtime as rt

RULE = detection.state_thresholds(
    np.linspace(2.0, 3.5, 7), qd_gain=np.linspace(0.5, 2.0, 7), qdd_gain=0.05,
    tau_gain=np.linspace(0.0, 1.0, 7), qdd_cutoff=15.0,
)  # fmt: skip


@pytest.fixture(scope="module")
def runtime(tmp_path_factory):
    return rt.load_runtime(directory=tmp_path_factory.mktemp("momobs_c_cache"))


@pytest.fixture(scope="module")
def data():
    tau, beta, p, qd, _ = plant(T=1200)
    return tau, beta, p, 3.0 * qd  # faster joints: thresholds that move


def _library_alarms(rule, est, tau, qd):
    """momobs_jax.detection's float64 alarms and thresholds of the estimates ``est``."""
    with jax.enable_x64(True):
        flags = detection.alarms(rule, est, qd, DT, tau)
        return np.asarray(flags), np.asarray(detection.threshold_series(rule, qd, DT, tau))


@pytest.mark.parametrize("gains", [FO, SOSML], ids=["FO", "SOSML"])
def test_c_runtime_flags_equal_the_library_rule(runtime, data, gains):
    """The C runtime's flags of its own estimates are the library rule's, in double (away
    from exact ties) and in float (away from 1e-3 relative ties); the observer's estimates
    themselves are tested against the library in test_c_runtime.py."""
    tau, beta, p, qd = data
    dep = load_deployment(gains, dt=DT, thresholds=RULE, force=True)
    assert dep.state_thresholds is RULE and np.array_equal(dep.thresholds, RULE.base)
    est, flags = c_rollout(dep, tau, beta, p, qd, runtime=runtime)
    ref_flags, h = _library_alarms(RULE, est, tau, qd)
    clear = np.abs(np.abs(est) - h) > 1e-12 * h
    assert clear.mean() > 0.99 and 0.05 < ref_flags.mean() < 0.95  # both answers occur
    np.testing.assert_array_equal(flags[clear], ref_flags[clear])
    # constant thresholds at the rule's base flag otherwise: the rule is what moved them
    _, const = c_rollout(load_deployment(gains, dt=DT, thresholds=RULE.base, force=True), tau,
                         beta, p, qd, runtime=runtime)  # fmt: skip
    assert (const != flags).mean() > 0.05
    est32, flags32 = c_rollout(dep, tau, beta, p, qd, dtype="float32", runtime=runtime)
    ref32, h32 = _library_alarms(RULE, est32.astype(np.float64), tau, qd)
    clear32 = np.abs(np.abs(est32) - h32) > 1e-4 * h32
    assert clear32.mean() > 0.99
    np.testing.assert_array_equal(flags32[clear32], ref32[clear32])


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_online_observer_backends_equal_the_c_rollout(runtime, data, dtype):
    tau, beta, p, qd = data
    dep = load_deployment(SOSML, dt=DT, thresholds=RULE, force=True)
    ref_est, ref_flags = c_rollout(dep, tau, beta, p, qd, dtype=dtype, runtime=runtime)
    for backend in ("c", "numpy"):
        obs = OnlineObserver(dep, backend=backend, dtype=dtype)
        got = [obs.step_terms(tau[k], beta[k], p[k], qd=qd[k]) for k in range(1000)]
        np.testing.assert_array_equal(np.array([g.tau_ext for g in got]), ref_est[:1000])
        np.testing.assert_array_equal(np.array([g.flags for g in got]), ref_flags[:1000])
        with pytest.raises(ExportError, match="state-dependent thresholds need qd"):
            obs.step_terms(tau[1000], beta[1000], p[1000])
        # an acceleration that overflows: refused, the state kept
        huge = np.full(7, 1e308 if dtype == "float64" else 3e38)
        with pytest.raises(ExportError, match="NaN or infinite"):
            obs.step_terms(tau[1000], beta[1000], p[1000], qd=-huge)
        nxt = obs.step_terms(tau[1000], beta[1000], p[1000], qd=qd[1000])
        np.testing.assert_array_equal(nxt.flags, ref_flags[1000])


def test_c_header_and_driver_program_evaluate_the_rule(runtime, data, tmp_path):
    tau, beta, p, qd = data
    text = to_c_header(SOSML, dt=DT, thresholds=RULE, force=True)
    assert "MOMOBS_GAINS_HAS_STATE_THRESHOLDS 1" in text and "MOMOBS_GAINS_QDD_CUTOFF 15.0" in text
    (tmp_path / "momobs_gains.h").write_text(text)
    exe = tmp_path / "driver"
    rt.compile_c(rt.find_compiler(), [rt.DRIVER_SOURCE], exe, shared=False,
                 extra=["-I", tmp_path])  # fmt: skip
    np.concatenate([tau, beta, p, qd], axis=1).astype("<f8").tofile(tmp_path / "in.bin")
    subprocess.run([exe, tmp_path / "in.bin", tmp_path / "out.bin"], check=True)
    raw = (tmp_path / "out.bin").read_bytes()
    T = len(tau)
    flags = np.frombuffer(raw[T * 7 * 8 :], np.uint8).reshape(T, 7).astype(bool)
    dep = load_deployment(SOSML, dt=DT, thresholds=RULE, force=True)
    np.testing.assert_array_equal(flags, c_rollout(dep, tau, beta, p, qd, runtime=runtime)[1])


def test_init_refuses_bad_state_threshold_config(runtime):
    dep = load_deployment(FO, dt=DT, thresholds=RULE)
    from momobs_jax.export.online import c_config

    for field, value in (("qdd_cutoff", 0.0), ("qdd_cutoff", math.nan), ("threshold_qd", -1.0),
                         ("threshold_tau", math.inf), ("use_thresholds", 0)):  # fmt: skip
        cfg = c_config(dep, runtime=runtime)
        if field in ("qdd_cutoff", "use_thresholds"):
            setattr(cfg, field, value)
        else:
            getattr(cfg, field)[2] = value
        obs = (ctypes.c_double * 2048)()
        code = runtime.lib.momobs_init_d(ctypes.addressof(obs), ctypes.addressof(cfg))
        assert code == -6, (field, value)  # MOMOBS_ERR_THRESHOLD


def test_calibration_file_ros2_parameters_and_exports(tmp_path):
    from momobs_jax.apps.ros2_node import _flatten, check_parameters

    rng = np.random.default_rng(0)
    qd = rng.normal(0, 1, (4, 400, 7))
    est = (0.1 + 0.2 * np.abs(qd)) * rng.standard_normal(qd.shape)
    cal = detection.calibrate(est, qd, DT, alpha=0.01)
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(calibration_record(cal)))
    dep = load_deployment(FO, dt=DT, calibration=path)
    rule = dep.state_thresholds
    assert rule is not None and dep.threshold_source == f"calibration file {path}"
    for a, b in zip(rule, cal.rule, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-15)
    # the ROS 2 parameters file carries the rule, and the node reads it back
    doc = yaml.safe_load(to_ros2(dep))
    params = _flatten(doc["/momobs_observer"]["ros__parameters"])
    _, kwargs, _ = check_parameters(params, "params", mo.point_mass(), 7)
    back = kwargs["thresholds"]
    for name in ("base", "qd_gain", "qdd_gain", "tau_gain", "qdd_cutoff"):
        np.testing.assert_allclose(getattr(back, name), getattr(rule, name), rtol=1e-15)
    with pytest.raises(ValueError, match="params: detection.qd_gain needs"):
        check_parameters({"detection.qd_gain": 1.0}, "params", mo.point_mass(), 7)
    with pytest.raises(ValueError, match="detection.qdd_cutoff"):
        check_parameters({**params, "detection.qdd_cutoff": -2.0}, "params", mo.point_mass(), 7)
    assert mo.export.to_dict(dep)["state_thresholds"]["qdd_cutoff"] == rule.qdd_cutoff
    with pytest.raises(ExportError, match="libfranka's collision thresholds are constant"):
        franka_cpp(FO, dt=DT, calibration=path, force_thresholds=[20.0] * 6)
    # a calibration file's bad table is refused by key
    record = calibration_record(cal)
    for key, value, msg in (("qd_gain", [-1.0] * 7, "qd_gain must be >= 0"),
                            ("qdd_cutoff", "fast", "qdd_cutoff must be a frequency"),
                            ("speed", 1.0, "unknown key")):  # fmt: skip
        bad = json.loads(json.dumps(record))
        bad["state_thresholds"][key] = value
        path.write_text(json.dumps(bad))
        with pytest.raises(ExportError, match=msg):
            load_deployment(FO, dt=DT, calibration=path)
