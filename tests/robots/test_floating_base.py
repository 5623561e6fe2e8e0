"""Floating-base dynamics (free and ball joints) through MJX, against Pinocchio's free-flyer
model and MuJoCo's C library, in float64 (docs/dynamics.md, "Floating bases").

Models: a small chain written here (a free base, a ball joint placed off its body's origin,
an unaligned hinge, an unaligned slide; armature on all three; gravity off the vertical), and
two MuJoCo Menagerie models as shipped (BSD-3-Clause, LICENSE files beside them, visual-only
meshes absent): the Unitree Go2 quadruped and the Unitree H1 humanoid.

**The conversion to Pinocchio.** Both order the joints depth first (asserted by name), but:

- positions: MuJoCo's quaternions are ``w, x, y, z``, Pinocchio's ``x, y, z, w``; a free
  joint's position is the base origin's in the world in both;
- velocities: MuJoCo's free-joint ``qvel`` is the base origin's linear velocity *in the world
  frame*, then the angular velocity in the base frame; Pinocchio's free-flyer velocity is the
  base's spatial velocity in the base frame, linear and angular. A ball joint's is the child's
  angular velocity in its own frame in both. So ``v_mj = T v_pin`` with
  ``T = blockdiag(R, I, I...)``, ``R`` the base's rotation (base to world);
- power is the same in both, so generalised forces and momenta map by ``T^-T =
  blockdiag(R, I...)``: ``M_mj = T^-T M_pin T^-1``, ``g_mj = T^-T g_pin``, ``p_mj = T^-T p_pin``;
- ``beta`` is the rest of the momentum's rate, ``p' = f + beta``. Differentiating
  ``p_mj = T^-T p_pin`` gives ``p_mj' = T^-T (f_pin + beta_pin) + (T^-T)' p_pin``, so
  ``beta_mj = T^-T beta_pin + [R (w x p_pin,lin); 0]`` with ``R' = R [w]x`` (``w`` the base's
  body-frame angular velocity): ``T`` moves with the base, and its rate adds that term.
  ``beta_pin = C_pin^T v_pin - g_pin`` with Pinocchio's ``computeCoriolisMatrix``.
"""

import warnings
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest
from mujoco.mjx._src import collision_driver as cd  # MJX's own contact pair enumeration

import momobs_jax as mo
from momobs_jax._mjx import mjx  # noqa: F401 (imports MJX quietly, before its private module)
from momobs_jax.robots import edit
from momobs_jax.robots.actuators import servos

pin = pytest.importorskip("pinocchio")  # a test dependency (PyPI `pin`), installed by make test

DATA = Path(__file__).parents[1] / "data" / "menagerie"
GO2 = DATA / "unitree_go2" / "go2.xml"
H1 = DATA / "unitree_h1" / "h1.xml"
RTOL = 1e-12

