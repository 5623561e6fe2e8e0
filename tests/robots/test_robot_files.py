"""Bring your own robot: published MJCF models as their authors ship them (servo actuators,
implicitfast, meshes absent), every supported actuator type, model edits that compose, the
ground truth by origin, the controller's stability check and the non-finite-state error.

Models shipped in tests/data/menagerie/ (MuJoCo Menagerie, BSD-3-Clause, LICENSE files beside
them): KUKA iiwa 14 (``<general>`` affine position servos, implicitfast, sphere collisions)
and Universal Robots UR5e (``<position>`` servos, joint damping with Euler's implicit
damping, capsule collisions), both without their visual-only mesh files.
"""

import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import assert_same_run

import momobs_jax as mo
from momobs_jax.robots import edit
from momobs_jax.sim.native import simulate_batch
from momobs_jax.sim.simulate import loop_radius

DATA = Path(__file__).parents[1] / "data" / "menagerie"
IIWA = DATA / "kuka_iiwa_14" / "iiwa14.xml"
UR5E = DATA / "universal_robots_ur5e" / "ur5e.xml"
SET1 = mo.PAPER_GAINS[1]["SOSML"]

ZOO = """
<mujoco model="actuator_zoo">
  <option timestep="0.001" integrator="{integrator}" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <default><geom type="capsule" size="0.03"/></default>
  <worldbody>
    <body name="l1">
      <joint name="j1" axis="0 1 0" damping="0.3" armature="0.01"/>
      <geom fromto="0 0 0 0.3 0 0" mass="1"/>
      <body name="l2" pos="0.3 0 0">
        <joint name="j2" axis="0 1 0" armature="0.01"/>
        <geom fromto="0 0 0 0.25 0 0" mass="0.8"/>
        <body name="l3" pos="0.25 0 0">
          <joint name="j3" axis="0 0 1" armature="0.01" damping="0.1"/>
          <geom fromto="0 0 0 0.2 0 0" mass="0.5"/>
          <body name="l4" pos="0.2 0 0">
            <joint name="j4" type="slide" axis="1 0 0" armature="0.05"/>
            <geom fromto="0 0 0 0.1 0 0" mass="0.3"/>
            <body name="l5" pos="0.1 0 0">
              <joint name="j5" axis="1 0 0" armature="0.01"/>
              <geom fromto="0 0 0 0.05 0 0" mass="0.2"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="motor" joint="j1" gear="2"/>
    <position name="position" joint="j2" kp="400" kv="8"/>
    <velocity name="velocity" joint="j3" kv="3"/>
    <general name="general" joint="j4" gear="1.5" gaintype="fixed" biastype="affine"
             gainprm="200" biasprm="1 -200 -20"/>
    <intvelocity name="intvelocity" joint="j5" kp="20" actrange="-3 3"/>
  </actuator>
  <keyframe><key qpos="0.2 -0.3 0.1 0.02 0.1" ctrl="0 0 0 0 0"/></keyframe>
</mujoco>
"""


@pytest.fixture(scope="module", autouse=True)
def float64():
    with jax.enable_x64(True):
        yield


