"""MJX simulation of arm7 with real external forces: the momentum balance closes, the
observers recover the ground truth, accelerations and wrenches are estimated, and the
measurement models do what they say."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from cases import one_line
from conftest import assert_same_run, load_and_bump

import momobs_jax as mo
from momobs_jax.sim.native import simulate_batch

SET1 = mo.SOSMLGains(80.0, 17.9, 1600.0, 80.0)
# SOSML set 1's chattering band at 1 kHz (tests/observers/test_observers.py measures it)
BAND = 2.5 * 80.0 * 1e-3


@pytest.fixture(scope="module", autouse=True)
def float64():
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def arm7():
    return mo.load_robot("arm7")


def ee_position(robot, q):
    d = mujoco.MjData(robot.mj_model)
    d.qpos[:] = q
    mujoco.mj_forward(robot.mj_model, d)
    return d.site_xpos[robot.site_id("ee")].copy()


@pytest.fixture(scope="module")
def wrench_run(arm7):
    """arm7 moving along a sinusoid while a mass-spring load (1 kg, 1.8 Hz) hangs from link 7
    from t = 0.1 s, and a smooth 2 N·m bump pushes joint 4 at 0.5 s."""
    dt = arm7.dt
    ref, dist = load_and_bump(arm7)
    w = np.asarray(dist.wrench)
    traj = mo.simulate(arm7, ref, dist, jax.random.PRNGKey(0), wrench_body="link7", simulator="mjx")
    est = mo.estimate(arm7, SET1, traj.q_mes, traj.qd_mes, traj.tau_mes, dt)  # on MuJoCo C here
    return traj, est, w, ref, dist


@pytest.fixture(scope="module")
def wrench_run_terms(arm7, wrench_run):
    """The dynamics terms along the wrench run (``M(q_k)``...), for the tests below: the
    program ``estimate`` compiled for the same shapes."""
    traj = wrench_run[0]
    return jax.tree_util.tree_map(np.asarray, arm7.trajectory_terms(traj.q, traj.qd))


@pytest.mark.slow
def test_momentum_balance_closes(arm7, wrench_run, wrench_run_terms):
    """Eq. (4) over one sample: p_{k+1} - p_k - dt (tau + tau_e + C^T qd - g) = O(dt^2); and
    the Euler step itself: M_k (qd_{k+1} - qd_k) / dt = the applied forces, to 1e-9."""
    traj, *_ = wrench_run
    dt = arm7.dt
    inp = arm7.observer_input(traj.q, traj.qd, traj.tau)
    p = np.asarray(inp.p)
    resid = p[1:] - p[:-1] - dt * np.asarray(inp.tau + inp.beta + traj.tau_ext)[:-1]
    assert np.max(np.abs(resid)) < 10 * dt**2
    M = wrench_run_terms.M
    lhs = np.einsum("kij,kj->ki", M[:-1], np.diff(np.asarray(traj.qd), axis=0)) / dt
    rhs = np.einsum("kij,kj->ki", M[:-1], np.asarray(traj.qacc)[:-1])
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)
    # and qacc is what the forces say: M qacc = tau + passive + tau_e - bias
    terms = wrench_run_terms  # C qd + g = M' qd - C^T qd + g
    bias = terms.mass_matrix_dot_qd - terms.coriolis_transpose + terms.gravity
    forces = np.asarray(inp.tau + traj.tau_ext) - bias
    np.testing.assert_allclose(np.einsum("kij,kj->ki", M, np.asarray(traj.qacc)), forces, atol=1e-8)


@pytest.mark.slow
def test_ground_truth_includes_the_wrench(arm7, wrench_run):
    traj, _, w, *_ = wrench_run
    jac = jax.jit(jax.vmap(lambda q: arm7.jacobian(q, arm7.body_id("link7"))))(traj.q)
    expected = np.einsum("kji,kj->ki", np.asarray(jac), w) + np.asarray(traj.tau_joint)
    np.testing.assert_allclose(traj.tau_ext, expected, atol=1e-9)
    np.testing.assert_allclose(traj.tau_contact, 0.0, atol=1e-12)  # no contact, no limits


@pytest.mark.slow
def test_mujoco_c_simulator_equals_the_mjx_scan(arm7, wrench_run):
    """The MuJoCo C closed loop (sim/native.py) on the wrench run: every recorded field, the
    ground truth by origin and the observer's inputs (C^T qd from the com Jacobians and their
    derivatives, not autodiff) equal the MJX scan's and the autodiff terms to 1e-9."""
    traj, _, _, ref, dist = wrench_run
    c, inputs = simulate_batch(
        arm7, ref, dist, jax.random.PRNGKey(0)[None], wrench_body="link7", observer=arm7
    )
    mjx_inputs = arm7.observer_input(traj.q_mes, traj.qd_mes, traj.tau_mes)
    live = assert_same_run(c, traj, inputs=inputs, mjx_inputs=mjx_inputs)
    assert {"tau_wrench", "tau_joint", "inputs.beta", "qacc"} <= set(live)