CHAIN = """
<mujoco model="floating_chain">
  <option gravity="0.4 -0.3 -9.81"/>
  <worldbody>
    <body name="base" pos="0 0 1">
      <freejoint name="root"/>
      <inertial pos="0.05 -0.02 0.01" quat="0.9 0.1 -0.2 0.3" mass="3"
        diaginertia="0.05 0.04 0.03"/>
      <body name="upper" pos="0.2 0.1 -0.05" quat="0.95 0.1 0.25 0">
        <joint name="shoulder" type="ball" pos="0 0 0.03" armature="0.01" damping="0.2"/>
        <inertial pos="0.01 0.02 -0.15" quat="0.8 -0.1 0.3 0.2" mass="1.2"
          diaginertia="0.02 0.018 0.004"/>
        <body name="lower" pos="0.02 0 -0.3">
          <joint name="elbow" type="hinge" axis="0.3 1 0.2" pos="0.01 -0.02 0" armature="0.02"/>
          <inertial pos="0 0.01 -0.12" mass="0.7" diaginertia="0.01 0.009 0.002"/>
          <body name="tip" pos="0.05 0 -0.25">
            <joint name="slider" type="slide" axis="1 0 0.5" armature="0.05"/>
            <inertial pos="0.02 0 0" mass="0.3" diaginertia="0.001 0.001 0.001"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
_CACHE: dict = {}


@pytest.fixture(scope="module", autouse=True)
def float64():
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def chain_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("floating") / "chain.xml"
    path.write_text(CHAIN)
    return path


def load(path):
    """One robot per file for this module (so that its programs compile once)."""
    key = str(path)
    if key not in _CACHE:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Menagerie's missing meshes, MJX's collisions
            _CACHE[key] = mo.load_robot(path)
    return _CACHE[key]


def evaluate(robot, qs, vs):
    """``terms`` at each state (one program per robot: compiling it is most of the time)."""
    key = ("terms", id(robot))
    if key not in _CACHE:
        _CACHE[key] = jax.jit(robot.terms)
    return [jax.tree.map(np.asarray, _CACHE[key](q, v)) for q, v in zip(qs, vs, strict=True)]


def random_states(m, n, seed):
    """Positions within the joint ranges (unit quaternions, a base anywhere) and velocities
    of a few rad/s and m/s, in MuJoCo's convention."""
    rng = np.random.default_rng(seed)
    qs, vs = [], []
    for _ in range(n):
        q = np.zeros(m.nq)
        for j in range(m.njnt):
            a, t = m.jnt_qposadr[j], m.jnt_type[j]
            if t == mujoco.mjtJoint.mjJNT_FREE:
                q[a : a + 3] = rng.normal(size=3)
                quat = rng.normal(size=4)
                q[a + 3 : a + 7] = quat / np.linalg.norm(quat)
            elif t == mujoco.mjtJoint.mjJNT_BALL:
                quat = rng.normal(size=4)
                q[a : a + 4] = quat / np.linalg.norm(quat)
            else:
                lo, hi = m.jnt_range[j] if m.jnt_limited[j] else (-1.5, 1.5)
                q[a] = rng.uniform(lo, hi)
        qs.append(q)
        vs.append(2.0 * rng.normal(size=m.nv))
    return np.stack(qs), np.stack(vs)


def to_pinocchio(m, q, v):
    """``(q_pin, v_pin, Tit)``: Pinocchio's positions and velocities for MuJoCo's ``q``,
    ``v``, and ``T^-T`` (generalised forces and momenta: ``f_mj = Tit f_pin``). See the
    module's docstring."""
    qp, Tit, base = [], np.eye(m.nv), None
    for j in range(m.njnt):
        a, d, t = m.jnt_qposadr[j], m.jnt_dofadr[j], m.jnt_type[j]
        if t == mujoco.mjtJoint.mjJNT_FREE:
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, q[a + 3 : a + 7])
            Tit[d : d + 3, d : d + 3] = R.reshape(3, 3)
            base = d
            qp += [q[a : a + 3], q[a + 4 : a + 7], q[a + 3 : a + 4]]
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            qp += [q[a + 1 : a + 4], q[a : a + 1]]
        else:
            qp.append(q[a : a + 1])
    assert base == 0, "the free joint is the root"
    # v_mj = T v_pin, T = blockdiag(R, I): v_pin = T^-1 v_mj = Tit^T v_mj
    return np.concatenate(qp), Tit.T @ v, Tit


def pinocchio_reference(path, m, q, v):
    """``M, g, p, beta`` of Pinocchio's model of the file, in MuJoCo's convention."""
    key = ("pin", str(path))
    if key not in _CACHE:
        model = pin.buildModelFromMJCF(str(path))  # the free joint becomes a JointModelFreeFlyer
        model.gravity.linear[:] = m.opt.gravity
        mj_names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt)]
        assert list(model.names)[2:] == mj_names[1:] and model.nv == m.nv
        assert model.joints[1].shortname() == "JointModelFreeFlyer"
        _CACHE[key] = (model, model.createData())
    model, data = _CACHE[key]
    qp, vp, Tit = to_pinocchio(m, q, v)
    M = pin.crba(model, data, qp)  # armature included (Pinocchio reads it from the MJCF)
    M = np.triu(M) + np.triu(M, 1).T
    C = pin.computeCoriolisMatrix(model, data, qp, vp)
    g = pin.computeGeneralizedGravity(model, data, qp)
    p = M @ vp
    beta = Tit @ (C.T @ vp - g)
    beta[:3] += Tit[:3, :3] @ np.cross(vp[3:6], p[:3])  # (T^-T)' p_pin: R [w]x p_lin
    return Tit @ M @ Tit.T, Tit @ g, Tit @ p, beta


