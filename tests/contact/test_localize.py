"""Which link, and where (``momobs_jax.contact``): candidate points on the links' surfaces
(against the geometry's closed forms), and the localisation of a contact from the torques it
causes, computed here with MuJoCo C's own Jacobian (``mj_jac``), off the candidate grid and
with noise: isolation, the point's and the force's errors per link."""

import mujoco
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.contact.candidates import contact_candidates
from momobs_jax.contact.localize import localize

THREE = """<mujoco><option gravity="0 0 0"/>
  <default><geom contype="1" conaffinity="0"/></default><worldbody>
  <body name="a"><joint name="j1" type="hinge" axis="0 0 1"/>
    <geom type="box" size="0.05 0.1 0.2" pos="0.1 0 0"/>
    <body name="b" pos="0.3 0 0"><joint name="j2" type="hinge" axis="0 1 0"/>
      <geom type="sphere" size="0.07"/>
      <body name="c" pos="0.2 0 0"><joint name="j3" type="slide" axis="1 0 0"/>
        <geom type="cylinder" size="0.04 0.1" quat="0.7071068 0 0.7071068 0"/></body>
    </body></body></worldbody></mujoco>"""


def test_candidates_lie_on_the_surfaces_with_outward_normals(tmp_path):
    arm = mo.load_robot("arm7")
    c = contact_candidates(arm, 0.01)
    m = arm.mj_model
    assert set(np.unique(c.body)) == set(range(2, 9))  # every moving link
    np.testing.assert_allclose(np.linalg.norm(c.normal, axis=1), 1.0, atol=1e-12)
    for b in np.unique(c.body):
        g = [i for i in range(m.ngeom) if m.geom_bodyid[i] == b][0]  # one capsule each
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.geom_quat[g])
        local = (c.point[c.body == b] - m.geom_pos[g]) @ R.reshape(3, 3)  # geom frame
        rad, h = m.geom_size[g][:2]
        axis = np.clip(local[:, 2], -h, h)
        dist = np.linalg.norm(local - np.stack([0 * axis, 0 * axis, axis], 1), axis=1)
        np.testing.assert_allclose(dist, rad, atol=1e-12)  # on the capsule
        radial = local - np.stack([0 * axis, 0 * axis, axis], 1)
        nrm = c.normal[c.body == b] @ R.reshape(3, 3)
        np.testing.assert_allclose(nrm, radial / rad, atol=1e-9)  # the outward normal
    assert len(contact_candidates(arm, 0.02).body) < len(c.body) / 3  # the spacing
    path = tmp_path / "three.xml"
    path.write_text(THREE)
    robot = mo.load_robot(str(path))
    c = contact_candidates(robot, 0.01)
    box, sphere, cyl = (c.body == robot.body_id(n) for n in "abc")
    p = c.point[box] - [0.1, 0, 0]
    np.testing.assert_allclose(np.max(np.abs(p) / [0.05, 0.1, 0.2], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(c.point[sphere], axis=1), 0.07, atol=1e-12)
    # the cylinder along the body's x: radius 0.04 about x, or on a cap at |x| = 0.1
    x, rr = c.point[cyl][:, 0], np.linalg.norm(c.point[cyl][:, 1:], axis=1)
    assert np.all(np.isclose(rr, 0.04, atol=1e-9) | np.isclose(np.abs(x), 0.1, atol=1e-9))
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="spacing must be a number of metres > 0"):
            contact_candidates(robot, bad)