@pytest.mark.slow
def test_sosml_recovers_wrench_torques(wrench_run):
    traj, est, *_ = wrench_run
    t = np.asarray(traj.t)
    err = np.abs(np.asarray(est.tau_ext - traj.tau_ext))[t > 0.3]
    assert np.max(err) < BAND, np.max(err, axis=0)


@pytest.mark.slow
def test_estimate_on_mujoco_c_equals_mjx(arm7, wrench_run):
    """``estimate``'s two dynamics backends on the wrench run (float64): the first-order
    observer's estimate and eq. (9)'s accelerations agree to round-off (MJX by autodiff,
    MuJoCo C by its com Jacobians' derivatives); "auto" took MuJoCo C on this CPU."""
    traj = wrench_run[0]
    args = (mo.FirstOrderGains(25.0), traj.q_mes, traj.qd_mes, traj.tau_mes, arm7.dt)
    c, x = (mo.estimate(arm7, *args, dynamics=d) for d in ("mujoco", "mjx"))
    for field in ("tau_ext", "qacc", "p_hat"):
        a, b = np.asarray(getattr(c, field)), np.asarray(getattr(x, field))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * np.max(np.abs(b)), err_msg=field)
    auto = mo.estimate(arm7, *args)
    np.testing.assert_array_equal(np.asarray(auto.qacc), np.asarray(c.qacc))


@pytest.mark.slow
def test_acceleration_estimate_matches_qacc(wrench_run, wrench_run_terms):
    """Eq. (9) after convergence. Its error is the observer's chattering seen through
    M^-1, so it is bounded in torque units: |M (qdd^ - qdd)| within a few chattering bands
    (up to 1 rad/s^2 on the light wrist joints, under 10 % RMS on the moving shoulder joints)."""
    traj, est, *_ = wrench_run
    t = np.asarray(traj.t)
    after = t > 0.3
    M = wrench_run_terms.M
    err = np.asarray(est.qacc - traj.qacc)
    torque_err = np.abs(np.einsum("kij,kj->ki", M, err))[after]
    assert np.max(torque_err) < 3 * BAND, np.max(torque_err, axis=0)
    big = np.max(np.abs(np.asarray(traj.qacc))[after], axis=0) > 1.0  # joints 1, 2, 4
    # on those, the error's RMS against the acceleration's: its peaks are chattering spikes
    # (bounded above in torque units), whose realisation changes with the last bit of rounding
    qacc = np.asarray(traj.qacc)[after]
    rms = np.sqrt(np.mean(err[after] ** 2, axis=0) / np.mean(qacc**2, axis=0))
    assert big.sum() >= 3 and np.all(rms[big] < 0.15), rms
    early = np.abs(np.einsum("kij,kj->ki", M, err))[(t > 0.1) & (t < 0.12)]
    assert np.max(early) > np.max(torque_err)  # before convergence it was worse


@pytest.mark.slow
def test_wrench_estimate_at_link7(arm7, wrench_run):
    traj, est, w, *_ = wrench_run
    t = np.asarray(traj.t)
    window = (t > 0.3) & ((t < 0.45) | (t > 0.75))  # outside the joint-4 bump
    f_hat = np.asarray(mo.wrench(arm7, traj.q, est.tau_ext, body="link7"))[window]
    assert np.max(np.abs(f_hat[:, 2] - w[window, 2])) < 1.0  # N, of a 9.8 +- 1.3 N load
    assert np.max(np.abs(f_hat[:, :2])) < 1.0


