"""The wrench in a chosen frame (``contact.frames``): a force at the end-effector site,
its torques by MuJoCo C's Jacobian, comes back as that force in the site's axes (MuJoCo C's
``site_xmat``), and the refusals."""

import mujoco
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.contact.frames import wrench_in_frame


@pytest.mark.slow
def test_a_force_at_the_site_comes_back_in_the_sites_axes():
    arm = mo.load_robot("arm7")
    m, d = arm.mj_model, mujoco.MjData(arm.mj_model)
    rng = np.random.default_rng(0)
    T = 6
    q = m.key_qpos[0] + rng.normal(0, 0.3, (T, 7))
    local = rng.normal(0, 10, (T, 3))  # the force in the site's axes (N)
    tau, R_site, R_body = np.zeros((T, 7)), np.zeros((T, 3, 3)), np.zeros((T, 3, 3))
    s, b = arm.site_id("ee"), arm.body_id("link4")
    for k in range(T):
        d.qpos[:] = q[k]
        mujoco.mj_forward(m, d)
        R_site[k], R_body[k] = d.site_xmat[s].reshape(3, 3), d.xmat[b].reshape(3, 3)
        jacp = np.zeros((3, 7))
        mujoco.mj_jacSite(m, d, jacp, None, s)
        tau[k] = jacp.T @ (R_site[k] @ local[k])
    w = np.asarray(wrench_in_frame(arm, q, tau, site="ee", frame="site", damping=1e-6))
    np.testing.assert_allclose(w[:, :3], local, atol=2e-3 * np.abs(local).max())
    np.testing.assert_allclose(w[:, 3:], 0.0, atol=2e-3 * np.abs(local).max())
    world = np.einsum("tij,tj->ti", R_site, local)  # the force in the world, by MuJoCo C
    other = np.asarray(wrench_in_frame(arm, q, tau, site="ee", frame="body:link4",
                                       damping=1e-6))  # fmt: skip
    np.testing.assert_allclose(other[:, :3], np.einsum("tji,tj->ti", R_body, world),
                               atol=2e-3 * np.abs(local).max())  # fmt: skip


def test_bad_frames_are_refused():
    arm = mo.load_robot("arm7")
    q = np.zeros((2, 7))
    for kw, match in [({"frame": "tool"}, "frame must be 'world'"),
                      ({"frame": "world:x"}, "frame must be"),
                      ({"frame": "site"}, "frame='site' needs site=")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            wrench_in_frame(arm, q, q, **({"body": "link7"} | kw))
    with pytest.raises(ValueError, match="exactly one of body= or site="):
        wrench_in_frame(arm, q, q)
    with pytest.raises(ValueError, match="no site 'nope'"):
        wrench_in_frame(arm, q, q, body="link7", frame="site:nope")
