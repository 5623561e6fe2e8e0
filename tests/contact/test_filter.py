"""The contact particle filter (``contact.filter``): its pieces against brute force (nearest
neighbours, systematic resampling's counts), and on a held push at a link whose chain has 4
joints (fewer than a point and a force need per sample), torques by MuJoCo C's ``mj_jac``
along a motion: the force's memory finds the point where single samples cannot."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.contact.filter import FilterParams, _systematic, neighbours, track


def test_neighbours_are_the_nearest_on_the_same_link():
    arm = mo.load_robot("arm7")
    c = mo.contact_candidates(arm, 0.03)
    nb = neighbours(c, 5)
    assert np.array_equal(nb[:, 0], np.arange(len(c.body)))  # itself first
    assert np.all(c.body[nb] == c.body[:, None])
    for i in range(0, len(c.body), 7):
        same = np.nonzero(c.body == c.body[i])[0]
        d = np.sort(np.linalg.norm(c.point[same] - c.point[i], axis=1))[:5]
        np.testing.assert_allclose(np.linalg.norm(c.point[nb[i]] - c.point[i], axis=1), d)


def test_systematic_resampling_keeps_each_particle_floor_or_ceil_of_p_w():
    w = np.random.default_rng(0).dirichlet(np.full(50, 0.3))
    fn = jax.jit(_systematic)
    for s in range(5):
        pick = np.asarray(fn(jax.random.PRNGKey(s), jnp.log(jnp.asarray(w))))
        counts = np.bincount(pick, minlength=50)
        assert counts.sum() == 50
        assert np.all((counts >= np.floor(50 * w) - 1e-9) & (counts <= np.ceil(50 * w) + 1e-9))


def test_bad_parameters_are_refused():
    arm = mo.load_robot("arm7")
    q = np.zeros((4, 7))
    for params, match in [(FilterParams(sigma=0.0), "params.sigma must be > 0"),
                          (FilterParams(memory=-1.0), "params.memory must be >= 0"),
                          (FilterParams(move=2.0), r"params.move must be a probability"),
                          (FilterParams(friction=-1.0), "friction must be")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            track(arm, q, q, params)
    with pytest.raises(ValueError, match="particles must be a whole number"):
        track(arm, q, q, particles=0)
    with pytest.raises(ValueError, match=r"q and tau_ext must both be \(T, 7\)"):
        track(arm, q[0], q[0])
    with pytest.raises(ValueError, match=r"filter= takes one trajectory"):
        mo.localize(arm, q[0], q[0], filter=FilterParams())


@pytest.mark.slow
def test_memory_localises_held_pushes_on_a_four_joint_link():
    """link4 (4 joints): 4 pushes of 10-30 N held 0.12 s while every joint moves 0.3 rad,
    exact torques (MuJoCo C's mj_jac) plus 0.01 N·m noise, on the second half of the
    window, 1 cm candidates, rare jumps. Measured: median point error 5.7 mm with the
    force's memory, 8.3 mm without (each sample alone); force 3.7 % against 10.8 %."""
    from momobs_jax.contact.scenarios import random_contacts

    arm = mo.load_robot("arm7")
    m, d = arm.mj_model, mujoco.MjData(arm.mj_model)
    cand = mo.contact_candidates(arm, 0.01, bodies=["link3", "link4", "link5"])
    B, T = 4, 120
    c = jax.tree.map(np.asarray, random_contacts(arm, jax.random.PRNGKey(3), B,
                                                 bodies=["link4"]))  # fmt: skip
    rng = np.random.default_rng(4)
    s = np.linspace(0, 1, T)[None, :, None]
    q = m.key_qpos[0] + 0.3 * s * rng.choice([-1.0, 1.0], (B, 1, 7))  # every joint moves
    tau, x, F = np.zeros((B, T, 7)), np.zeros((B, T, 3)), np.zeros((B, T, 3))
    jacp = np.zeros((3, 7))
    for i in range(B):
        b = int(c.body[i])
        for k in range(T):
            d.qpos[:] = q[i, k]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            Rb = d.xmat[b].reshape(3, 3)
            x[i, k], F[i, k] = d.xpos[b] + Rb @ c.point[i], Rb @ c.force[i]
            mujoco.mj_jac(m, d, jacp, None, x[i, k], b)
            tau[i, k] = jacp.T @ F[i, k] + rng.normal(0, 0.01, 7)
    late = slice(T // 2, T)
    err, ferr = {}, {}
    for mem in (0.0, 200.0):
        tr = track(arm, q, tau, FilterParams(sigma=0.05, memory=mem, jump=0.01), candidates=cand,
                   particles=64, key=jax.random.PRNGKey(1))  # fmt: skip
        err[mem] = np.median(np.linalg.norm(tr.point[:, late] - x[:, late], axis=2))
        ferr[mem] = np.median(np.linalg.norm(tr.force[:, late] - F[:, late], axis=2)
                              / np.linalg.norm(F[:, late], axis=2))  # fmt: skip
        assert np.all(tr.body[:, late] == c.body[:, None])
    assert err[200.0] < 0.007 and ferr[200.0] < 0.045, (err, ferr)
    assert err[0.0] > 1.2 * err[200.0] and ferr[0.0] > 1.5 * ferr[200.0], (err, ferr)