def c_reference(m, q, v):
    """``M`` (``mj_fullM``), ``qfrc_bias`` and ``g`` from MuJoCo's C library, and ``M' v``
    by central differences of ``mj_fullM`` along ``mj_integratePos`` (h = 1e-6)."""
    d = mujoco.MjData(m)

    def full_m(qq):
        d.qpos[:], d.qvel[:] = qq, v
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        return M

    h = 1e-6
    qp, qm = q.copy(), q.copy()
    mujoco.mj_integratePos(m, qp, v, h)
    mujoco.mj_integratePos(m, qm, v, -h)
    m_dot_v = (full_m(qp) - full_m(qm)) / (2 * h) @ v
    M = full_m(q)
    bias = d.qfrc_bias.copy()
    d.qvel[:] = 0
    mujoco.mj_forward(m, d)
    return M, bias, d.qfrc_bias.copy(), m_dot_v


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def check_against_references(path, n, seed):
    robot = load(path)
    m = robot.mj_model
    qs, vs = random_states(m, n, seed)
    errors: dict[str, float] = {}
    for q, v, t in zip(qs, vs, evaluate(robot, qs, vs), strict=True):
        M, g, p, beta = pinocchio_reference(path, m, q, v)
        Mc, bias_c, g_c, m_dot_v = c_reference(m, q, v)
        ct = t.coriolis_transpose
        bias = t.mass_matrix_dot_qd - ct + t.gravity  # C v + g, as terms formed C^T v from it
        for name, err in (
            ("M", rel(t.M, M)),
            ("g", rel(t.gravity, g)),
            ("p", rel(t.M @ v, p)),
            ("beta", rel(ct - t.gravity, beta)),
            ("C^T v", rel(ct, beta + g)),
            ("M (C)", rel(t.M, Mc)),
            ("bias (C)", rel(bias, bias_c)),
            ("g (C)", rel(t.gravity, g_c)),
        ):
            errors[name] = max(errors.get(name, 0.0), err)
        # M' v against MuJoCo C's own position integration (finite differences: 1e-8)
        assert rel(t.mass_matrix_dot_qd, m_dot_v) < 1e-7
    bad = {name: err for name, err in errors.items() if not err < RTOL}
    assert not bad, f"{path.name}: relative errors above {RTOL:g}: {bad} (all: {errors})"
    return errors


# --- the fast lane: the small chain's inertia, positions and velocities ----------------
def test_chain_mass_matrix_and_momentum(chain_path):
    """M(q) (nv x nv, armature included) and p = M v equal Pinocchio's free-flyer model after
    the conversion of the module's docstring, and M equals mj_fullM, to 1e-12 relative at
    random states (one small program: beta's, the JVP's, is in the slow lane)."""
    robot = load(chain_path)
    m = robot.mj_model
    mass_matrix = jax.jit(robot.mass_matrix)
    for q, v in zip(*random_states(m, 4, seed=0), strict=True):
        M = np.asarray(mass_matrix(q))
        M_pin, _, p_pin, _ = pinocchio_reference(chain_path, m, q, v)
        assert rel(M, M_pin) < RTOL and rel(M @ v, p_pin) < RTOL
        assert rel(M, c_reference(m, q, v)[0]) < RTOL


