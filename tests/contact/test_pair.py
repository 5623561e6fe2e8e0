"""Two contacts by the greedy pair search (``contact.pair``): the forces it reports explain
the torques as MuJoCo C's ``mj_jac`` at its points says, on two different links, never worse
than one contact; and a lone contact stays lone."""

import mujoco
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.contact.pair import localize_pair


@pytest.mark.slow
def test_the_pair_explains_the_torques_by_mj_jac():
    arm = mo.load_robot("arm7")
    m, d = arm.mj_model, mujoco.MjData(arm.mj_model)
    cand = mo.contact_candidates(arm, 0.03)
    rng = np.random.default_rng(0)
    S = 8
    q = m.key_qpos[0] + rng.normal(0, 0.4, (S, 7))
    tau = rng.normal(0, 2.0, (S, 7))
    tau[-1] = 0.0
    jacp = np.zeros((3, 7))
    # the last sample: one push on link7 at a candidate, exactly
    i = np.nonzero(cand.body == arm.body_id("link7"))[0][5]
    d.qpos[:] = q[-1]
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    R = d.xmat[cand.body[i]].reshape(3, 3)
    x = d.xpos[cand.body[i]] + R @ cand.point[i]
    mujoco.mj_jac(m, d, jacp, None, x, int(cand.body[i]))
    tau[-1] = jacp.T @ (-15.0 * R @ cand.normal[i])
    out = localize_pair(arm, q, tau, candidates=cand)
    assert np.all(out.residual <= out.single_residual + 1e-6)
    for k in range(S):
        d.qpos[:] = q[k]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        total = np.zeros(7)
        for j in range(2):
            if out.body[k, j] < 0:
                continue
            mujoco.mj_jac(m, d, jacp, None, out.point[k, j], int(out.body[k, j]))
            total += jacp.T @ out.force[k, j]
        np.testing.assert_allclose(np.linalg.norm(total - tau[k]), out.residual[k],
                                   rtol=1e-3, atol=1e-4)  # fmt: skip
        if out.body[k, 1] >= 0:
            assert out.body[k, 0] != out.body[k, 1]
    assert out.body[-1, 1] == -1 and out.link[-1, 1] == "" and out.body[-1, 0] == cand.body[i]
    np.testing.assert_allclose(out.point[-1, 0], x, atol=1e-5)
    assert np.mean(out.body[:-1, 1] >= 0) > 0.5  # random torques: two contacts fit better
    with pytest.raises(ValueError, match=r"gain must be a number in \[0, 1\)"):
        localize_pair(arm, q, tau, candidates=cand, gain=1.0)
