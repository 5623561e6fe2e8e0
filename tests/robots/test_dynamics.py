"""Robot dynamics through MJX against MuJoCo's C library and Pinocchio (float64)."""

import warnings
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.sim import native

DATA = Path(__file__).parents[1] / "data"
RTOL = 1e-9
ARM3 = str(DATA / "arm3.urdf")
_ROBOTS: dict = {}
_JITTED: dict = {}


def shared_robot(name_or_path):
    """One Robot per model for this module, so that the functions below compile once."""
    if name_or_path not in _ROBOTS:
        _ROBOTS[name_or_path] = mo.load_robot(name_or_path)
    return _ROBOTS[name_or_path]


def jitted(robot, method):
    """``jax.jit(robot.<method>)``, built once per robot and method: a fresh ``jax.jit`` of a
    bound method would compile again in every test."""
    key = (id(robot), method)
    if key not in _JITTED:
        _JITTED[key] = (robot, jax.jit(getattr(robot, method)))  # holds the robot: id stays
    return _JITTED[key][1]


@pytest.fixture(scope="module", autouse=True)
def float64():
    with jax.enable_x64(True):
        yield


# arm7's compiles take most of this module's time: its instances are slow, the 3-joint URDF's
# (the same checks) stay in `make test-fast`.
@pytest.fixture(
    scope="module",
    params=[pytest.param("arm7", marks=pytest.mark.slow), ARM3],
    ids=["arm7", "urdf"],
)
def robot(request):
    return shared_robot(request.param)


def states(robot, n=4, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = robot.mj_model.jnt_range.T
    lo, hi = np.where(lo < hi, lo, -1.0), np.where(lo < hi, hi, 1.0)
    return [(rng.uniform(lo, hi) * 0.9, rng.normal(size=robot.nv) * 1.5) for _ in range(n)]


def c_reference(robot, q, qd):
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    d.qpos[:], d.qvel[:] = q, qd
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    bias = d.qfrc_bias.copy()
    passive = d.qfrc_passive.copy()
    d.qvel[:] = 0
    mujoco.mj_forward(m, d)
    return M, bias, d.qfrc_bias.copy(), passive


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12)


def test_against_mujoco_c(robot):
    """M (armature included), qfrc_bias, g and qfrc_passive equal mj_fullM / mj_forward."""
    mass_matrix, bias = jitted(robot, "mass_matrix"), jitted(robot, "bias")
    gravity, passive = jitted(robot, "gravity"), jitted(robot, "passive")
    for q, qd in states(robot):
        M, b, g, pas = c_reference(robot, q, qd)
        assert rel(mass_matrix(q), M) < RTOL
        assert rel(bias(q, qd), b) < RTOL
        assert rel(gravity(q), g) < RTOL
        assert rel(passive(q, qd), pas) < RTOL or np.max(np.abs(pas)) == 0


def test_coriolis_transpose_against_mujoco_c(robot):
    """C^T qd = M' qd - C qd with C qd = qfrc_bias - g (MuJoCo C) and M' qd from central
    differences of mj_fullM along qd (h = 1e-6: error ~1e-10 relative)."""
    ct = jitted(robot, "coriolis_transpose")
    for q, qd in states(robot):
        M, b, g, _ = c_reference(robot, q, qd)
        h = 1e-6
        Mp, Mm = c_reference(robot, q + h * qd, qd)[0], c_reference(robot, q - h * qd, qd)[0]
        m_dot_qd = (Mp - Mm) / (2 * h) @ qd
        assert rel(ct(q, qd), m_dot_qd - (b - g)) < 1e-7  # limited by the finite difference


def test_coriolis_transpose_against_pinocchio():
    import pinocchio as pin  # a test dependency (PyPI `pin`), installed by make test: no skip

    robot = shared_robot(ARM3)
    model = pin.buildModelFromUrdf(ARM3)
    data = model.createData()
    ct, mass_matrix, gravity = (
        jitted(robot, "coriolis_transpose"),
        jitted(robot, "mass_matrix"),
        jitted(robot, "gravity"),
    )
    pairs = states(robot, n=6, seed=3)
    qs, qds = (np.stack(x) for x in zip(*pairs, strict=True))
    # the MuJoCo C path's C^T qd (Jacobian derivatives, no autodiff): beta + g
    native_ct = native.observer_inputs(robot, qs, qds, np.zeros_like(qs)).beta
    for k, (q, qd) in enumerate(pairs):
        C = pin.computeCoriolisMatrix(model, data, q, qd)
        assert rel(ct(q, qd), C.T @ qd) < RTOL
        assert rel(native_ct[k] + gravity(q), C.T @ qd) < RTOL
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        assert rel(mass_matrix(q), M) < RTOL
        assert rel(gravity(q), pin.computeGeneralizedGravity(model, data, q)) < RTOL
        # the passivity property (2), which makes C^T qd unique: M' = C + C^T
        h = 1e-6
        Mp = pin.crba(model, data, q + h * qd)
        Mm = pin.crba(model, data, q - h * qd)
        Mdot = (np.triu(Mp) + np.triu(Mp, 1).T - np.triu(Mm) - np.triu(Mm, 1).T) / (2 * h)
        np.testing.assert_allclose(Mdot, C + C.T, atol=1e-7)