@pytest.mark.slow
def test_sosml_recovers_a_real_contact(arm7):
    """A sustained MJX contact: the arm presses link 7 onto a sphere in its path. The
    noise-free SOSML (set 1) recovers qfrc_constraint to within its chattering band."""
    n, dt = 800, arm7.dt  # the wrench run's length: estimate's program is compiled once
    q0 = arm7.mj_model.key_qpos[0]
    q1 = q0 + np.array([0, 0.12, 0, 0, 0, 0, 0])
    plant = mo.with_obstacle(arm7, ee_position(arm7, q0) + np.array([0.03, 0, -0.09]), 0.04)
    ref = mo.smooth_move_reference(q0, q1, 0.5, n, dt)
    traj = mo.simulate(plant, ref, mo.no_disturbance(n, 7), jax.random.PRNGKey(0), simulator="mjx")
    c, _ = simulate_batch(plant, ref, mo.no_disturbance(n, 7), jax.random.PRNGKey(0)[None])
    assert "truth.contact" in assert_same_run(c, traj)  # MuJoCo C's contacts are MJX's
    t = np.asarray(traj.t)
    contact = np.max(np.abs(np.asarray(traj.tau_contact)), axis=1) > 1e-9
    assert 0.2 < t[np.argmax(contact)] < 0.35  # first touch (it bounces a few times)
    assert contact[t > 0.6].all()  # then stays in contact
    sustained = np.max(np.abs(np.asarray(traj.tau_contact))[t > 0.65], axis=0)
    assert sustained.max() > 5.0  # N·m: a real load, not a graze
    est = mo.estimate(arm7, SET1, traj.q_mes, traj.qd_mes, traj.tau_mes, dt)
    err = np.abs(np.asarray(est.tau_ext - traj.tau_ext))[t > 0.65]  # bounces settled
    assert np.max(err) < BAND, np.max(err, axis=0)


@pytest.mark.slow
def test_first_order_noise_scales_with_gain_and_inertia():
    """Claim 1 (eq. 11, Delta r = K_O M eps), measured: with velocity noise of the paper's
    power, the FO estimate's std is proportional to K_O and to the link mass."""
    P = 50e-9
    n, seeds = 1500, 8
    stds = {}
    for mass in (1.0, 4.0):
        robot = mo.point_mass(mass)
        ref = mo.hold_reference(jnp.zeros(1), n)
        keys = jax.random.split(jax.random.PRNGKey(7), seeds)
        sim = jax.vmap(
            lambda k, robot=robot, ref=ref: mo.simulate(
                robot,
                ref,
                mo.no_disturbance(n, 1),
                k,
                noise=mo.Noise(velocity_power=P),
                simulator="mjx",
            )
        )
        trajs = sim(keys)
        inputs = jax.vmap(robot.observer_input)(trajs.q_mes, trajs.qd_mes, trajs.tau_mes)
        for K in (20.0, 50.0, 80.0):
            gains = mo.FirstOrderGains(K)
            r = jax.vmap(mo.observe, in_axes=(None, 0, None))(gains, inputs, robot.dt).tau_ext
            stds[mass, K] = float(np.std(np.asarray(r)[:, 500:]))
    sigma = np.sqrt(P)
    for (mass, K), s in stds.items():
        assert s == pytest.approx(K * mass * sigma, rel=0.15), (mass, K, s)
    for K in (20.0, 50.0, 80.0):
        assert stds[4.0, K] / stds[1.0, K] == pytest.approx(4.0, rel=0.05)
    for mass in (1.0, 4.0):
        assert stds[mass, 80.0] / stds[mass, 20.0] == pytest.approx(4.0, rel=0.1)


def test_measurement_models():
    robot = mo.point_mass(1.0)
    n = 4000
    ref = mo.sinusoid_reference(jnp.zeros(1), jnp.array([0.05]), 1.0, n, robot.dt)
    noise = mo.Noise(velocity_power=1e-6, encoder_resolution=1e-4, torque_std=0.01)
    a = mo.simulate(
        robot, ref, mo.no_disturbance(n, 1), jax.random.PRNGKey(1), noise=noise, simulator="mjx"
    )
    b = mo.simulate(
        robot, ref, mo.no_disturbance(n, 1), jax.random.PRNGKey(1), noise=noise, simulator="mjx"
    )
    c = mo.simulate(
        robot, ref, mo.no_disturbance(n, 1), jax.random.PRNGKey(2), noise=noise, simulator="mjx"
    )
    keys = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
    native, _ = simulate_batch(robot, ref, mo.no_disturbance(n, 1), keys, noise=noise)
    assert_same_run(native, a)  # the same noise, key for key, on MuJoCo C
    assert_same_run(jax.tree.map(lambda x: x[1:], native), c)
    np.testing.assert_array_equal(a.qd_mes, b.qd_mes)  # keyed: reproducible
    assert not np.array_equal(a.qd_mes, c.qd_mes)
    assert np.std(a.qd_mes - a.qd) == pytest.approx(1e-3, rel=0.05)
    assert np.std(a.tau_mes - a.tau) == pytest.approx(0.01, rel=0.05)
    q_err = np.asarray(a.q_mes - a.q)
    assert np.max(np.abs(q_err)) <= 0.5e-4 + 1e-12
    np.testing.assert_allclose(
        np.asarray(a.q_mes) / 1e-4, np.round(np.asarray(a.q_mes) / 1e-4), atol=1e-6
    )


