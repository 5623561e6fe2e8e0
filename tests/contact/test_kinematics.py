"""The candidates' point Jacobians by the static ancestor mask (``contact._kinematics``)
against MuJoCo C's ``mj_jac``, on arm7 and on a chain with a slide joint; the adjugate solve
against numpy's."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.contact._kinematics import chain, kinematics, point_jacobians, solve_sym3
from tests.contact.test_localize import THREE


@pytest.mark.parametrize("which", [pytest.param("arm7", marks=pytest.mark.slow), "three"])
def test_point_jacobians_equal_mj_jac(which, tmp_path):
    if which == "arm7":
        robot = mo.load_robot("arm7")
    else:
        (tmp_path / "three.xml").write_text(THREE)
        robot = mo.load_robot(str(tmp_path / "three.xml"))
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    rng = np.random.default_rng(3)
    q = rng.uniform(-1, 1, robot.nv)
    body = rng.integers(1, m.nbody, 40)
    x = rng.normal(0, 0.5, (40, 3))
    ch = chain(robot)
    fn = jax.jit(lambda q_, b_, x_: point_jacobians(ch, kinematics(robot.model, q_), b_, x_))
    got = np.asarray(fn(jnp.asarray(q), jnp.asarray(body), jnp.asarray(x)))
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    for c in range(40):
        jacp = np.zeros((3, robot.nv))
        mujoco.mj_jac(m, d, jacp, None, x[c], int(body[c]))
        np.testing.assert_allclose(got[c], jacp.T, atol=2e-6 * (1 + np.abs(jacp).max()))


def test_ball_joints_are_refused(tmp_path):
    xml = THREE.replace('type="hinge" axis="0 1 0"', 'type="ball"')
    (tmp_path / "ball.xml").write_text(xml)
    with pytest.raises(ValueError, match="hinge and slide joints only"):
        chain(mo.load_robot(str(tmp_path / "ball.xml")))


def test_solve_sym3_equals_numpy():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 3, 3))
    A = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(3)
    b = rng.normal(size=(50, 3))
    got = np.asarray(jax.jit(solve_sym3)(jnp.asarray(A), jnp.asarray(b)))
    np.testing.assert_allclose(got, np.linalg.solve(A, b[..., None])[..., 0], rtol=2e-3, atol=1e-4)
