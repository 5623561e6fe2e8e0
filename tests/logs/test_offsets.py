"""Torque-sensor offsets (momobs_jax.logs.offsets): the offsets-only fit and the online
estimate against injected offsets and the momentum balance's closed forms, on logs whose
balance holds exactly for arm7 (MuJoCo C's terms, tests/logs/test_payload.py's builder)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_payload import FRICTION, _exact_log

import momobs_jax as mo
from momobs_jax import logs
from momobs_jax.observers.inputs import ObserverInput

OFFSET = np.array([0.3, -0.2, 0.1, 0.25, -0.15, 0.1, 0.05])


@pytest.fixture(scope="module")
def arm():
    with jax.enable_x64(True):
        yield mo.load_robot("arm7")


def _still(arm, noise=0.0, seed=0):
    only = FRICTION._replace(viscous=np.zeros(7), coulomb=np.zeros(7), offset=OFFSET)
    return _exact_log(arm, arm, friction=only, noise=noise, seed=seed, still=True)


def test_offsets_of_a_log_holding_still_are_the_injected_ones(arm):
    fit = logs.identify_offsets(_still(arm), arm)
    np.testing.assert_allclose(fit.offset, OFFSET, atol=1e-9)
    np.testing.assert_array_equal(fit.model.offset, fit.offset)
    assert np.all(fit.model.viscous == 0)
    noisy = logs.identify_offsets(_still(arm, noise=np.sqrt(5e-8), seed=4), arm)
    err = np.abs(noisy.offset - OFFSET)
    assert np.all(err < 4 * noisy.stderr) and np.all(noisy.stderr > 0), (err, noisy.stderr)
    # a moving log: offsets alone warn that friction is left in; with it known, exact
    moving = _exact_log(arm, arm)
    with pytest.warns(logs.LogWarning, match="vary with the velocity"):
        logs.identify_offsets(moving, arm)
    known = FRICTION._replace(offset=np.zeros(7))
    fit = logs.identify_offsets(moving, arm, friction=known)
    np.testing.assert_allclose(fit.offset, FRICTION.offset, atol=1e-9)
    np.testing.assert_array_equal(fit.model.viscous, FRICTION.viscous)


def test_online_offsets_are_the_closed_form_over_the_free_samples(arm):
    log = _still(arm)
    x = logs.observer_inputs(log, arm)
    x = ObserverInput(*(np.asarray(a, np.float64) for a in x))
    T, dt = log.samples, 1e-3
    # a push the flag keeps out: 5 N·m on joint 2 between samples 800 and 1200
    push = np.zeros((T, 7))
    push[800:1200, 1] = 5.0
    x0, x = x, x._replace(tau=x.tau - push)  # the observer sees tau_e = offset + push
    free = np.ones(T, bool)
    free[800:1200] = False  # exactly the push: the step into the free stretch uses its last sample
    with jax.enable_x64(True):
        est = np.asarray(logs.online_offsets(x, free, dt))
    np.testing.assert_allclose(est[-1], OFFSET, atol=1e-9)
    np.testing.assert_array_equal(est[0], 0.0)  # the prior before a free step
    # one free stretch [a, b]: (p_b - p_a - dt sum_a^{b-1} (tau + beta)) / (dt (b - a))
    a, b = 100, 700
    only = np.zeros(T, bool)
    only[a : b + 1] = True
    drive = x.tau + x.beta
    want = (x.p[b] - x.p[a] - dt * drive[a:b].sum(0)) / (dt * (b - a))
    with jax.enable_x64(True):
        got = np.asarray(logs.online_offsets(x, only, dt))
    np.testing.assert_allclose(got[b], want, rtol=1e-12)
    np.testing.assert_array_equal(got[-1], got[b])  # held while not free
    # forgetting: a step of the offset at k0 is followed as lam^K of the old one
    h, k0 = 0.1, 1500
    step = x0._replace(tau=x0.tau - np.where(np.arange(T)[:, None] >= k0, 1.0, 0.0))
    with jax.enable_x64(True):
        est = np.asarray(logs.online_offsets(step, np.ones(T, bool), dt, horizon=h))
    lam = np.exp(-dt / h)
    K = T - 1 - k0
    w_old = lam**K * (1 - lam**k0) / (1 - lam)  # weights of the old and new increments
    w_new = (1 - lam**K) / (1 - lam)
    want = OFFSET + w_new / (w_old + w_new)
    np.testing.assert_allclose(est[-1], want, rtol=1e-9)


def test_the_online_update_is_jittable_and_keeps_float32(arm):
    x = ObserverInput(*(jnp.ones(7, jnp.float32) * v for v in (1.0, 2.0, 3.0)))
    state = logs.offsets_init(x, free=True)
    step = jax.jit(logs.offsets_update)
    state, o = step(state, x._replace(p=x.p + 1e-3 * 3.5), True, 1e-3)
    assert o.dtype == jnp.float32 and state.num.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(o), 3.5 - 3.0, rtol=1e-4)  # (dp - dt (tau+beta))/dt
    with pytest.raises(ValueError, match="free must be"):
        logs.online_offsets(ObserverInput(*(jnp.ones((5, 7)),) * 3), np.ones(4, bool), 1e-3)
    with pytest.raises(ValueError, match="horizon must be > 0"):
        logs.online_offsets(ObserverInput(*(jnp.ones((5, 7)),) * 3), np.ones(5, bool), 1e-3, 0.0)