def _contacts(arm, bodies, T, noise, rng, on_grid=None):
    """T random pushes (10-30 N, inside a 0.3 friction cone) at random points of the given
    bodies' capsules, and the joint torques they cause by MuJoCo C's mj_jac, plus noise."""
    m, d = arm.mj_model, mujoco.MjData(arm.mj_model)
    qs, taus, truth = [], [], []
    for _ in range(T):
        q = m.key_qpos[0] + rng.normal(0, 0.4, arm.nv)
        b = int(rng.choice(bodies))
        if on_grid is not None:
            i = rng.choice(np.nonzero(on_grid.body == b)[0])
            pl, nl = on_grid.point[i], on_grid.normal[i]
        else:
            g = [i for i in range(m.ngeom) if m.geom_bodyid[i] == b][0]
            rad, h = m.geom_size[g][:2]
            a, z = rng.uniform(0, 2 * np.pi), rng.uniform(-h, h)  # on the cylinder part
            nl0 = np.array([np.cos(a), np.sin(a), 0.0])
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, m.geom_quat[g])
            pl = R.reshape(3, 3) @ (rad * nl0 + [0, 0, z]) + m.geom_pos[g]
            nl = R.reshape(3, 3) @ nl0
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        R = d.xmat[b].reshape(3, 3)
        x, nu = d.xpos[b] + R @ pl, R @ nl
        t = rng.normal(size=3)
        t -= t.dot(nu) * nu
        f = rng.uniform(10, 30) * (-nu + 0.3 * rng.uniform() * t / np.linalg.norm(t))
        jacp = np.zeros((3, arm.nv))
        mujoco.mj_jac(m, d, jacp, None, x, b)
        qs.append(q)
        taus.append(jacp.T @ f + rng.normal(0, noise, arm.nv) if noise else jacp.T @ f)
        truth.append((b, x, f))
    tb, tx, tf = (np.array([t[i] for t in truth]) for i in range(3))
    return np.array(qs), np.array(taus), tb, tx, tf


def test_a_contact_at_a_candidate_is_found_exactly():
    arm = mo.load_robot("arm7")
    cand = contact_candidates(arm, 0.02)
    q, tau, tb, tx, tf = _contacts(arm, [5, 6, 7, 8], 16, 0.0, np.random.default_rng(0), cand)
    loc = localize(arm, q, tau, candidates=cand)
    assert np.array_equal(loc.body, tb)
    np.testing.assert_allclose(loc.point, tx, atol=1e-5)  # float32 kinematics
    np.testing.assert_allclose(loc.force, tf, rtol=0, atol=1e-3 * np.abs(tf).max())
    assert loc.link[0] == f"link{tb[0] - 1}" and loc.links == tuple(f"link{i}" for i in range(1, 8))
    one = localize(arm, q[0], tau[0], candidates=cand)  # one sample: no leading axis
    assert one.point.shape == (3,) and one.body == tb[0]


@pytest.mark.slow
def test_off_grid_noisy_contacts_on_distal_links():
    """Pushes of 10-30 N off the 1 cm grid, torque noise 0.02 N·m: on links 5-7 (6 and 7
    joints in their chains) the link is found in >= 85 % of the samples, the point within
    1 cm (median) and the force within 5 % (median). Measured: isolation 0.89-0.97, median
    4-5 mm, force 1-2 %; on link 3 (3 joints: fewer equations than a point and a force need)
    isolation falls to about 0.6 (docs/observers.md, "Which link, and where")."""
    arm = mo.load_robot("arm7")
    q, tau, tb, tx, tf = _contacts(arm, [6, 7, 8], 60, 0.02, np.random.default_rng(1))
    loc = localize(arm, q, tau, spacing=0.01)
    err = np.linalg.norm(loc.point - tx, axis=1)
    ferr = np.linalg.norm(loc.force - tf, axis=1) / np.linalg.norm(tf, axis=1)
    assert np.mean(loc.body == tb) >= 0.85, np.mean(loc.body == tb)
    assert np.median(err) <= 0.01 and np.median(ferr) <= 0.05, (np.median(err), np.median(ferr))
    assert np.all(np.isfinite(loc.residual)) and np.all(
        loc.link_residual.min(axis=1) == loc.residual
    )


def test_bad_input_is_refused():
    arm = mo.load_robot("arm7")
    q = np.zeros(7)
    for args, match in [((q, np.zeros(6)), r"q and tau_ext must both be \(7,\)"),
                        ((q, q + np.nan), "tau_ext holds NaN"),
                        ((np.zeros((2, 3, 7)), np.zeros((2, 3, 7))), "must both be")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            localize(arm, *args)
    with pytest.raises(ValueError, match="friction must be a number >= 0"):
        localize(arm, q, q, friction=-1.0)
    with pytest.raises(ValueError, match="damping must be a number > 0"):
        localize(arm, q, q, damping=0.0)