def test_unmodelled_friction_shows_up_in_tau_ext():
    robot = mo.point_mass(1.0)
    n = 500
    ref = mo.sinusoid_reference(jnp.zeros(1), jnp.array([0.1]), 2.0, n, robot.dt)
    fr = mo.Friction(viscous=0.5, coulomb=0.2)
    traj = mo.simulate(
        robot, ref, mo.no_disturbance(n, 1), jax.random.PRNGKey(0), friction=fr, simulator="mjx"
    )
    qd = np.asarray(traj.qd)
    np.testing.assert_allclose(traj.tau_ext, -(0.5 * qd + 0.2 * np.tanh(qd / 1e-2)), atol=1e-12)
    key = jax.random.PRNGKey(0)[None]
    native, _ = simulate_batch(robot, ref, mo.no_disturbance(n, 1), key, friction=fr)
    assert "truth.friction" in assert_same_run(native, traj)


def test_perturbed_inertia(arm7):
    a = mo.perturb_inertia(arm7, jax.random.PRNGKey(0), 0.1)
    b = mo.perturb_inertia(arm7, jax.random.PRNGKey(0), 0.1)
    np.testing.assert_array_equal(a.mj_model.body_mass, b.mj_model.body_mass)
    ratio = a.mj_model.body_mass[2:] / arm7.mj_model.body_mass[2:]
    assert np.all(ratio != 1.0) and np.all(np.abs(ratio - 1) < 0.5)
    np.testing.assert_allclose(
        a.mj_model.body_inertia[2:] / arm7.mj_model.body_inertia[2:], ratio[:, None] * np.ones(3)
    )
    assert arm7.mj_model.body_mass[2] == pytest.approx(4.970684)  # the original is untouched
    with pytest.raises(ValueError, match="relative"):
        mo.perturb_inertia(arm7, jax.random.PRNGKey(0), 0.7)


@pytest.mark.parametrize(
    "profile,lipschitz",
    [
        (lambda t: mo.profiles.sine(t, 3.0, 2.0), 2 * np.pi * 2.0 * 3.0),
        (lambda t: mo.profiles.smooth_bump(t, 0.2, 0.3, 5.0), np.pi * 5.0 / 0.3),
        (lambda t: mo.profiles.ramp(t, 0.1, 4.0, 0.6), 4.0),
        (lambda t: mo.profiles.padded_impact(t, 0.2, 0.02, 30.0), np.pi * 30.0 / 0.02),
        (lambda t: mo.profiles.chirp(t, 2.0, 1.0, 5.0, 1.0), 2 * np.pi * 5.0 * 2.0),
    ],
    ids=["sine", "bump", "ramp", "impact", "chirp"],
)
def test_profile_lipschitz_constants(profile, lipschitz):
    """The documented Lipschitz constants are the largest slopes (finite differences)."""
    t = np.linspace(0, 1, 200_001)
    slope = np.max(np.abs(np.diff(np.asarray(profile(jnp.asarray(t)))) / np.diff(t)))
    assert slope <= lipschitz * (1 + 1e-6)
    assert slope >= 0.97 * lipschitz


def test_simulate_int_reference_and_zero_samples():
    robot = mo.point_mass(1.0)
    ref = mo.hold_reference(jnp.zeros(1), 5)
    dist = mo.Disturbance(jnp.zeros((5, 1)), jnp.zeros((5, 6)))
    key = jax.random.PRNGKey(0)
    with pytest.raises(TypeError, match=r"^reference\.q must be a floating-point") as err:
        mo.simulate(robot, ref._replace(q=jnp.zeros((5, 1), jnp.int32)), dist, key)
    one_line(err)
    empty = mo.Reference(jnp.zeros((0, 1)), jnp.zeros((0, 1)))
    with pytest.raises(ValueError, match=r"^reference\.q must be \(T, 1\) with T >= 1") as err:
        mo.simulate(robot, empty, mo.Disturbance(jnp.zeros((0, 1)), jnp.zeros((0, 6))), key)
