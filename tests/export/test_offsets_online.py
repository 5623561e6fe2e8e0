"""Offsets re-estimated online for a deployed observer: OffsetTracker equals
momobs_jax.logs.online_offsets (the library's scan) in float64, with and without forgetting
and with friction compensated; on a plant with a constant sensor bias it finds the bias
exactly, and OnlineObserver.set_offsets removes it from the estimate on both backends."""

import jax
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax import logs
from momobs_jax.export import ExportError, ObserverFriction, OffsetTracker, OnlineObserver

DT = 1e-3


def _inputs(T=600, n=3, seed=0):
    rng = np.random.default_rng(seed)
    tau, beta = rng.normal(0, 1, (T, n)), rng.normal(0, 0.3, (T, n))
    p = np.cumsum(rng.normal(0, 1e-3, (T, n)), axis=0)
    qd = rng.normal(0, 0.5, (T, n))
    free = rng.uniform(size=T) < 0.7
    return tau, beta, p, qd, free


@pytest.mark.parametrize("horizon", [None, 0.05])
def test_tracker_equals_the_library_online_estimate(horizon):
    tau, beta, p, qd, free = _inputs()
    fr = ObserverFriction(viscous=[0.2, 0.0, 0.5], coulomb=[0.3, 0.1, 0.0], v_c=[0.02, 0.1, 1.0])
    tr = OffsetTracker(3, DT, horizon=horizon, friction=fr)
    got = np.array([tr.update(tau[k], beta[k], p[k], qd[k], free=bool(free[k]))
                    for k in range(len(tau))])  # fmt: skip
    model = logs.FrictionModel(np.asarray(fr.viscous), np.asarray(fr.coulomb), np.zeros(3),
                               np.zeros(3), v_c=np.asarray(fr.v_c))  # fmt: skip
    with jax.enable_x64(True):
        known = tau + logs.friction_torque(model, qd)  # the library's compensated torque
        ref = np.asarray(logs.online_offsets(mo.ObserverInput(known, beta, p), free, DT,
                                             horizon=horizon))  # fmt: skip
    np.testing.assert_allclose(got, -ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_a_constant_bias_is_found_and_removed(backend):
    """p_{k+1} = p_k + dt (tau + beta + b + contact): the bias b is the free samples'
    unexplained torque exactly; compensated, the FO's estimate on free samples is ~0."""
    T, n = 1500, 2
    rng = np.random.default_rng(1)
    bias = np.array([0.7, -0.4])
    tau, beta = rng.normal(0, 1, (T, n)), rng.normal(0, 0.2, (T, n))
    contact = np.zeros((T, n))
    contact[300:500] = [3.0, 1.0]
    free = np.ones(T, bool)
    free[290:510] = False
    p = np.concatenate([np.zeros((1, n)), DT * np.cumsum(tau + beta + bias + contact, 0)[:-1]])
    obs = OnlineObserver(mo.FirstOrderGains(K=50.0), DT, joints=n, backend=backend)
    tr = OffsetTracker.for_observer(obs)
    for k in range(1000):
        est = obs.step_terms(tau[k], beta[k], p[k])
        tr.update(tau[k], beta[k], p[k], free=bool(free[k]))
    np.testing.assert_allclose(est.tau_ext, bias, atol=1e-6)  # the FO sees the bias
    np.testing.assert_allclose(tr.offset, -bias, rtol=1e-9)
    assert tr.free_time == pytest.approx(DT * (1000 - 1 - 220 - 1), rel=1e-12)
    obs.set_offsets(tr.offset)
    np.testing.assert_allclose(obs.offsets, -bias, rtol=1e-9)
    out = np.array([obs.step_terms(tau[k], beta[k], p[k]).tau_ext for k in range(1000, T)])
    assert np.abs(out).max() < 1e-6


def test_tracker_refuses_bad_input():
    with pytest.raises(ExportError, match="dt must be"):
        OffsetTracker(2, 0.0)
    with pytest.raises(ExportError, match="horizon must be"):
        OffsetTracker(2, DT, horizon=-1.0)
    tr = OffsetTracker(2, DT, friction=ObserverFriction(viscous=0.1, v_c=0.01))
    with pytest.raises(ExportError, match="tau must hold 2 values"):
        tr.update([0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], free=True)
    with pytest.raises(ExportError, match="p must be finite"):
        tr.update([0.0, 0.0], [0.0, 0.0], [np.nan, 0.0], [0.0, 0.0], free=True)
    with pytest.raises(ExportError, match="need qd"):
        tr.update([0.0, 0.0], [0.0, 0.0], [0.0, 0.0], free=True)
    obs = OnlineObserver(mo.FirstOrderGains(K=50.0), DT, joints=2, backend="numpy")
    with pytest.raises(ExportError, match="offset holds NaN"):
        obs.set_offsets([np.nan, 0.0])