def load(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the shipped models' visual meshes are absent
        return mo.load_robot(path, **kw)


def zoo(integrator="Euler"):
    spec = mujoco.MjSpec.from_string(ZOO.format(integrator=integrator))
    return mo.Robot.from_spec(spec, name=f"zoo-{integrator}")


def c_forces(robot, traj):
    """MuJoCo's C library along the run: M_k, qfrc_bias_k and qfrc_passive_k at each state."""
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    Ms, bias, passive = [], [], []
    for q, qd in zip(np.asarray(traj.q), np.asarray(traj.qd), strict=True):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        Ms.append(M)
        bias.append(d.qfrc_bias.copy())
        passive.append(d.qfrc_passive.copy())
    return np.array(Ms), np.array(bias), np.array(passive)


def assert_balance(robot, traj, atol=1e-8):
    """The discrete momentum balance, by MuJoCo's C library: M_k (qd_{k+1} - qd_k) / dt equals
    the recorded forces tau + qfrc_passive + tau_ext (+ friction loss kept apart) - bias, the
    equation the observer's momentum balance (eq. 4) discretises."""
    M, bias, passive = c_forces(robot, traj)
    forces = (
        np.asarray(traj.tau) + passive + np.asarray(traj.tau_ext + traj.truth.friction_loss) - bias
    )
    lhs = np.einsum("kij,kj->ki", M[:-1], np.diff(np.asarray(traj.qd), axis=0)) / robot.dt
    scale = max(1.0, np.max(np.abs(forces)))
    np.testing.assert_allclose(lhs, forces[:-1], atol=atol * scale)


# --- loading as shipped ---------------------------------------------------------------------
def test_menagerie_models_load_as_shipped():
    for path, nv, kind in ((IIWA, 7, "general"), (UR5E, 6, "position")):
        with pytest.warns(UserWarning, match="mesh file.*not found.*none of them collided"):
            robot = mo.load_robot(path)
        assert robot.nv == nv and robot.mj_model.nu == nv, kind
        sv = mo.robots.actuators.servos(robot.mj_model)
        assert np.all(sv.kp > 0)  # position servos on every joint
        torque = load(path, actuation="torque")
        assert torque.mj_model.nu == 0 and torque.mj_model.key_ctrl.size == 0
        np.testing.assert_array_equal(torque.mj_model.key_qpos, robot.mj_model.key_qpos)
        np.testing.assert_array_equal(torque.mj_model.body_mass, robot.mj_model.body_mass)
    assert load(IIWA).end_body == "link7" and load(UR5E).end_body == "wrist_3_link"
    with pytest.raises(ValueError, match="actuation must be one of"):
        mo.load_robot(IIWA, actuation="servos")


def test_end_body_stops_before_a_gripper():
    """A hand with two fingers (slide joints) below link 2: the wrench's default body is the
    hand, not the last body (a finger)."""
    spec = mujoco.MjSpec.from_string(ZOO.format(integrator="Euler"))
    hand = spec.body("l2").add_body(name="hand", pos=[0.25, 0, 0])
    for side in (1, -1):
        f = hand.add_body(name=f"finger{side}", pos=[0, 0.02 * side, 0])
        f.add_joint(name=f"slide{side}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0])
        f.add_geom(size=[0.01, 0, 0], type=mujoco.mjtGeom.mjGEOM_SPHERE, mass=0.05)
    spec.delete(spec.body("l3"))
    for act in list(spec.actuators)[2:]:
        spec.delete(act)
    spec.keys[0].qpos = np.zeros(4)
    spec.keys[0].ctrl = np.zeros(2)
    robot = mo.Robot.from_spec(spec)
    assert robot.mj_model.body(robot.mj_model.nbody - 1).name == "finger-1"  # the old default
    assert robot.end_body == "hand"
    assert mo.point_mass().end_body == "mass" and mo.load_robot("arm7").end_body == "link7"


@pytest.mark.slow
def test_iiwa_as_shipped_sosml_tracks_a_load_and_a_joint_step():
    """The README flow on the iiwa as its authors ship it (servos, implicitfast, 2 ms; its
    self-collisions off): a
    1 kg load on the end body from 0.3 s, a 3 N·m step on joint 4 from 0.6 s, paper noise.
    Ground truth = J^T w + the step (independent: MuJoCo C's Jacobian); the measured torque
    is what the servos apply (MuJoCo C's qfrc_actuator for the recorded state and ctrl);
    the balance closes; SOSML set 1 tracks within 2.5 S1 dt + 4 noise std."""
    shipped = load(IIWA)
    # self-collisions off (the arm holds still; they cost 200 s of MJX compile here): actuators,
    # integrator and timestep stay as shipped
    robot = edit.with_options(shipped, contacts=False)
    assert robot.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    n, dt = 500, robot.dt
    t = np.arange(n) * dt
    q0 = robot.mj_model.key_qpos[0]
    ref = mo.hold_reference(jnp.asarray(q0), n)
    w = np.zeros((n, 6))
    w[t >= 0.3, 2] = -9.81
    tau_j = np.zeros((n, 7))
    tau_j[t >= 0.6, 3] = 3.0
    dist = mo.Disturbance(jnp.asarray(tau_j), jnp.asarray(w))
    traj = mo.simulate(
        robot, ref, dist, jax.random.PRNGKey(0), noise=mo.PAPER_NOISE, simulator="mjx"
    )
    # ground truth against MuJoCo C's Jacobian of link7's centre of mass
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    b = robot.body_id("link7")
    for k in (200, 350, 499):
        d.qpos[:] = np.asarray(traj.q[k])
        mujoco.mj_forward(m, d)
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jacp, None, d.xipos[b], b)
        np.testing.assert_allclose(traj.tau_ext[k], jacp.T @ w[k, :3] + tau_j[k], atol=1e-9)
        # the measured torque is the servos' qfrc_actuator, as MuJoCo C computes it
        d.qvel[:], d.ctrl[:] = np.asarray(traj.qd[k]), np.asarray(traj.ctrl[k])
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(
            traj.tau[k] - traj.tau_implicit[k], d.qfrc_actuator, rtol=1e-9, atol=1e-9
        )
    assert np.abs(np.asarray(traj.tau)).max() < 200.0  # servos hold the arm, no 3 kN·m fight
    assert np.max(np.abs(np.asarray(traj.q - ref.q))) < 0.05  # the servos track the pose
    assert_balance(robot, traj, atol=1e-7)
    est = mo.estimate(robot, SET1, traj.q_mes, traj.qd_mes, traj.tau_mes, dt)
    err = np.abs(np.asarray(est.tau_ext - traj.tau_ext))
    quiet = (t > 0.15) & (t < 0.3)
    noise = np.std(np.asarray(est.tau_ext)[quiet] - np.asarray(traj.tau_ext)[quiet], axis=0)
    bound = 2.5 * 80.0 * dt + 4 * noise
    settled = ((t > 0.45) & (t < 0.6)) | (t > 0.75)
    assert np.all(err[settled] < bound), (err[settled].max(axis=0), bound)
    assert np.abs(np.asarray(traj.tau_ext)[t > 0.75]).max() > 3.0  # a real load was tracked


# --- every supported actuator type, both actuation modes -------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["Euler", "implicitfast"])
def test_every_actuator_type_closes_the_balance(integrator):
    """motor (gear 2), position (kp, kv), velocity, general affine (gear 1.5, b0 != 0),
    intvelocity: the measured torque is the actuators' joint torque and the balance closes
    against MuJoCo C (Euler with implicit damping and implicitfast: their implicit part is
    in tau_implicit)."""
    robot = zoo(integrator)
    n = 300
    q0 = robot.mj_model.key_qpos[0]
    ref = mo.sinusoid_reference(q0, 0.1, 1.5, n, robot.dt)
    w = jnp.zeros((n, 6)).at[100:, 2].set(-3.0)
    traj = mo.simulate(
        robot, ref, mo.Disturbance(jnp.zeros((n, 5)), w), jax.random.PRNGKey(0), simulator="mjx"
    )
    assert np.abs(np.asarray(traj.tau_implicit)).max() > 1e-4  # the correction is exercised
    assert_balance(robot, traj)
    # the MuJoCo C simulator drives every servo type as the MJX scan does, to round-off
    c, _ = simulate_batch(
        robot, ref, mo.Disturbance(jnp.zeros((n, 5)), w), jax.random.PRNGKey(0)[None]
    )
    assert {"ctrl", "tau_implicit", "tau_wrench"} <= set(assert_same_run(c, traj))
    # the measured torque is what the actuators apply (MuJoCo C, same state and ctrl; the
    # intvelocity joint's activation is not recorded, so joints 1-4)
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    for k in (50, 299):
        d.qpos[:], d.qvel[:], d.ctrl[:] = traj.q[k], traj.qd[k], traj.ctrl[k]
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(
            (traj.tau - traj.tau_implicit)[k, :4], d.qfrc_actuator[:4], rtol=1e-9, atol=1e-9
        )
    err = np.abs(np.asarray(traj.q - ref.q))
    assert err[:100].max() < 0.02, err[:100].max(axis=0)  # every servo type tracks its joint
    assert err.max() < 0.15  # and yields (compliantly) under the 3 N load


@pytest.mark.slow  # an MJX rollout of arm7
def test_torque_mode_closes_the_balance():
    robot = edit.with_torque_control(zoo("implicitfast"))
    assert robot.mj_model.nu == 0
    n = 300
    ref = mo.sinusoid_reference(robot.mj_model.key_qpos[0], 0.1, 1.5, n, robot.dt)
    traj = mo.simulate(robot, ref, mo.no_disturbance(n, 5), jax.random.PRNGKey(0), simulator="mjx")
    assert_balance(robot, traj)
    np.testing.assert_allclose(traj.tau_ext, 0.0, atol=1e-12)


def test_unsupported_actuators_are_named():
    spec = mujoco.MjSpec.from_string(ZOO.format(integrator="Euler"))
    spec.add_tendon(name="t").wrap_joint("j1", 1.0)
    spec.add_actuator(name="tendon_motor", target="t", trntype=mujoco.mjtTrn.mjTRN_TENDON)
    spec.keys[0].ctrl = np.zeros(6)
    robot = mo.Robot.from_spec(spec)
    ref = mo.hold_reference(jnp.zeros(5), 3)
    with pytest.raises(ValueError, match="actuator 'tendon_motor' has transmission.*torque"):
        mo.simulate(robot, ref, mo.no_disturbance(3, 5), jax.random.PRNGKey(0), simulator="mjx")
    torque = edit.with_torque_control(robot)  # the way out the message names
    assert torque.mj_model.nu == 0


# --- the controller's stability and non-finite states ----------------------------------------
def semi_implicit_radius(m, k, c, h):
    """Closed form: m x'' = -k x - c x' by MuJoCo's semi-implicit Euler, x+ = x + h v+, has
    the characteristic polynomial z^2 - (2 - h c/m - h^2 k/m) z + (1 - h c/m). Implicit
    damping b solves (m + h b) a = -k x - c x' (c including b): m becomes m + h b."""
    tr, det = 2 - h * c / m - h * h * k / m, 1 - h * c / m
    return np.max(np.abs(np.roots([1.0, -tr, det])))


def damped_mass(damping, eulerdamp):
    spec = edit.spec_of(mo.point_mass(2.0, dt=0.01))
    spec.joints[0].damping = [damping, 0.0, 0.0]
    return edit.with_options(mo.Robot.from_spec(spec), eulerdamp=eulerdamp)


@pytest.mark.parametrize("bw", [5.0, 20.0, 40.0, 80.0])
@pytest.mark.parametrize("damping,eulerdamp", [(0.0, False), (300.0, False), (300.0, True)])
def test_loop_radius_matches_the_closed_form(bw, damping, eulerdamp):
    robot = damped_mass(damping, eulerdamp)
    w, h = 2 * np.pi * bw, 0.01
    ctrl = mo.Controller(kp=jnp.array([2.0 * w * w]), kd=jnp.array([2 * 2.0 * w]))
    m_eff = 2.0 + h * damping * eulerdamp
    expected = semi_implicit_radius(m_eff, 2.0 * w * w, 4.0 * w + damping, h)
    assert loop_radius(robot, ctrl) == pytest.approx(expected, rel=1e-9)
    if damping == 0:
        assert (expected < 1) == (bw < 20.0)  # the grid straddles the edge
    if damping and eulerdamp and bw == 5.0:  # 300 N·s/m at 10 ms: explicit unstable, implicit not
        assert expected < 1 < semi_implicit_radius(2.0, 2.0 * w * w, 4.0 * w + damping, h)


def test_default_controller_picks_a_stable_bandwidth_and_simulate_names_the_blow_up():
    robot = mo.point_mass(1.0, dt=0.01)
    with pytest.warns(UserWarning, match=r"40 Hz joint PD is unstable.*using 10 Hz"):
        safe = mo.default_controller(robot, bandwidth=40.0)
    assert float(safe.kp[0]) == pytest.approx((2 * np.pi * 10.0) ** 2)
    assert loop_radius(robot, safe) < 1
    n = 200
    ref = mo.sinusoid_reference(jnp.zeros(1), jnp.array([0.1]), 1.0, n, robot.dt)
    dist = mo.no_disturbance(n, 1)
    ok = mo.simulate(robot, ref, dist, jax.random.PRNGKey(0), controller=safe, simulator="mjx")
    assert np.all(np.isfinite(np.asarray(ok.q)))
    w = 2 * np.pi * 200.0  # spectral radius 181: overflows within 140 samples
    bad = mo.Controller(kp=jnp.array([w * w]), kd=jnp.array([2 * w]))
    with pytest.raises(ValueError, match=r"not finite from sample \d+ .*unstable at dt = 0.01"):
        mo.simulate(robot, ref, dist, jax.random.PRNGKey(0), controller=bad, simulator="mjx")
    # jit-safe: under jit the check is skipped, the NaNs come back
    run = jax.jit(lambda k: mo.simulate(robot, ref, dist, k, controller=bad, simulator="mjx").q)
    assert not np.all(np.isfinite(np.asarray(run(jax.random.PRNGKey(0)))))


# --- ground truth by origin ----------------------------------------------------------------
@pytest.fixture(scope="module")
def sticky_mass():
    return edit.with_friction_loss(mo.point_mass(1.0), 0.5)  # one robot: one compile


@pytest.mark.slow  # MJX rollouts
@pytest.mark.parametrize("mode", ["apart", "known", "external"])
def test_friction_loss_is_split_from_the_external_torque(mode, sticky_mass):
    """A point mass with 0.5 N of frictionloss (a MuJoCo constraint) swinging under a 2 N
    injected sine: truth.friction_loss saturates at -0.5 sgn(qd) while sliding; tau_ext holds
    it only if asked, "known" moves it into the measured torque; the parts sum to
    qfrc_constraint; the SOSML estimate equals tau_ext + whatever of the friction loss the
    observer was not told."""
    robot = sticky_mass
    n = 1500
    t = np.arange(n) * robot.dt
    ref = mo.sinusoid_reference(jnp.zeros(1), jnp.array([0.05]), 1.0, n, robot.dt)
    tau_j = jnp.asarray(np.sin(2 * np.pi * 2.0 * t)[:, None] * 2.0)
    dist = mo.Disturbance(tau_j, jnp.zeros((n, 6)))
    traj = mo.simulate(robot, ref, dist, jax.random.PRNGKey(0), friction_loss=mode, simulator="mjx")
    c, _ = simulate_batch(robot, ref, dist, jax.random.PRNGKey(0)[None], friction_loss=mode)
    assert "truth.friction_loss" in assert_same_run(c, traj)  # MuJoCo C: the same split
    fl = np.asarray(traj.truth.friction_loss)[:, 0]
    qd = np.asarray(traj.qd)[:, 0]
    sliding = np.abs(qd) > 0.05
    assert sliding.sum() > 500
    np.testing.assert_allclose(fl[sliding], -0.5 * np.sign(qd[sliding]), rtol=0.02)
    assert np.max(np.abs(fl)) <= 0.5 + 1e-9
    parts = traj.truth.contact + traj.truth.limit + traj.truth.friction_loss + traj.truth.equality
    np.testing.assert_allclose(parts, traj.tau_contact, atol=1e-12)
    expected = np.asarray(tau_j) + (fl[:, None] if mode == "external" else 0.0)
    np.testing.assert_allclose(traj.tau_ext, expected, atol=1e-12)
    est = mo.estimate(robot, SET1, traj.q_mes, traj.qd_mes, traj.tau_mes, robot.dt)
    unknown = fl[:, None] if mode == "apart" else 0.0
    err = np.abs(np.asarray(est.tau_ext) - np.asarray(traj.tau_ext) - unknown)[:, 0]
    jumps = np.flatnonzero(np.abs(np.diff(fl)) > 0.05)  # the 1 N steps at each reversal
    settled = t > 0.3
    for k in jumps:
        settled[k : k + 60] = False  # the SOSML's transient after a step
    assert settled.sum() > 600
    assert np.max(err[settled]) < 2.5 * 80.0 * robot.dt, np.max(err[settled])
    if mode == "apart":
        assert np.max(np.abs(np.asarray(est.tau_ext - traj.tau_ext))[t > 0.3]) > 0.4


# --- edits compose -----------------------------------------------------------------------------
def test_edits_compose_whatever_the_robot_came_from():
    base = load(IIWA)
    wrong = mo.perturb_inertia(base, jax.random.PRNGKey(3), 0.2)
    scene = mo.with_obstacle(wrong, [0.5, 0.0, 0.5], 0.05)
    np.testing.assert_allclose(scene.mj_model.body_mass[: base.mj_model.nbody],
                               wrong.mj_model.body_mass)  # fmt: skip
    np.testing.assert_allclose(scene.mj_model.body_inertia, wrong.mj_model.body_inertia)
    assert not np.allclose(wrong.mj_model.body_mass, base.mj_model.body_mass)
    assert scene.mj_model.nu == 7  # the servos stay
    torque = edit.with_torque_control(scene)  # keeps the obstacle and the error
    assert torque.mj_model.nu == 0 and torque.mj_model.geom("obstacle").size[0] == 0.05
    np.testing.assert_allclose(torque.mj_model.body_mass, wrong.mj_model.body_mass)
    opts = edit.with_options(torque, timestep=1e-3, integrator="Euler", eulerdamp=False,
                             contacts=False)  # fmt: skip
    m = opts.mj_model
    assert m.opt.timestep == 1e-3 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    fl = edit.with_friction_loss(opts, np.arange(7) * 0.1)
    np.testing.assert_allclose(fl.mj_model.dof_frictionloss, np.arange(7) * 0.1)
    np.testing.assert_allclose(fl.mj_model.body_mass, wrong.mj_model.body_mass)
    assert fl.mj_model.opt.timestep == 1e-3 and fl.mj_model.ngeom == scene.mj_model.ngeom
    # an MjModel edited by hand (a servo gain), then a spec edit: the hand edit is kept
    hand = base.mj_model.__copy__()
    hand.actuator_gainprm[0, 0] = 1234.0
    edited = mo.with_obstacle(base.with_model(hand), [0.0, 0.5, 0.5])
    assert edited.mj_model.actuator_gainprm[0, 0] == 1234.0
    # a robot from an in-memory model with no spec nor source: MuJoCo's last loaded XML
    raw = mujoco.MjModel.from_xml_string(ZOO.format(integrator="Euler"))
    bare = mo.Robot.from_mj_model(raw, name="bare")
    assert bare.spec is None and not bare.source
    assert mo.with_obstacle(bare, [1.0, 0, 0]).mj_model.ngeom == raw.ngeom + 1
    with pytest.raises(ValueError, match="integrator must be one of"):
        edit.with_options(base, integrator="RK4")
    with pytest.raises(ValueError, match="already has a geom named 'obstacle'"):
        mo.with_obstacle(scene, [0, 0, 1.0])


@pytest.mark.slow
def test_estimate_compiles_once_per_robot_and_gain_type():
    """New gain values, same type and shapes: the cached executable runs again, on either
    dynamics backend (MJX: the observer with eq. 9; MuJoCo C: the observer alone)."""
    from momobs_jax.sim import estimation

    robot = mo.point_mass(1.0)
    q = jnp.zeros((50, 1))
    for dynamics, program in (("mjx", estimation._estimate), ("mujoco", estimation._observe)):
        mo.estimate(robot, SET1, q, q, q, robot.dt, dynamics=dynamics)
        before = program._cache_size()
        for s1 in (60.0, 90.0):
            mo.estimate(robot, SET1._replace(S1=s1), q, q + 1.0, q, robot.dt, dynamics=dynamics)
        assert program._cache_size() == before, dynamics  # no new trace
    with pytest.raises(ValueError, match="dt"):
        mo.estimate(robot, SET1, q, q, q, -1.0)
    with pytest.raises(ValueError, match=r"dynamics must be one of \('auto', 'mjx', 'mujoco'\)"):
        mo.estimate(robot, SET1, q, q, q, robot.dt, dynamics="C")
    with pytest.raises(ValueError, match="dynamics='mujoco' runs eagerly"):
        jax.jit(lambda x: mo.estimate(robot, SET1, x, x, x, robot.dt, dynamics="mujoco"))(q)
    # gradients through estimate with respect to the gains: "auto" takes MJX for them
    push = jnp.where(jnp.arange(50)[:, None] > 10, 1.0, 0.0) * 1e-3
    loss = lambda s1: jnp.sum(mo.estimate(robot, SET1._replace(S1=s1), q, push, q,  # noqa: E731
                                          robot.dt, smoothing=0.05).tau_ext ** 2)  # fmt: skip
    g = jax.grad(loss)(80.0)
    h = 1e-2
    central = float(loss(80.0 + h) - loss(80.0 - h)) / (2 * h)
    assert central != 0 and float(g) == pytest.approx(central, rel=1e-2)


# --- contact geometry for MJX ------------------------------------------------------------------
def capsule_mesh_arm():
    """arm7 with link 7's collision capsule replaced by a mesh of points on its surface."""
    arm = mo.load_robot("arm7")
    m, spec = arm.mj_model, edit.spec_of(arm)
    gid = m.body_geomadr[arm.body_id("link7")]
    radius, half = m.geom_size[gid, :2]
    pts = []
    for cap in (1.0, -1.0):
        for lat in np.linspace(0, np.pi / 2, 5):
            for a in np.linspace(0, 2 * np.pi, 24, endpoint=False):
                r = radius * np.cos(lat)
                pts.append([r * np.cos(a), r * np.sin(a), cap * (half + radius * np.sin(lat))])
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.geom_quat[gid])
    pts = np.asarray(pts) @ rot.reshape(3, 3).T + m.geom_pos[gid]
    spec.add_mesh(name="link7_hull", uservert=pts.ravel().tolist())
    g = spec.geoms[gid]
    g.type, g.meshname = mujoco.mjtGeom.mjGEOM_MESH, "link7_hull"
    g.pos, g.quat, g.fromto = [0, 0, 0], [1, 0, 0, 0], [np.nan] * 6
    return arm, mo.Robot.from_spec(spec), gid