def test_integrate_difference_and_qpos_rate_are_mujocos(chain_path):
    """Robot.integrate equals MuJoCo C's mj_integratePos (quaternions normalised, angular
    velocity in the body frame, world-frame linear velocity), at w = 0 too; qpos_rate is
    its derivative at dt = 0 (a JVP) and MuJoCo's central difference; Robot.difference is
    mj_differentiatePos and undoes integrate, zero (with finite gradients) between equal
    positions and between a quaternion and its negative."""
    robot = load(chain_path)
    m = robot.mj_model
    qs, vs = random_states(m, 3, seed=1)
    vs[2, 3:9] = 0.0  # the base and the ball joint not turning

    @jax.jit
    def program(q, v, other, flipped):
        step = [robot.integrate(q, v, dt) for dt in (1e-3, 0.3)]
        _, tangent = jax.jvp(lambda t: robot.integrate(q, v, t), (0.0,), (1.0,))
        finite = jax.grad(lambda w: robot.integrate(q, w, 0.1).sum())(v)
        back = robot.difference(q, step[1], 0.3)
        finite_diff = jax.grad(lambda x: robot.difference(q, x).sum())(q)
        diffs = robot.difference(q, other, 0.1), robot.difference(q, flipped, 1.0)
        return step, robot.qpos_rate(q, v), tangent, finite, back, finite_diff, diffs

    for k, (q, v) in enumerate(zip(qs, vs, strict=True)):
        other, flipped = qs[(k + 1) % len(qs)], q.copy()
        flipped[3:7] *= -1  # the same orientation
        step, rate, tangent, finite, back, finite_diff, diffs = program(q, v, other, flipped)
        for dt, ours in zip((1e-3, 0.3), step, strict=True):
            expected = q.copy()
            mujoco.mj_integratePos(m, expected, v, dt)
            np.testing.assert_allclose(ours, expected, rtol=0, atol=1e-14)
        np.testing.assert_allclose(rate, tangent, rtol=0, atol=1e-14)
        qp, qm = q.copy(), q.copy()
        mujoco.mj_integratePos(m, qp, v, 1e-6)
        mujoco.mj_integratePos(m, qm, v, -1e-6)
        np.testing.assert_allclose(rate, (qp - qm) / 2e-6, rtol=0, atol=1e-8)
        assert np.all(np.isfinite(finite)) and np.all(np.isfinite(finite_diff))
        np.testing.assert_allclose(back, v, rtol=0, atol=1e-12)
        expected = np.zeros(m.nv)
        mujoco.mj_differentiatePos(m, expected, 0.1, q, other)
        np.testing.assert_allclose(diffs[0], expected, rtol=0, atol=1e-13)
        np.testing.assert_allclose(diffs[1], 0.0, rtol=0, atol=1e-15)


def test_shapes_and_actuators_on_quaternion_joints(chain_path):
    """q is (T, nq), qd and tau (T, nv); an actuator on a ball joint is refused by name."""
    robot = load(chain_path)
    assert (robot.nq, robot.nv, robot.floating_base) == (13, 11, True)
    q, v = random_states(robot.mj_model, 2, seed=2)
    tau = np.zeros_like(v)
    robot.check_measurements(q, v, tau)
    with pytest.raises(ValueError, match=r"q must be \(T, 13\) .*positions: qpos.*\(2, 11\)"):
        robot.check_measurements(v, v, tau)
    with pytest.raises(ValueError, match=r"tau must be \(T, 11\)"):
        robot.check_measurements(q, v, np.zeros_like(q))
    spec = mujoco.MjSpec.from_string(CHAIN)
    spec.add_actuator(name="cuff", target="shoulder", trntype=mujoco.mjtTrn.mjTRN_JOINT)
    with pytest.raises(ValueError, match=r"actuator 'cuff' has a ball joint \('shoulder'\)"):
        servos(spec.compile(), "chain")
    assert not mo.point_mass().floating_base and mo.point_mass().nq == 1


