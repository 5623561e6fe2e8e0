"""Payload identification (momobs_jax.logs.payload): the model with a payload against MuJoCo's
Jacobians in closed form, the compensation against the model with the payload, and the joint
fit of payload, friction and offsets on logs whose momentum balance holds exactly for a plant
built here with MjSpec (not with with_payload), its terms from MuJoCo's C library."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax import logs
from momobs_jax.sim import native

MASS, COM = 1.5, np.array([0.03, -0.02, 0.05])
INERTIA = np.array([[4e-3, 5e-4, 0.0], [5e-4, 3e-3, -2e-4], [0.0, -2e-4, 2e-3]])
FRICTION = logs.FrictionModel(
    viscous=np.array([0.8, 0.8, 0.5, 0.5, 0.3, 0.3, 0.2]),
    coulomb=np.array([1.5, 1.5, 1.0, 1.0, 0.5, 0.4, 0.3]),
    offset=np.array([0.3, -0.2, 0.1, 0.25, -0.15, 0.1, 0.05]),
    stribeck=np.zeros(7),
    v_c=0.05,
)


def _plant(arm, mass=MASS, com=COM, inertia=INERTIA):
    """arm7 with a body on link7 written here with MjSpec (the truth: not with_payload's)."""
    spec = mujoco.MjSpec.from_file(arm.source) if arm.source else arm.spec.copy()
    b = spec.body("link7").add_body(name="box", pos=list(com))
    b.explicitinertial = True
    b.ipos = [0.0, 0.0, 0.0]  # MjSpec's default is not the body's origin
    b.mass = mass
    b.fullinertia = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1],
                     inertia[0, 2], inertia[1, 2]]  # fmt: skip
    return mo.Robot.from_mj_model(spec.compile(), "arm7+box")


def _motion(arm, T=2501, dt=1e-3, amp=0.6):
    t = np.arange(T) * dt
    w = 2 * np.pi * np.linspace(0.35, 0.9, 7)
    phase = np.linspace(0, 2, 7)
    q = arm.mj_model.key_qpos[0] + amp * np.sin(w * t[:, None] + phase)
    return t, q, amp * w * np.cos(w * t[:, None] + phase)


def _exact_log(arm, plant, friction=FRICTION, noise=0.0, seed=0, still=False):
    """A log whose logged torque makes the plant's discrete momentum balance exact:
    p[k+1] - p[k] = dt (tau[k] + passive[k] + beta[k] + f(qd[k])), MuJoCo C's terms."""
    t, q, qd = _motion(arm)
    if still:
        q, qd = np.broadcast_to(q[:1], q.shape).copy(), np.zeros_like(qd)
    dt = t[1] - t[0]
    x = native.observer_inputs(plant, q, qd, np.zeros_like(q))
    tau = (
        np.diff(x.p, axis=0) / dt
        - x.tau[:-1]
        - x.beta[:-1]
        - logs.friction_torque(friction, qd[:-1])
    )
    meas = qd[:-1] + np.random.default_rng(seed).normal(0, noise, qd[:-1].shape)
    return logs.make_log(t[:-1], q[:-1], meas, tau, None, arm.joint_names, "exact")


@pytest.fixture(scope="module")
def arm():
    import jax

    with jax.enable_x64(True):
        yield mo.load_robot("arm7")


def test_with_payload_is_the_rigid_body_of_mujocos_jacobians(arm):
    """Gravity and mass matrix of the payload = J^T m g and J_v^T m J_v + J_w^T R I R^T J_w
    at its centre, with mj_jac of the robot without it."""
    loaded = logs.with_payload(arm, MASS, COM, INERTIA)
    assert loaded.end_body == "link7" and loaded.nv == 7
    m0, m1 = arm.mj_model, loaded.mj_model
    d0, d1 = mujoco.MjData(m0), mujoco.MjData(m1)
    rng = np.random.default_rng(1)
    b = arm.body_id("link7")
    for q in rng.uniform(-1.5, 1.5, (3, 7)):
        for m, d in ((m0, d0), (m1, d1)):
            d.qpos[:], d.qvel[:] = q, 0
            mujoco.mj_forward(m, d)
        R = d0.xmat[b].reshape(3, 3)
        point = d0.xpos[b] + R @ COM
        jv, jw = np.zeros((3, 7)), np.zeros((3, 7))
        mujoco.mj_jac(m0, d0, jv, jw, point, b)
        np.testing.assert_allclose(d1.qfrc_bias - d0.qfrc_bias,
                                   jv.T @ (MASS * -m0.opt.gravity), atol=1e-10)  # fmt: skip
        full = [np.zeros((7, 7)) for _ in range(2)]
        mujoco.mj_fullM(m0, d0, full[0])
        mujoco.mj_fullM(m1, d1, full[1])
        want = MASS * jv.T @ jv + jw.T @ R @ INERTIA @ R.T @ jw
        np.testing.assert_allclose(full[1] - full[0], want, atol=1e-10)
    p = logs.Payload(MASS, COM, INERTIA, "link7")
    back = logs.Payload.from_parameters(p.parameters(), "link7")
    np.testing.assert_allclose(back.inertia, INERTIA, atol=1e-15)
    with pytest.raises(ValueError, match="arm7 has no body 'hand'; its bodies are"):
        logs.with_payload(arm, 1.0, COM, body="hand")
    with pytest.raises(ValueError, match="payload mass must be"):
        logs.with_payload(arm, -1.0, COM)
    with pytest.raises(ValueError, match="not a rigid body's"):
        logs.with_payload(arm, 1.0, COM, np.array([1.0, 0.1, 0.1]))