@pytest.mark.slow
def test_observer_input_over_trajectory(robot):
    qs, qds = zip(*states(robot, n=5), strict=True)
    q, qd = np.stack(qs), np.stack(qds)
    tau = np.ones_like(q)
    inp = robot.observer_input(q, qd, tau)
    c_inp = native.observer_inputs(robot, q, qd, tau)  # the MuJoCo C path, no autodiff
    for a, b in zip(c_inp, inp, strict=True):
        assert rel(a, np.asarray(b)) < RTOL
    coriolis_transpose = jitted(robot, "coriolis_transpose")
    for k in range(5):
        M, b, g, pas = c_reference(robot, q[k], qd[k])
        assert rel(inp.p[k], M @ qd[k]) < RTOL
        np.testing.assert_allclose(inp.tau[k], 1.0 + pas, rtol=RTOL, atol=1e-12)
        ct = np.asarray(coriolis_transpose(q[k], qd[k]))
        np.testing.assert_allclose(inp.beta[k], ct - g, rtol=RTOL, atol=1e-9)


def test_arm7_is_the_identified_7dof_arm():
    robot = mo.load_robot("arm7")
    assert robot.nv == 7
    masses = robot.mj_model.body_mass[2:]
    np.testing.assert_allclose(masses.sum(), 16.06, atol=0.01)  # Gaz et al. 2019, links 1-7
    text = Path(robot.source).read_text()
    assert "Gaz" in text and "Dynamic Identification" in text


def test_missing_file_and_bad_xml(tmp_path):
    with pytest.raises(FileNotFoundError, match="arm7"):
        mo.load_robot(tmp_path / "nope.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot><link")
    with pytest.raises(ValueError, match="not a valid XML"):
        mo.load_robot(bad)


def test_urdf_with_unresolvable_meshes_loads_with_warning(tmp_path):
    text = (DATA / "arm3.urdf").read_text()
    text = text.replace(
        '<collision><geometry><box size="0.4 0.05 0.05"/></geometry></collision>',
        '<visual><geometry><mesh filename="package://arm3/meshes/l2.stl"/></geometry></visual>'
        '<collision><geometry><mesh filename="meshes/missing.stl"/></geometry></collision>',
    )
    path = tmp_path / "arm3_meshes.urdf"
    path.write_text(text)
    with pytest.warns(UserWarning, match=r"2 mesh geometries could not be resolved"):
        robot = mo.load_robot(path)
    reference = shared_robot(ARM3)
    q = np.array([0.3, -0.4, 0.05])
    np.testing.assert_allclose(
        jitted(robot, "mass_matrix")(q), jitted(reference, "mass_matrix")(q), rtol=1e-12
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mo.load_robot(DATA / "arm3.urdf")  # no warning without meshes


@pytest.mark.slow
def test_trajectory_terms_share_one_program_per_length_bucket(x64):
    """Trajectories of 5, 800 and 1024 samples run one compiled program (padded to 1024,
    sliced back); 1025 samples compile the next bucket. The values are the sample-wise
    terms: the point mass's M = m and a free slide's zero bias."""
    from momobs_jax.robots import robot as robot_module

    robot = mo.point_mass(2.0)
    program = robot_module._trajectory_terms
    sizes = []
    for T in (5, 800, 1024, 1025):
        qd = np.linspace(-1.0, 1.0, T)[:, None]
        terms = robot.trajectory_terms(np.zeros((T, 1)), qd)
        assert terms.M.shape == (T, 1, 1) and terms.passive.shape == (T, 1)
        np.testing.assert_allclose(np.asarray(terms.M)[:, 0, 0], 2.0, rtol=1e-12)
        np.testing.assert_allclose(np.asarray(robot.observer_input(0 * qd, qd, qd).p),
                                   2.0 * qd, rtol=1e-12)  # fmt: skip
        sizes.append(program._cache_size())
    assert sizes[1] == sizes[2] == sizes[0] and sizes[3] == sizes[0] + 1