def test_menagerie_floating_bases_load_as_shipped():
    """Go2 and H1 load as shipped: their visual meshes are absent (dropped), and MJX, which
    cannot collide cylinders with boxes (nor condim-1 contacts under Go2's elliptic cone),
    gets a copy in which a few geoms stop colliding with the other links but keep every
    contact with a floor (warned; the C model keeps them all). The motors' position
    addresses skip the base's quaternion."""
    for path, nq, nv, trunk, dropped in (
        (GO2, 19, 18, "base", 15),
        (H1, 26, 25, "pelvis", 1),
    ):
        with pytest.warns(UserWarning) as record:
            robot = mo.load_robot(path)
        text = " ".join(str(w.message) for w in record)
        assert "mesh file(s) not found" in text and "none of them collided" in text
        assert f"MJX model, {dropped} geom(s)" in text and "cylinder-box" in text
        assert (robot.nq, robot.nv, robot.floating_base, robot.end_body) == (nq, nv, True, trunk)
        sv = servos(robot.mj_model)
        np.testing.assert_array_equal(sv.qadr, sv.dof + 1)
        assert robot.mj_model.nu == nv - 6 and not sv.driven[:6].any()
        # the C model keeps every contact pair; MJX's has fewer, all supported, and with a
        # floor added every contact with the floor is still there
        spec = edit.spec_of(robot)
        spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1])
        with pytest.warns(UserWarning, match="they keep their contacts with the world"):
            on_floor = mo.Robot.from_spec(spec, name=f"{path.stem} on a floor")
        m, x = on_floor.mj_model, on_floor.model
        floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        pairs_c = {(a, b) for a, b, _ in cd.geom_pairs(m)}
        pairs_mjx = {(a, b) for a, b, _ in cd.geom_pairs(x)}
        assert pairs_mjx < pairs_c
        assert {p for p in pairs_mjx if floor in p} == {p for p in pairs_c if floor in p}
        assert all(cd.has_collision_fn(*x.geom_type[[a, b]]) for a, b in pairs_mjx)
        assert not all(cd.has_collision_fn(*m.geom_type[[a, b]]) for a, b in pairs_c)


# --- the slow lane: terms (M' v by a JVP) compile for 6-15 s per model --------------------
@pytest.mark.slow
def test_chain_against_pinocchio_and_mujoco_c(chain_path):
    """M, g, p = M v, beta = C^T v - g (and C^T v alone) equal Pinocchio's free-flyer model
    after the conversion of the module's docstring, and M, qfrc_bias, g equal MuJoCo C's,
    to 1e-12 relative at random states; M' v equals MuJoCo C's along mj_integratePos."""
    check_against_references(chain_path, n=4, seed=0)


@pytest.mark.slow
def test_chain_momentum_balance_along_mujoco_motion(chain_path):
    """p' = tau + beta (eq. 4 with tau_e = 0) along a motion MuJoCo C integrates itself
    (RK4, 10 us, tau applied through qfrc_applied on every dof, the base included, and the
    ball joint's damping in qfrc_passive): the central difference of p = M v (mj_fullM)
    equals tau + qfrc_passive + beta from Robot.terms to 1e-8 relative (the difference's
    O(h^2) error: it falls 100x per 10x shorter step). Independent of Pinocchio: MuJoCo's
    own time integration on the manifold."""
    robot = load(chain_path)
    spec = mujoco.MjSpec.from_string(CHAIN)
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    spec.option.timestep = 1e-5
    m = spec.compile()
    d = mujoco.MjData(m)
    (q0,), (v0,) = random_states(m, 1, seed=4)
    d.qpos[:], d.qvel[:] = q0, v0
    tau = np.random.default_rng(5).normal(size=m.nv)
    d.qfrc_applied[:] = tau
    qs, ps = [], []
    for _ in range(3):
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        qs.append((d.qpos.copy(), d.qvel.copy(), d.qfrc_passive.copy()))
        ps.append(M @ d.qvel)
        mujoco.mj_step(m, d)
    q, v, passive = qs[1]
    t = evaluate(robot, [q], [v])[0]
    rate = (ps[2] - ps[0]) / (2 * m.opt.timestep)
    expected = tau + passive + t.coriolis_transpose - t.gravity
    assert rel(rate, expected) < 1e-8  # 1.1e-9 here; 1.1e-7 at 0.1 ms, 9.7e-9 at 30 us
    np.testing.assert_allclose(t.passive, passive, rtol=1e-12, atol=1e-14)


@pytest.mark.slow
@pytest.mark.parametrize("path", [GO2, H1], ids=["go2", "h1"])
def test_menagerie_against_pinocchio_and_mujoco_c(path):
    """The issue's target: M, g, p, beta (and C^T v) to 1e-12 relative of Pinocchio's
    free-flyer model of the same file, and M, qfrc_bias, g of MuJoCo C's, at random
    states."""
    check_against_references(path, n=4, seed=3)