def test_contact_geometry_options():
    """Fitted primitives recover the capsule the mesh was sampled from (aabb fit, to 1e-6;
    the inertia fit is smaller); hulls keep maxhullvert vertices; 'none' keeps only the named
    bodies colliding. Dynamics (masses, inertias) are untouched."""
    arm, meshy, gid = capsule_mesh_arm()
    assert meshy.mj_model.geom_type[gid] == mujoco.mjtGeom.mjGEOM_MESH
    prim = edit.with_contact_geometry(meshy, "primitives")
    m, a = prim.mj_model, arm.mj_model
    assert m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_CAPSULE
    np.testing.assert_allclose(m.geom_size[gid, :2], a.geom_size[gid, :2], atol=1e-6)
    np.testing.assert_allclose(m.geom_pos[gid], a.geom_pos[gid], atol=1e-6)
    np.testing.assert_allclose(m.body_inertia, a.body_inertia)
    small = edit.with_contact_geometry(meshy, "primitives", fit="inertia").mj_model
    assert small.geom_size[gid, 0] < 0.95 * a.geom_size[gid, 0]
    hull = edit.with_contact_geometry(meshy, "hull", maxhullvert=12).mj_model
    assert hull.mesh_vertnum[hull.geom_dataid[gid]] == 12
    none = edit.with_contact_geometry(meshy, "none", keep=["link7"]).mj_model
    collide = (none.geom_contype | none.geom_conaffinity) != 0
    assert collide[gid] and collide.sum() == 1
    with pytest.raises(ValueError, match="contacts must be one of"):
        edit.with_contact_geometry(meshy, "convex")
    with pytest.raises(ValueError, match="has no body 'hand'"):
        edit.with_contact_geometry(meshy, "none", keep=["hand"])


def test_c_level_output_is_captured():
    """What C code writes to the stdout/stderr file descriptors during a compile (MuJoCo's
    mesh warnings) is collected, not printed; load_robot turns it into one warning."""
    import os

    from momobs_jax.robots.load import _captured_c_output

    with _captured_c_output() as text:
        os.write(1, b"WARNING: mesh 'a' has faces of zero area\n")
        os.write(2, b"WARNING: mesh 'a' has faces of zero area\n")
    assert "".join(text).count("zero area") == 2
