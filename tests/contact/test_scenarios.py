"""Random contacts (``contact.scenarios``) and their ground truth along a motion
(``contact.truth``): forces inside the cone, points on arm7's capsules (closed form), the
joint torques against MuJoCo C's ``mj_jac``, and closed-loop runs whose recorded external
torque is the contact's."""

import jax
import mujoco
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.contact.scenarios import ARM7_PUSHED, random_contacts
from momobs_jax.contact.truth import contact_truth, simulate_contacts
from momobs_jax.sim.native import simulate_batch


def test_random_contacts_are_pushes_on_the_surfaces():
    arm = mo.load_robot("arm7")
    c = jax.tree.map(np.asarray, random_contacts(arm, jax.random.PRNGKey(0), 400,
                                                 bodies=ARM7_PUSHED, friction=0.3))  # fmt: skip
    m = arm.mj_model
    assert set(np.unique(c.body)) == {arm.body_id(b) for b in ARM7_PUSHED}
    mag = np.linalg.norm(c.force, axis=1)
    assert mag.min() >= 10 and mag.max() <= 30 and mag.max() > 25 and mag.min() < 15
    cos = -np.sum(c.force * c.normal, axis=1) / mag  # the angle to the inward normal
    assert np.all(cos >= np.cos(np.arctan(0.3)) - 1e-6) and cos.min() < np.cos(0.25)
    assert np.all((c.duration >= 0.2) & (c.duration <= 0.4))
    for b in np.unique(c.body):  # on the link's capsule, the normal outward (closed form)
        g = [i for i in range(m.ngeom) if m.geom_bodyid[i] == b][0]
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.geom_quat[g])
        local = (c.point[c.body == b] - m.geom_pos[g]) @ R.reshape(3, 3)
        rad, h = m.geom_size[g][:2]
        axis = np.stack([0 * local[:, 0], 0 * local[:, 0], np.clip(local[:, 2], -h, h)], 1)
        np.testing.assert_allclose(np.linalg.norm(local - axis, axis=1), rad, atol=1e-6)
        nrm = c.normal[c.body == b] @ R.reshape(3, 3)
        np.testing.assert_allclose(nrm, (local - axis) / rad, atol=1e-5)
    for kw, match in [({"magnitude": (30, 10)}, "magnitude must be"),
                      ({"friction": -0.1}, "friction must be"),
                      ({"bodies": ["nope"]}, "nope")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            random_contacts(arm, jax.random.PRNGKey(0), 4, **kw)
    with pytest.raises(ValueError, match="n must be a whole number"):
        random_contacts(arm, jax.random.PRNGKey(0), 0)


@pytest.mark.slow
def test_runs_under_contacts_record_the_contacts_torque_which_is_mj_jac_times_the_force():
    """The plant's own ground truth (tau_ext, from what the run applied) equals J^T F at
    its states once the runs reach their fixed point (module docstring of truth.py), and
    J^T F, the point and the force are MuJoCo C's (mj_jac, mj_kinematics) at those states."""
    arm = mo.load_robot("arm7")
    m, d = arm.mj_model, mujoco.MjData(arm.mj_model)
    c = random_contacts(arm, jax.random.PRNGKey(2), 3, bodies=ARM7_PUSHED, onset=(0.02, 0.03),
                        duration=(0.2, 0.2))  # fmt: skip
    T = 300
    ref = mo.sinusoid_reference(arm.mj_model.key_qpos[0], 0.2, 0.5, T, arm.dt)
    runs = simulate_contacts(arm, c, ref, jax.random.PRNGKey(0), noise=mo.PAPER_NOISE, iterations=2)
    assert runs.mismatch.max() < 1e-3, runs.mismatch
    np.testing.assert_allclose(runs.trajectory.tau_ext, np.asarray(runs.truth.tau), atol=1e-3)
    assert np.abs(runs.trajectory.tau_ext).max() > 1.0  # the contact is there
    t = np.arange(T) * arm.dt
    tr = jax.tree.map(np.asarray, contact_truth(arm, c, runs.trajectory.q, t))  # (compiled)
    c = jax.tree.map(np.asarray, c)
    q = runs.trajectory.q
    for i in range(3):
        on = (t >= c.onset[i]) & (t < c.onset[i] + c.duration[i])
        assert np.array_equal(tr.active[i], on) and on.any() and not on.all()
        for k in (0, 100, 299):
            d.qpos[:] = q[i, k]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            R = d.xmat[c.body[i]].reshape(3, 3)
            x, F = d.xpos[c.body[i]] + R @ c.point[i], on[k] * (R @ c.force[i])
            jacp = np.zeros((3, 7))
            mujoco.mj_jac(m, d, jacp, None, x, int(c.body[i]))
            np.testing.assert_allclose(tr.point[i, k], x, atol=1e-5)
            np.testing.assert_allclose(tr.force[i, k], F, atol=1e-4)
            np.testing.assert_allclose(tr.tau[i, k], jacp.T @ F, atol=1e-4)
    with pytest.raises(ValueError, match=r"q must be \(N, T, 7\)"):
        contact_truth(arm, c, q[0], t)


@pytest.mark.slow
def test_mujoco_contacts_explain_the_runs_contact_torque():
    """arm7 presses link 7 onto a sphere (a real MuJoCo contact, as in
    tests/sim/test_simulation.py): the contacts re-read from the run (body, world point,
    force) give back its recorded contact torque, sum of J_b(x)^T F by MuJoCo C's mj_jac."""
    from momobs_jax.contact.truth import mujoco_contacts

    arm = mo.load_robot("arm7")
    m0 = arm.mj_model
    d = mujoco.MjData(m0)
    n, q0 = 600, m0.key_qpos[0]
    d.qpos[:] = q0
    mujoco.mj_forward(m0, d)
    ee = d.site_xpos[arm.site_id("ee")].copy()
    plant = mo.with_obstacle(arm, ee + np.array([0.03, 0, -0.09]), 0.04)
    ref = mo.smooth_move_reference(q0, q0 + np.array([0, 0.12, 0, 0, 0, 0, 0]), 0.5, n, arm.dt)
    batch, _ = simulate_batch(plant, ref, mo.no_disturbance(n, 7), jax.random.PRNGKey(0)[None])
    traj = jax.tree.map(lambda a: a[0], batch)  # float64, as the run was
    mc = mujoco_contacts(plant, traj)
    m, d = plant.mj_model, mujoco.MjData(plant.mj_model)
    truth = np.asarray(traj.truth.contact)
    touching = np.nonzero(mc.n_contacts > 0)[0]
    assert touching.size > 100 and np.abs(truth[touching]).max() > 5.0
    assert np.all(mc.n_contacts <= 4) and np.all(np.abs(truth[mc.n_contacts == 0]) < 1e-9)
    jacp = np.zeros((3, 7))
    for k in touching[:: max(1, touching.size // 25)]:
        d.qpos[:] = np.asarray(traj.q)[k]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        total = np.zeros(7)
        for j in range(mc.n_contacts[k]):
            mujoco.mj_jac(m, d, jacp, None, mc.point[k, j], int(mc.body[k, j]))
            total += jacp.T @ mc.force[k, j]
        np.testing.assert_allclose(total, truth[k], atol=1e-8 * max(1.0, np.abs(truth[k]).max()))
    assert set(mc.body[touching, 0]) <= {arm.body_id("link7"), arm.body_id("link6")}