def test_payload_friction_and_offsets_are_exact_on_an_exact_balance(arm):
    plant = _plant(arm)
    log = _exact_log(arm, plant)
    fit = logs.identify_payload(log, arm, v_c=0.05)
    assert fit.payload.mass == pytest.approx(MASS, rel=1e-8)
    np.testing.assert_allclose(fit.payload.com, COM, atol=1e-9)
    np.testing.assert_allclose(fit.payload.inertia, INERTIA, atol=1e-8)
    for k in ("viscous", "coulomb", "offset"):
        np.testing.assert_allclose(getattr(fit.friction.model, k), getattr(FRICTION, k),
                                   atol=1e-8)  # fmt: skip


@pytest.mark.slow
def test_a_point_mass_is_exact_with_inertia_false(arm):
    """The fixed point on m c: the point mass's inertia about the body origin."""
    point = _plant(arm, inertia=np.full((3, 3), 0.0) + 1e-12 * np.eye(3))
    fit = logs.identify_payload(_exact_log(arm, point), arm, inertia=False, v_c=0.05)
    assert fit.payload.mass == pytest.approx(MASS, rel=1e-7)
    np.testing.assert_allclose(fit.payload.com, COM, atol=1e-8)
    np.testing.assert_array_equal(fit.payload.inertia, 0.0)
    assert np.all(fit.stderr.inertia == 0)


@pytest.mark.slow
def test_payload_with_noise_within_its_standard_errors_and_widths_identified(arm):
    plant = _plant(arm)
    log = _exact_log(arm, plant, noise=np.sqrt(5e-8), seed=2)
    fit = logs.identify_payload(log, arm)  # the defaults: inertia, widths
    err_m, err_c = fit.payload.mass - MASS, fit.payload.com - COM
    assert abs(err_m) < 4 * fit.stderr.mass and abs(err_m) < 0.05 * MASS
    assert np.all(np.abs(err_c) < 4 * fit.stderr.com) and np.all(np.abs(err_c) < 0.01)
    assert 0 < fit.stderr.mass < 0.02
    np.testing.assert_allclose(fit.friction.model.v_c, 0.05, rtol=0.1)
    np.testing.assert_allclose(fit.friction.model.viscous, FRICTION.viscous, rtol=0.1)
    assert fit.friction.family == ("coulomb",) * 7
    assert "| mass [kg] |" in fit.table()
    # a known friction compensated, not fit (its offsets fit beside the payload)
    known = logs.identify_payload(log, arm, friction=FRICTION._replace(offset=np.zeros(7)))
    assert abs(known.payload.mass - MASS) < 4 * known.stderr.mass
    np.testing.assert_allclose(known.friction.model.offset, FRICTION.offset, atol=0.02)
    np.testing.assert_array_equal(known.friction.model.viscous, FRICTION.viscous)


def test_compensating_the_payload_is_observing_with_it(arm):
    """FO on the compensated log of the robot without the payload = FO on the robot with it
    (the momentum's differences telescope in the observer's integral)."""
    import jax

    plant = _plant(arm)
    log = _exact_log(arm, plant, friction=FRICTION._replace(coulomb=np.zeros(7)))
    payload = logs.Payload(MASS, COM, INERTIA, "link7")
    gains = mo.FirstOrderGains(K=np.full(7, 40.0))
    with jax.enable_x64(True):
        a = mo.observe(
            gains, logs.observer_inputs(logs.compensate(log, payload=payload, robot=arm), arm), 1e-3
        )
        b = mo.observe(gains, logs.observer_inputs(log, logs.with_payload(arm, payload)), 1e-3)
        c = mo.observe(gains, logs.observer_inputs(log, plant), 1e-3)  # fmt: skip
    np.testing.assert_allclose(np.asarray(a.tau_ext), np.asarray(b.tau_ext), atol=1e-9)
    np.testing.assert_allclose(np.asarray(b.tau_ext), np.asarray(c.tau_ext), atol=1e-9)
    with pytest.raises(ValueError, match="payload= needs robot="):
        logs.compensate(log, payload=payload)


def test_too_little_motion_or_a_wrong_body_is_one_line(arm):
    log = _exact_log(arm, _plant(arm), noise=1e-4, still=True)
    with pytest.raises(logs.LogError, match="too little motion to identify a payload") as err:
        logs.identify_payload(log, arm)
    assert "\n" not in str(err.value) and "mask=" in str(err.value)
    with pytest.raises(ValueError, match="no body 'tool'"):
        logs.identify_payload(log, arm, body="tool")
    with pytest.raises(ValueError, match="v_c must be"):
        logs.identify_payload(log, arm, v_c="fit")
