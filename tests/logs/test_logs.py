"""Real robot logs (momobs_jax.logs): readers, time stamps, differentiators, friction
identification, injection, thresholds.

The logs are written into tmp_path from one MuJoCo (MJX) simulation of arm7 with known
friction, offsets, velocity and torque noise and a contact (``sim``, tests/robot_log.py); each
format is written the way its vendor's tool writes it (libfranka's logToCSV header, FRI
getters, rosbags' own writer), so the readers are checked against the file layouts, not
against their own writers.
"""

from __future__ import annotations

import warnings

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
from robot_log import (
    CONTACT,
    N_SAMPLES,
    ORDER,
    bag_cases,
    clean_log,
    franka_csv,
    named_csv,
)

import momobs_jax as mo
from momobs_jax import logs
from momobs_jax.tuning.log_problem import inject, synthetic_contacts, tuning_batch


# --- differentiators against closed forms ---------------------------------------------------
def test_central_difference_is_the_closed_form_on_a_sine():
    dt, w = 1e-3, 2 * np.pi * 7.0
    t = np.arange(500) * dt
    v = logs.central_difference(np.sin(w * t), dt)[:, 0]
    exact = np.cos(w * t) * np.sin(w * dt) / dt  # (sin(w(t+h)) - sin(w(t-h))) / 2h
    np.testing.assert_allclose(v[1:-1], exact[1:-1], rtol=0, atol=1e-9)
    gain = v[1] / (w * np.cos(w * t[1]))  # the stated gain sin(w dt) / (w dt), not 1
    assert gain == pytest.approx(np.sin(w * dt) / (w * dt), abs=1e-9) and gain < 1 - 1e-4


def test_savitzky_golay_is_exact_for_polynomials_and_equals_scipy():
    dt = 2e-3
    t = np.arange(200) * dt
    q = np.stack([1 + 2 * t - 3 * t**2 + 0.5 * t**3, np.cos(3 * t)], axis=1)
    v = logs.savitzky_golay(q, dt, window=11, order=3)
    np.testing.assert_allclose(v[:, 0], 2 - 6 * t + 1.5 * t**2, atol=1e-8)  # ends included
    w = scipy.signal.savgol_coeffs(11, 3, deriv=1, delta=dt, use="dot")
    np.testing.assert_allclose(logs.savgol_weights(11, 3) / dt, w, rtol=1e-10, atol=1e-8)
    assert np.max(np.abs(v[5:-5, 1] + 3 * np.sin(3 * t[5:-5]))) < 1e-5


def test_first_order_differentiator_matches_its_transfer_function(x64):
    dt, fc, f = 1e-3, 20.0, 3.0
    t = np.arange(4000) * dt
    w = 2 * np.pi * f
    v = logs.first_order(np.sin(w * t), dt, cutoff=fc)[:, 0]
    a = np.exp(-2 * np.pi * fc * dt)
    z = np.exp(1j * w * dt)
    H = (1 - a) * (1 - 1 / z) / dt / (1 - a / z)  # backward difference, then the low pass
    exact = np.imag(H * np.exp(1j * w * t))  # steady state of sin(w t) through H
    np.testing.assert_allclose(v[2000:], exact[2000:], atol=1e-9)
    # the stated lag: phase delay of H at low frequency
    w0 = 2 * np.pi * 0.1
    z0 = np.exp(1j * w0 * dt)
    H0 = (1 - a) * (1 - 1 / z0) / dt / (1 - a / z0)
    delay = (np.pi / 2 - np.angle(H0)) / w0
    assert abs(delay - logs.first_order_lag(fc, dt)) < 1e-6


# --- time stamps ----------------------------------------------------------------------------
def test_timing_report_finds_jitter_gaps_repeats_and_backwards_steps():
    rng = np.random.default_rng(0)
    dt, sigma = 1e-3, 20e-6
    t = np.arange(5000) * dt + rng.normal(0, sigma, 5000)
    t = np.delete(t, np.arange(2000, 2030))  # 30 lost samples: a 31 ms gap after t = 1.999
    t = np.insert(t, 100, t[100])  # a repeated stamp
    rep = logs.timing_report(t)
    assert rep.duplicates == 1 and rep.backwards == 0
    assert len(rep.gaps) == 1
    assert rep.gaps[0][0] == pytest.approx(1.999, abs=1e-4)
    assert rep.gaps[0][1] == pytest.approx(0.031, abs=1e-4)
    assert rep.dt == pytest.approx(dt, rel=1e-5)  # the mean step: jitter averages out
    # the std of a difference of two iid stamp errors is sqrt(2) sigma
    assert rep.jitter_std == pytest.approx(np.sqrt(2) * sigma, rel=0.05)
    assert "1 gap(s)" in rep.summary() and "31.0 ms at 1.999 s" in rep.summary()
    back = t.copy()
    back[50] = back[48]
    assert logs.timing_report(back).backwards == 1
    assert logs.timing_report(back).duplicates == 1  # the one at row 100, not the step back


def test_resample_interpolates_linearly_and_refuses_gaps():
    rng = np.random.default_rng(1)
    t = np.arange(1000) * 1e-3 + rng.uniform(-2e-4, 2e-4, 1000)
    q = np.stack([3 * t + 1, -t], axis=1)  # linear in time: interpolation is exact
    # a repeated stamp whose row differs (a logger writing a newer state late): dropped
    t, q = np.insert(t, 11, t[10]), np.insert(q, 11, q[10] + 5.0, axis=0)
    log = logs.make_log(t, q, q * 0 + [3.0, -1.0], 2 * q, None, ["a", "b"], "jittery")
    r = logs.resample(log, 1e-3)
    np.testing.assert_allclose(np.diff(r.log.t), 1e-3, atol=1e-12)
    np.testing.assert_allclose(r.log.q, np.stack([3 * r.log.t + 1, -r.log.t], 1), atol=1e-12)
    np.testing.assert_allclose(r.log.tau, 2 * r.log.q, atol=1e-12)
    assert r.report.duplicates == 1 and not r.filled.any()
    gap = log.select(np.r_[0:400, 450:1001])
    with pytest.raises(ValueError, match=r"1 gap\(s\).*gaps='longest'"):
        logs.resample(gap, 1e-3)
    longest = logs.resample(gap, 1e-3, gaps="longest")
    assert longest.log.t[0] == pytest.approx(gap.t[400], abs=1e-12)  # 551 rows beat 400
    bridged = logs.resample(gap, 1e-3, gaps="interpolate")
    assert bridged.filled.sum() == pytest.approx(50, abs=1)


def test_time_going_backwards_and_nan_rows_are_named():
    t = np.arange(10) * 1e-3
    q = np.zeros((10, 2))
    back = t.copy()
    back[6] = back[4]
    with pytest.raises(ValueError, match=r"time goes backwards at row 6"):
        logs.make_log(back, q, None, q, None, ["a", "b"])
    bad = q.copy()
    bad[3, 1] = np.nan
    bad[7, 0] = np.inf
    with pytest.raises(ValueError, match=r"2 of 10 rows hold NaN.*first at row 3.*nan='skip'"):
        logs.make_log(t, bad, None, q, None, ["a", "b"])
    with pytest.warns(logs.LogWarning, match="2 of 10 rows"):
        kept = logs.make_log(t, bad, None, q, None, ["a", "b"], nan="skip")
    assert kept.samples == 8 and 3e-3 not in kept.t


def test_units_that_look_wrong_are_warned(sim):
    log = clean_log(sim)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert logs.check_units(log) == []  # the simulated log is in rad and rad/s
    deg = log._replace(q=np.degrees(log.q))  # positions in degrees, velocities in rad/s
    with pytest.warns(logs.LogWarning) as w:
        msgs = logs.check_units(deg)
    assert any("degrees" in m for m in msgs)  # |q| beyond two turns on joint4 (about -2.4 rad)
    assert any("0.0175 x the derivative" in m or "x the derivative" in m for m in msgs)
    assert len(w) == len(msgs)


def test_joints_matched_by_name_in_any_order(sim):
    log = clean_log(sim)
    order = [3, 0, 6, 1, 5, 2, 4]
    shuffled = logs.make_log(
        log.t, log.q[:, order], log.qd[:, order], log.tau[:, order], None,
        [sim.names[i] for i in order],
    )  # fmt: skip
    back = logs.match_joints(shuffled, sim.names)
    np.testing.assert_array_equal(back.q, log.q)
    np.testing.assert_array_equal(back.tau, log.tau)
    wrong = logs.rename_joints(shuffled, {sim.names[3]: "panda_joint4", sim.names[0]: "j1"})
    with pytest.raises(ValueError) as err:
        logs.match_joints(wrong, sim.names)
    msg = str(err.value)
    assert f"{[sim.names[0], sim.names[3]]} are not in the log" in msg
    assert "unknown to the robot: ['panda_joint4', 'j1']" in msg


def test_franka_preset_reads_logtocsv_files(sim, tmp_path):
    log = clean_log(sim)
    for sep in (",", ", "):  # current libfranka, and releases that wrote ", "
        path = franka_csv(tmp_path / f"franka{len(sep)}.csv", log, sep)
        got = logs.read_csv(path, preset="franka", joints=sim.names)
        np.testing.assert_allclose(got.t, np.round(log.t * 1e3) * 1e-3, atol=1e-12)
        for k in ("q", "qd", "tau", "tau_ext_ref"):
            np.testing.assert_array_equal(getattr(got, k), getattr(log, k))
        assert got.joints == tuple(sim.names)
    flipped = logs.read_csv(path, {"preset": "franka", "tau_ext_ref_sign": -1.0})
    np.testing.assert_array_equal(flipped.tau_ext_ref, -log.tau_ext_ref)
    assert flipped.joints == tuple(f"#{i}" for i in range(7))  # the file names no joints
    with pytest.raises(ValueError, match=r"7 joint columns carry no names \(#0..#6\)"):
        logs.match_joints(flipped, sim.names)


def _libfranka_csv(path, t_ms, state, command, release):
    """A file as libfranka's ``franka::logToCSV`` writes it (src/log.cpp, frankaemika/libfranka):
    ``release="0.9.0"`` the layout up to 0.9.0, ``"0.9.1"`` the one since (commits 5b7e8cf,
    ffa8d42); values through ``std::ostream``'s default format (``%g``), time ``toMSec``."""

    def names(prefix, k, sep):  # csvName: "name[0]<sep>...name[k-1]"
        return sep.join(f"{prefix}[{i}]" for i in range(k))

    fields = (("q", 7), ("q_d", 7), ("dq", 7), ("dq_d", 7), ("tau_J", 7),
              ("tau_ext_hat_filtered", 7))  # fmt: skip
    cmd = (("q_d", 7), ("dq_d", 7), ("O_T_EE_d", 16), ("O_dP_EE_d", 6), ("tau_J_d", 7))
    if release == "0.9.0":
        head = "duration, success rate, " + ",".join(names(f, k, ", ") for f, k in fields)
        head += ",sent commands," + ",".join(names(f, k, ", ") for f, k in cmd)
        gap = ",,"  # the empty cell under 'sent commands'
    else:
        head = "time,success_rate," + ",".join(names(f"state.{f}", k, ",") for f, k in fields)
        head += "," + ",".join(names(f"cmd.{f}", k, ",") for f, k in cmd)
        gap = ","

    def line(row):
        return ",".join(f"{x:g}" for x in row)

    rows = [
        f"{int(ms)},1," + line(s) + gap + line(c)
        for ms, s, c in zip(t_ms, state, command, strict=True)
    ]
    path.write_text(head + "\n" + "\n".join(rows) + "\n")
    return path


def test_franka_preset_reads_both_libfranka_layouts_by_the_header(tmp_path):
    rng = np.random.default_rng(0)
    T = 40
    q, qd, tau, ext = (rng.normal(size=(T, 7)) for _ in range(4))
    # the state's desired q_d, dq_d and the command's q_d, dq_d differ from q, dq: a reader
    # that took a command column, or the state's q_d for q, reads other numbers
    state = np.concatenate([q, q + 0.1, qd, qd + 0.2, tau, ext], axis=1)
    command = np.concatenate([q + 0.3, qd + 0.4, rng.normal(size=(T, 16 + 6)), tau + 0.5], axis=1)
    t_ms = 1_000_000 + np.arange(T)  # the robot's clock, 1 kHz
    got = {}
    for release in ("0.9.0", "0.9.1"):
        path = _libfranka_csv(tmp_path / f"{release}.csv", t_ms, state, command, release)
        got[release] = logs.read_log(path, preset="franka")
    old, new = got["0.9.0"], got["0.9.1"]
    for k in ("t", "q", "qd", "tau", "tau_ext_ref"):
        np.testing.assert_array_equal(getattr(old, k), getattr(new, k))
    np.testing.assert_allclose(old.t, t_ms * 1e-3, rtol=1e-15)
    for k, x in (("q", q), ("qd", qd), ("tau", tau), ("tau_ext_ref", ext)):
        np.testing.assert_allclose(getattr(old, k), x, rtol=1e-5, atol=1e-6)  # %g: 6 digits
    bad = tmp_path / "neither.csv"
    bad.write_text("stamp,q0,q1\n0,1,2\n")
    with pytest.raises(ValueError, match=r"neither.csv: not a libfranka logToCSV header") as err:
        logs.read_log(bad, preset="franka")
    msg = str(err.value)
    assert "\n" not in msg and "'time,success_rate,state.q[0]" in msg
    assert "'duration, success rate, q[0], ..., sent commands" in msg


def test_missing_columns_and_bad_rows_are_named(sim, tmp_path):
    log = clean_log(sim).select(slice(0, 50))
    path = franka_csv(tmp_path / "f.csv", log)
    text = path.read_text().replace("state.tau_J[", "state.tauJ[")
    path.write_text(text)
    with pytest.raises(ValueError, match=r"no column 'state.tau_J\[0\]' for tau"):
        logs.read_csv(path, preset="franka")
    with pytest.raises(
        ValueError, match=r"column\(s\) \['effort_1', 'effort_2'\] for tau are missing"
    ):
        logs.read_csv(path, {"time": "time", "q": "state.q[{i}]", "tau": ["effort_1", "effort_2"]})
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['torque'\]"):
        logs.read_csv(path, {"time": "time", "q": "state.q[{i}]", "torque": "x"})
    lines = franka_csv(tmp_path / "g.csv", log).read_text().splitlines()
    lines[5] = ",".join(lines[5].split(",")[:-3])  # a truncated row
    (tmp_path / "g.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(
        ValueError, match=r"g.csv: rows do not match the header's 87 columns.*Line #6"
    ):
        logs.read_csv(tmp_path / "g.csv", preset="franka")


def test_kuka_fri_layout_with_derived_velocities(sim, tmp_path):
    """FRI logs positions and torques only, on the controller's Unix clock (with jitter)."""
    log = clean_log(sim)
    rng = np.random.default_rng(2)
    stamps = 1.7e9 + log.t + rng.normal(0, 30e-6, log.samples)
    sec = np.floor(stamps)
    cols = ["timestampSec", "timestampNanoSec"]
    cols += [f"measuredJointPosition[{i}]" for i in range(7)]
    cols += [f"measuredTorque[{i}]" for i in range(7)]
    body = np.concatenate(
        [sec[:, None], np.round((stamps - sec) * 1e9)[:, None], log.q, log.tau], 1
    )
    path = tmp_path / "fri.csv"
    np.savetxt(path, body, delimiter=",", header=",".join(cols), comments="", fmt="%.17g")
    got = logs.read_csv(path, preset="kuka_fri", joints=sim.names)
    assert got.qd is None and got.tau_ext_ref is None  # FRI has no velocities; no externalTorque
    r = logs.resample(got)
    assert r.report.jitter_std == pytest.approx(np.sqrt(2) * 30e-6, rel=0.1)
    assert r.dt == pytest.approx(1e-3, rel=1e-3)
    v = logs.with_velocities(r.log, "savgol", window=21, order=2)
    truth = np.stack([np.interp(r.log.t - 1.7e9, sim.t, sim.run.qd[:, j]) for j in range(7)], 1)
    err = np.abs(v.qd - truth)[20:-20]
    # interpolating jittered stamps costs about sigma * |qdd| per sample; still 1e-2 rad/s
    assert err.max() < 2e-2 and np.sqrt(np.mean(err**2)) < 3e-3


def test_csv_mapping_from_toml(sim, tmp_path):
    log = clean_log(sim).select(slice(0, 100))
    cols = ["stamp_us"] + [f"pos{i + 1}" for i in range(7)] + [f"eff{i + 1}" for i in range(7)]
    body = np.concatenate([log.t[:, None] * 1e6, log.q, log.tau], axis=1)
    path = tmp_path / "mine.csv"
    np.savetxt(path, body, delimiter=";", header=";".join(cols), comments="", fmt="%.17g")
    toml = tmp_path / "map.toml"
    toml.write_text(
        '[csv]\ntime = "stamp_us"\ntime_scale = 1e-6\nq = "pos{i}"\ntau = "eff{i}"\n'
        'index_base = 1\ndelimiter = ";"\njoints = ' + str(list(sim.names)).replace("'", '"') + "\n"
    )
    got = logs.read_csv(path, toml)
    np.testing.assert_allclose(got.t, log.t, atol=1e-12)
    np.testing.assert_array_equal(got.tau, log.tau)
    assert got.joints == tuple(sim.names)


# --- rosbag2 --------------------------------------------------------------------------------
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbag2_joint_states_any_order_topic_choice(sim, tmp_path, storage):
    log = clean_log(sim).select(slice(0, 200))
    order = [6, 5, 4, 3, 2, 1, 0]
    bag_log = logs.make_log(
        log.t, np.c_[log.q[:, order], np.full(200, 0.04)], np.c_[log.qd[:, order], np.zeros(200)],
        np.c_[log.tau[:, order], np.ones(200)], None,
        [sim.names[i] for i in order] + ["finger_joint1"],
    )  # fmt: skip
    other = logs.make_log(log.t[::10], log.q[::10, :2], None, log.tau[::10, :2], None, ["x", "y"])
    bag = logs.write_rosbag(
        bag_log,
        tmp_path / "bag",
        storage=storage,
        extra_topics={"/gripper/joint_states": other},
        receive_delay=3e-3,
    )
    suffix = {"sqlite3": ".db3", "mcap": ".mcap"}[storage]
    assert any(p.suffix == suffix for p in bag.iterdir())
    with pytest.raises(ValueError, match=r"2 sensor_msgs/msg/JointState topics.*/gripper"):
        logs.read_rosbag(bag)
    with pytest.raises(ValueError, match=r"no topic '/joint_state'; the bag's topics: "):
        logs.read_rosbag(bag, "/joint_state")
    got = logs.match_joints(logs.read_rosbag(bag, "/joint_states"), sim.names)
    np.testing.assert_allclose(got.t, log.t, atol=1e-9)  # ns stamps
    np.testing.assert_array_equal(got.q, log.q)
    np.testing.assert_array_equal(got.qd, log.qd)
    np.testing.assert_array_equal(got.tau, log.tau)
    received = logs.read_log(bag, topic="/joint_states", stamp="receive")
    np.testing.assert_allclose(received.t, log.t + 3e-3, atol=1e-9)  # the bag's clock
    single = next(p for p in bag.iterdir() if p.suffix == suffix)  # the storage file alone
    assert logs.read_log(single, topic="/gripper/joint_states").joints == ("x", "y")


# --- friction and offsets -------------------------------------------------------------------
def test_friction_model_is_simulates_friction_plus_offset(sim):
    """to_simulation maps the model onto simulate's Friction + an injected joint torque: the
    simulator's own record of them equals the model's torque at the true velocities."""
    r = sim.run
    np.testing.assert_allclose(
        r.tau_friction + r.tau_joint, logs.friction_torque(sim.true, r.qd), atol=1e-12
    )
    with pytest.raises(ValueError, match="Stribeck"):
        logs.to_simulation(sim.true._replace(stribeck=np.ones(7)), 10)


def test_friction_identified_within_a_few_percent(sim, x64):
    log = clean_log(sim)
    quiet = log.t < CONTACT[0] - 0.05
    fit = logs.identify_friction(log, sim.arm, mask=quiet, window=20, v_c=0.02)
    for k in ("viscous", "coulomb", "offset"):
        true, got, se = (getattr(m, k) for m in (sim.true, fit.model, fit.stderr))
        assert np.all(np.abs(got - true) <= 0.05 * np.abs(true)), (k, got, true)
        assert np.all(np.abs(got - true) <= 4 * se), (k, (got - true) / se)  # honest errors
        assert np.all(se < 0.02 * np.abs(true) + 0.01)
    assert fit.windows == pytest.approx(quiet.sum() / 21, abs=2)
    assert fit.table(sim.names).splitlines()[2].startswith(f"| {sim.names[0]} | 0.8")
    # without the contact mask, the push biases the fit of the joints it loads
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", logs.LogWarning)  # it says its fit is poor: it is
        biased = logs.identify_friction(log, sim.arm, window=20, v_c=0.02)
    assert np.max(np.abs(biased.model.offset - sim.true.offset)) > 0.1


def test_compensated_log_leaves_the_contact_to_the_observer(sim, x64):
    log = clean_log(sim)
    quiet = log.t < CONTACT[0] - 0.05
    fit = logs.identify_friction(log, sim.arm, mask=quiet, window=20, v_c=0.02)
    gains = mo.FirstOrderGains(K=40.0)
    raw = mo.observe(gains, logs.observer_inputs(log, sim.arm), 1e-3).tau_ext
    clean = logs.compensate(log, fit.model)
    est = mo.observe(gains, logs.observer_inputs(clean, sim.arm), 1e-3).tau_ext
    # what is left is the push alone, seen through the FO's own first-order lag (eqs. 5-6)
    K, dt = 40.0, 1e-3
    seen = scipy.signal.lfilter([0.0, K * dt], [1.0, -(1 - K * dt)], sim.run.tau_wrench, axis=0)
    settled = log.t > 0.3
    err_raw = np.sqrt(np.mean((np.asarray(raw) - seen)[settled] ** 2))
    err = np.sqrt(np.mean((np.asarray(est) - seen)[settled] ** 2))
    assert err_raw > 0.5 and err < 0.05


# --- injection and thresholds ---------------------------------------------------------------
def test_injection_is_exact_for_the_first_order_observer(sim, x64):
    """observer(tau - tau_inj) - observer(tau) is the FO's response to tau_inj alone:
    r[k+1] = (1 - K dt) r[k] + K dt tau_inj[k] (the discrete FO, eqs. 5-6, at rest)."""
    log = clean_log(sim)
    K, dt = 30.0, 1e-3
    tau_inj, _ = synthetic_contacts(log.t, 7, log.t > 0.2, contacts=1, bumps=3, seed=4)
    tau_inj = tau_inj[0]
    assert np.abs(tau_inj).max() > 1.0
    gains = mo.FirstOrderGains(K=K)
    base = mo.observe(gains, logs.observer_inputs(log, sim.arm), dt).tau_ext
    hit = inject(log, tau_inj)
    moved = mo.observe(gains, logs.observer_inputs(hit, sim.arm), dt).tau_ext
    response = scipy.signal.lfilter([0.0, K * dt], [1.0, -(1 - K * dt)], tau_inj, axis=0)
    np.testing.assert_allclose(np.asarray(moved) - np.asarray(base), response, atol=1e-9)


def test_thresholds_for_a_false_alarm_rate():
    rng = np.random.default_rng(5)
    est = rng.normal(0, [0.1, 0.5], (20000, 2))
    mask = np.ones(20000, bool)
    mask[:1000] = False
    est[:1000] = 50.0  # outside the mask: ignored
    thr = logs.thresholds_for_rate(est, mask, rate=1e-2)
    fpr = [float(mo.metrics.false_positive_rate(est[:, j], thr[j], mask)) for j in range(2)]
    assert all(1e-2 - 1 / 19000 <= f <= 1e-2 for f in fpr)
    # Gaussian: the two-sided 1 % point is 2.576 sigma
    np.testing.assert_allclose(thr, 2.576 * np.array([0.1, 0.5]), rtol=0.05)
    np.testing.assert_allclose(
        logs.thresholds_for_rate(est, mask, 0.0),
        mo.metrics.calibrate_thresholds(jnp.asarray(est[None]), mask, margin=1.0),
        rtol=1e-6,
    )


def test_tuning_batch_from_a_log_feeds_the_tuners_loss(sim, x64):
    from momobs_jax.tuning.loss import evaluate

    log = clean_log(sim)
    quiet = log.t < CONTACT[0] - 0.05
    fit = logs.identify_friction(log, sim.arm, mask=quiet, window=20, v_c=0.02)
    prob = tuning_batch(log, sim.arm, quiet=quiet, friction=fit.model, contacts=3, seed=1)
    b = prob.batch
    assert b.inputs.tau.shape == (3, N_SAMPLES, 7) and b.tau_ext.shape == (3, N_SAMPLES, 7)
    np.testing.assert_array_equal(np.asarray(b.tau_ext), prob.tau_inj)
    assert np.all(prob.tau_inj[:, ~quiet] == 0)  # contacts only where the log is contact-free
    onset = np.asarray(b.onset, bool)
    active = np.any(prob.tau_inj != 0, axis=2)
    assert onset.any() and np.all(active[onset] | (np.roll(active, -1, axis=1)[onset]))
    assert not np.any(np.asarray(b.quiet, bool) & active)
    fo = evaluate(mo.FirstOrderGains(K=jnp.full(7, 40.0)), b, prob.dt)
    # the FO tracks the injected bumps (rising in >= 50 ms) with a lag of 1/K = 25 ms
    assert max(fo["rmse"]) < 0.5 and max(fo["noise_std"]) < 0.05


# --- momobs replay --------------------------------------------------------------------------
def _replay_inputs(sim, tmp_path):
    log = clean_log(sim)
    rng = np.random.default_rng(6)
    # the robot's own estimate: the push plus its own noise; two lost packets (a 3 ms step)
    log = log._replace(tau_ext_ref=log.tau_ext_ref + rng.normal(0, 0.05, log.q.shape))
    log = log.select(np.r_[0:1200, 1202:N_SAMPLES])
    return franka_csv(tmp_path / "panda.csv", log)


@pytest.mark.slow
def test_replay_command_reports_the_contact(sim, tmp_path, x64):
    import json

    from momobs_jax.apps.cli import main

    csv = _replay_inputs(sim, tmp_path)
    # the paper's set 1 (it chatters: crossings to join), in the tuner's gains.json form
    gains = tmp_path / "gains.json"
    set1 = {"S1": 80.0, "T1": 17.9, "S2": 1600.0, "T2": 80.0}
    gains.write_text(json.dumps({"observer": "SOSML", "joints": 7,
                                 **{k: [v] * 7 for k, v in set1.items()}}))  # fmt: skip
    out = tmp_path / "replay"
    base = ["replay", str(csv), "--robot", "arm7", "--gains", str(gains), "--out", str(out)]
    assert main(base + ["--quiet", "0:2.1"]) == 2  # no layout given: refused before compute
    assert main(base + ["--preset", "franka", "--quiet", "0:2.1"]) == 2  # the gap: refused
    rc = main(base + ["--preset", "franka", "--quiet", "0:2.1", "--gaps", "interpolate",
                      "--friction", "identify", "--localize",
                      "--localize-spacing", "0.015"])  # fmt: skip
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert {"estimates.png", "friction.png"} <= {p.name for p in out.iterdir()}
    assert rep["timing"]["gaps"] == [[pytest.approx(1.199), pytest.approx(0.003)]]
    (contact,) = rep["contacts"]  # one push, no false alarm; chattering crossings joined
    assert CONTACT[0] < contact["start_s"] < CONTACT[0] + 0.15  # within 150 ms of its start
    assert contact["end_s"] < CONTACT[1] + 0.1
    big = np.argmax(np.abs(sim.run.tau_wrench).max(axis=0))
    assert contact["first_joint"] == sim.names[big]  # isolation: the most loaded joint
    joints = [e["joint"] for e in rep["detections"]]
    assert len(joints) == len(set(joints)) >= 4  # each joint's crossings joined into one
    loaded = np.abs(sim.run.tau_wrench).max(axis=0) > 2.0  # joints the push loads
    corr = np.asarray(rep["comparison_with_log_estimate"]["correlation"])
    assert loaded.sum() >= 2 and np.all(corr[loaded] > 0.8)
    fric = logs.load_friction(out / "friction.json", 7)
    np.testing.assert_allclose(fric.viscous, sim.true.viscous, rtol=0.1)
    md = (out / "report.md").read_text()
    assert "![estimates](estimates.png)" in md and "1 gap(s)" in md
    assert "1 contact(s) detected" in md
    # --localize: the push (along -x at link7's centre of mass) on link7, its force at the
    # peak sample, and the point on the force's line of action through the centre of mass
    # (any point of it gives the same torques), from MuJoCo C's kinematics at that sample
    import mujoco

    where = contact["localized"]
    assert where["link"] == where["peak_link"] == "link7" and where["agreement"] > 0.8
    push = -float(mo.profiles.smooth_bump(np.array([where["peak_s"]]), CONTACT[0], 0.4, 25.0)[0])
    assert push < -20.0  # the peak sample is near the push's peak
    np.testing.assert_allclose(where["peak_force_N"], [push, 0.0, 0.0], atol=3.0)
    m = sim.arm.mj_model
    d = mujoco.MjData(m)
    k = int(np.argmin(np.abs(sim.t - where["peak_s"])))
    d.qpos[:] = sim.run.q[k]
    mujoco.mj_kinematics(m, d)
    off = np.asarray(where["point_m"]) - d.xipos[m.body("link7").id]
    assert np.hypot(off[1], off[2]) < 0.02  # within 2 cm of the line x through the com
    assert (out / "contact.png").is_file() and "![contact](contact.png)" in md


# --- identification algebra on an exact plant -----------------------------------------------
def _point_mass_log(robot, model, qd, dt, noise=0.0, rng=None):
    """A point mass (p = m qd, beta = 0) whose logged force makes explicit Euler exact:
    m (qd[k+1] - qd[k]) / dt = tau[k] + f(qd[k]); velocity noise added after."""
    m = float(robot.mj_model.body_mass[-1])
    tau = m * np.diff(qd, axis=0) / dt - logs.friction_torque(model, qd[:-1])
    T = tau.shape[0]
    q = np.cumsum(qd[:T], axis=0) * dt
    meas = qd[:T] + (0 if rng is None else rng.normal(0, noise, (T, 1)))
    return logs.make_log(np.arange(T) * dt, q, meas, tau, None, robot.joint_names)


def test_identification_is_exact_on_an_euler_plant_with_stribeck(x64):
    robot = mo.point_mass(2.0)
    dt = 1e-3
    t = np.arange(4001) * dt
    qd = (0.3 * np.sin(2 * np.pi * 0.7 * t) + 0.05 * np.sin(2 * np.pi * 3.1 * t))[:, None]
    true = logs.FrictionModel(
        np.array([0.7]), np.array([1.1]), np.array([-0.4]), np.array([0.5]), v_c=0.01, v_s=0.05
    )
    fit = logs.identify_friction(
        _point_mass_log(robot, true, qd, dt), robot, window=10, v_c=0.01, stribeck=True, v_s=0.05
    )
    for k in ("viscous", "coulomb", "offset", "stribeck"):
        np.testing.assert_allclose(getattr(fit.model, k), getattr(true, k), atol=1e-8)
    assert fit.r2[0] == pytest.approx(1.0, abs=1e-12)


def test_friction_standard_errors_are_calibrated(x64):
    """Over 200 noise seeds, (estimate - truth) / stderr has unit spread for each parameter."""
    robot = mo.point_mass(1.0)
    dt = 1e-3
    t = np.arange(2001) * dt
    qd = (0.4 * np.sin(2 * np.pi * 1.3 * t))[:, None]
    true = logs.FrictionModel(np.array([0.5]), np.array([0.8]), np.array([0.2]), np.zeros(1))
    rng = np.random.default_rng(7)
    z = []
    for _ in range(200):
        log = _point_mass_log(robot, true, qd, dt, noise=2e-3, rng=rng)
        fit = logs.identify_friction(log, robot, window=10)
        z.append([(getattr(fit.model, k) - getattr(true, k))[0] / getattr(fit.stderr, k)[0]
                  for k in ("viscous", "coulomb", "offset")])  # fmt: skip
    z = np.asarray(z)
    assert np.all(np.abs(z.mean(axis=0)) < 0.3)
    assert np.all((0.8 < z.std(axis=0)) & (z.std(axis=0) < 1.25)), z.std(axis=0)


def _swing(T=5001, dt=2e-3):
    t = np.arange(T) * dt
    return (0.8 * np.sin(2 * np.pi * 0.4 * t) + 0.1 * np.sin(2 * np.pi * 2.3 * t))[:, None], dt


def test_the_sign_width_is_identified_by_variable_projection(x64):
    """The issue's case: viscous 0.8, Coulomb 1.5, a smoothed sign of width 0.2 rad/s. With
    the default width (0.01) the fit is off and says its residual has structure; with
    v_c="identify" every parameter is back within 3 %, the width within 10 %, each within 4
    of its standard errors (Gauss-Newton's, in log v_c)."""
    robot = mo.point_mass(2.0)
    qd, dt = _swing()
    true = logs.FrictionModel(
        np.array([0.8]), np.array([1.5]), np.array([0.1]), np.zeros(1), v_c=0.2
    )
    log = _point_mass_log(robot, true, qd, dt, noise=1e-4, rng=np.random.default_rng(1))
    with pytest.warns(logs.FrictionMisfitWarning, match=r"joint\(s\) \['x'\].*v_c=\"identify\""):
        fixed = logs.identify_friction(log, robot, window=10)
    assert fixed.model.viscous[0] > 1.5 * 0.8  # the 2.4 against 0.8
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit = logs.identify_friction(log, robot, window=10, v_c="identify")
    assert fit.family == ("coulomb",)
    for k, rtol in (("viscous", 0.03), ("coulomb", 0.03), ("offset", 0.03), ("v_c", 0.1)):
        got, want, se = (
            getattr(fit.model, k)[0],
            np.ravel(getattr(true, k))[0],
            getattr(fit.stderr, k)[0],
        )
        assert abs(got - want) <= rtol * abs(want), (k, got, want)
        assert 0 < se and abs(got - want) <= 4 * se, (k, got, want, se)
    np.testing.assert_allclose(fit.model.v_c, 0.2, rtol=0.1)
    assert "v_c" in fit.table(["x"])


def test_the_friction_family_is_chosen_by_bic_and_a_shape_it_lacks_warns(x64):
    robot = mo.point_mass(2.0)
    qd, dt = _swing()
    rng = np.random.default_rng(3)
    viscous = logs.FrictionModel(np.array([0.8]), np.zeros(1), np.array([0.1]), np.zeros(1))
    fit = logs.identify_friction(
        _point_mass_log(robot, viscous, qd, dt, 1e-4, rng), robot, window=10, v_c="identify",
        stribeck=True,
    )  # fmt: skip
    assert fit.family == ("viscous",) and fit.model.coulomb[0] == 0 == fit.stderr.coulomb[0]
    np.testing.assert_allclose(fit.model.viscous, 0.8, rtol=0.01)
    # a Stribeck bump the fit is not allowed: the residual keeps it, and says so
    bump = logs.FrictionModel(
        np.array([0.8]), np.array([1.0]), np.array([0.1]), np.array([1.0]), v_c=0.02, v_s=0.1
    )
    log = _point_mass_log(robot, bump, qd, dt, 1e-4, rng)
    with pytest.warns(logs.FrictionMisfitWarning, match="has a shape the model lacks") as rec:
        logs.identify_friction(log, robot, window=10, v_c="identify")
    assert all("\n" not in str(w.message) for w in rec)
    # allowed, with the bump's width identified too (0.1 rad/s; the default v_s is 0.05)
    allowed = logs.identify_friction(log, robot, window=10, v_c="identify", stribeck=True)
    assert allowed.family == ("stribeck",)
    for k in ("viscous", "coulomb", "offset", "stribeck", "v_c", "v_s"):
        got, want = np.ravel(getattr(allowed.model, k)), np.ravel(getattr(bump, k))
        np.testing.assert_allclose(got, want, rtol=0.03, err_msg=k)
        se = np.ravel(getattr(allowed.stderr, k))
        assert np.all(se > 0) and np.all(np.abs(got - want) <= 4 * se), (k, got, want, se)
    with pytest.raises(ValueError, match="v_c must be a width in rad/s or 'identify'"):
        logs.identify_friction(log, robot, v_c="fit")


def test_identified_widths_per_joint_round_trip_through_friction_json(tmp_path):
    model = logs.FrictionModel(
        np.ones(2), np.ones(2), np.zeros(2), np.zeros(2), np.array([0.2, 0.05])
    )
    path = logs.save_friction(model, tmp_path / "friction.json", ["a", "b"])
    back = logs.load_friction(path, 2)
    np.testing.assert_array_equal(back.v_c, [0.2, 0.05])
    qd = np.linspace(-1, 1, 9)[:, None] * np.ones(2)
    np.testing.assert_array_equal(logs.friction_torque(back, qd), logs.friction_torque(model, qd))


def test_replay_refuses_bad_input_before_compute(sim, tmp_path, capsys):
    from importlib import resources

    from momobs_jax.apps.cli import main

    gains = str(resources.files("momobs_jax.studies") / "tuned" / "arm7_contact_impact.json")
    log = clean_log(sim).select(slice(0, 300))
    bag = logs.write_rosbag(log, tmp_path / "bag", topic="/franka/joint_states")
    base = ["--robot", "arm7", "--gains", gains, "--out", str(tmp_path / "o")]
    assert main(["replay", str(bag), "--topic", "/joint_states", *base]) == 2
    assert "no topic '/joint_states'; the bag's topics: /franka/joint_states" in (
        capsys.readouterr().err
    )
    csv = franka_csv(tmp_path / "p.csv", log)
    assert main(["replay", str(csv), *base]) == 2  # a CSV needs a layout
    assert "needs 'time'" in capsys.readouterr().err
    assert main(["replay", str(csv), "--preset", "franka", "--quiet", "2-3", *base]) == 2
    assert "--quiet: '2-3' is not START:END" in capsys.readouterr().err
    assert main(["replay", str(csv), "--preset", "franka", "--observer", "SOSM", *base]) == 2
    assert "holds ['SOSML', 'FO'] gains, not SOSM" in capsys.readouterr().err


def test_prepare_log_is_the_pipeline_in_one_call(sim, tmp_path, x64):
    """prepare_log gives what its steps give one by one (read, match, resample, the quiet mask
    without the bridged samples, friction identified on it), takes default_quiet without
    ranges, and raises LogErrors that name their input, their fixes in its own keywords."""
    log = clean_log(sim).select(np.r_[0:1200, 1202:N_SAMPLES])  # a 3 ms gap at 1.2 s
    csv = franka_csv(tmp_path / "panda.csv", log)
    got = logs.prepare_log(csv, sim.arm, preset="franka", gaps="interpolate",
                           quiet=[(0.0, 2.1)], friction="identify", v_c=0.02)  # fmt: skip
    res = logs.resample(logs.read_csv(csv, preset="franka", joints=sim.names), gaps="interpolate")
    np.testing.assert_array_equal(got.log.q, res.log.q)
    np.testing.assert_array_equal(got.t, res.log.t - res.log.t[0])
    assert got.dt == res.dt and got.report == res.report and got.velocities == "logged"
    quiet = logs.time_mask(got.t, [(0.0, 2.1)]) & ~res.filled
    assert res.filled.any() and np.array_equal(got.quiet, quiet) and got.ranges == [(0.0, 2.1)]
    fit = logs.identify_friction(res.log, sim.arm, mask=quiet, v_c=0.02)
    np.testing.assert_array_equal(got.friction.viscous, fit.model.viscous)
    assert got.fit is not None and got.notes == []
    plain = logs.prepare_log(csv, sim.arm, preset="franka", gaps="interpolate")
    assert (
        plain.ranges
        == logs.default_quiet(float(plain.t[-1]))
        == [(0.0, pytest.approx(0.6, abs=1e-3))]
    )
    assert logs.default_quiet(60.0) == [(0.0, 2.0)]  # at most 2 s
    assert plain.friction is None and plain.fit is None
    # the errors: the input each is about, the fix as prepare_log's keyword
    cases = [
        (dict(), "path", logs.Fix("gaps", "longest")),
        (dict(gaps="longest", quiet=[(0.0, 9.0)]), "quiet", logs.Fix("quiet")),
        (dict(gaps="longest", quiet=[(0.0, 0.1)], settle=0.1), "quiet", logs.Fix("settle")),
        (dict(gaps="longest", quiet=[(0.0, 0.05)], settle=0.0, friction="identify"),
         "friction", logs.Fix("quiet")),
        (dict(gaps="longest", friction=str(tmp_path / "none.json")), "friction", None),
    ]  # fmt: skip
    for kw, argument, fix in cases:
        with pytest.raises(logs.LogError) as err:
            logs.prepare_log(csv, sim.arm, preset="franka", **kw)
        assert err.value.argument == argument and "\n" not in str(err.value), (kw, err.value)
        assert fix is None or fix in err.value.fixes, (kw, err.value.fixes)
    assert "no friction model at" in str(err.value)


@pytest.mark.slow
def test_gains_tuned_on_a_log_with_injected_contacts(sim, x64):
    """The tuner's own optimiser on a LogProblem: after 40 steps the first-order gain has a
    lower exact loss on the log's noise and injected bumps than where it started (too slow)."""
    from momobs_jax.tuning.optimize import tune

    log = clean_log(sim)
    quiet = log.t < CONTACT[0] - 0.05
    fit = logs.identify_friction(log, sim.arm, mask=quiet, window=20, v_c=0.02)
    prob = tuning_batch(log, sim.arm, quiet=quiet, friction=fit.model, contacts=2, seed=2)
    start = mo.FirstOrderGains(K=jnp.full(7, 5.0))  # too slow for 50-300 ms bumps
    res = tune([start], prob.batch, prob.dt, prob.delta, steps=40, patience=40, progress=False)
    assert res.metrics_after["loss"] < 0.85 * res.metrics_before["loss"]
    hit = np.any(prob.tau_inj != 0, axis=(0, 1))  # joints with injected contacts
    assert np.all(np.asarray(res.gains.K)[hit] > 5.5)


def test_a_mappings_joints_are_matched_by_name_and_joints_names_only_unnamed(sim, tmp_path):
    log = clean_log(sim).select(slice(0, 200))
    path, mapping = named_csv(sim, tmp_path / "named.csv", log)
    got = logs.match_joints(logs.read_csv(path, mapping), sim.names)
    np.testing.assert_array_equal(got.q, log.q)
    np.testing.assert_array_equal(got.tau_ext_ref, log.tau_ext_ref)
    # the robot's names never relabel a mapping's columns: named ones pass name_joints as
    # they are, and joints= other than the mapping's is an error naming both
    assert logs.name_joints(logs.read_csv(path, mapping), sim.names).joints == tuple(
        sim.names[i] for i in ORDER
    )
    with pytest.raises(ValueError) as err:
        logs.read_csv(path, mapping, joints=sim.names)
    msg = str(err.value)
    assert f"joints={list(sim.names)} conflicts with" in msg
    assert f"joints = {[sim.names[i] for i in ORDER]}" in msg and "\n" not in msg
    same = logs.read_csv(path, mapping, joints=[sim.names[i] for i in ORDER])
    assert same.joints == got.joints or logs.match_joints(same, sim.names).joints == got.joints
    # a preset's columns carry no names: joints= (or name_joints) names them in order
    franka = franka_csv(tmp_path / "f.csv", log)
    plain = logs.read_csv(franka, preset="franka")
    assert logs.unnamed(plain)
    np.testing.assert_array_equal(logs.name_joints(plain, sim.names).q, log.q)
    with pytest.raises(ValueError, match=r"7 joint columns carry no names and the robot has 6"):
        logs.name_joints(plain, sim.names[:6])
    # a bag names its joints itself (JointState.name): joints= may only repeat them
    bag = logs.write_rosbag(got, tmp_path / "bag")
    assert logs.read_log(bag, joints=sim.names).joints == tuple(sim.names)
    with pytest.raises(ValueError, match=r"conflicts with the bag's own joint names"):
        logs.read_log(bag, joints=[sim.names[i] for i in ORDER])


def test_report_values_that_are_not_finite_become_null():
    from momobs_jax._atomic import with_nulls

    got, where = with_nulls({"a": [1.0, float("nan")], "b": {"c": (float("inf"), 2)}, "d": "x"})
    assert got == {"a": [1.0, None], "b": {"c": [None, 2]}, "d": "x"}
    assert where == ["a[1]", "b.c[0]"]


def test_broken_rosbags_are_one_line_naming_the_file(tmp_path, capsys):
    from importlib import resources

    from momobs_jax.apps.cli import main

    arm = mo.load_robot("arm7")
    q = np.tile(np.asarray(arm.mj_model.key_qpos[0]), (300, 1))
    log = logs.make_log(np.arange(300) * arm.dt, q, 0 * q, 0 * q, None, arm.joint_names)
    gains = str(resources.files("momobs_jax.studies") / "tuned" / "arm7_contact_impact.json")
    out = tmp_path / "o"
    for bag, file in bag_cases(log, tmp_path):
        with pytest.raises(ValueError) as err:
            logs.read_log(bag)
        assert str(err.value).startswith(f"{file}: ") and "\n" not in str(err.value), err.value
        assert main(["replay", str(bag), "--robot", "arm7", "--gains", gains,
                     "--out", str(out)]) == 2  # fmt: skip
        msg = capsys.readouterr().err
        assert len(msg.strip().splitlines()) == 1 and f"error: {file}: " in msg, msg
        assert "Traceback" not in msg and not out.exists()
    # stamps that never advance, a folder given for a file: named, and said what is expected
    still = logs.write_rosbag(log._replace(t=np.zeros(300)), tmp_path / "still")
    with pytest.raises(ValueError, match=rf"^{still}:/joint_states: time never advances"):
        logs.resample(logs.read_log(still))
    folder = tmp_path / "gdir"
    folder.mkdir()
    with pytest.raises(ValueError, match=r"gdir is a folder without metadata.yaml; expected a CSV"):
        logs.read_log(folder)
    with pytest.raises(ValueError, match=r"gdir is a folder; expected a CSV file"):
        logs.read_csv(folder, preset="franka")
    base = ["replay", str(still), "--robot", "arm7", "--out", str(out)]
    assert main([*base, "--gains", gains]) == 2
    assert f"error: {still}:/joint_states: time never advances" in capsys.readouterr().err
    assert main([*base, "--gains", str(folder)]) == 2
    assert "'" + str(folder) + "' is a folder; expected the gains.json file" in (
        capsys.readouterr().err
    )


def test_fixes_are_spelled_as_replays_flags(tmp_path, capsys):
    from importlib import resources

    from momobs_jax.apps.cli import main

    arm = mo.load_robot("arm7")
    t = np.arange(400) * arm.dt
    q = np.tile(np.asarray(arm.mj_model.key_qpos[0]), (400, 1))
    bad = q.copy()
    bad[7, 2] = np.nan
    with pytest.raises(logs.LogError) as err:  # the library says its keyword
        logs.make_log(t, bad, 0 * q, 0 * q, None, arm.joint_names)
    assert "pass nan='skip' to drop them" in str(err.value)
    assert err.value.fixes == (logs.Fix("nan", "skip"),)
    csv = tmp_path / "nan.csv"
    cols = ["time"] + [f"state.q[{i}]" for i in range(7)] + [f"state.tau_J[{i}]" for i in range(7)]
    np.savetxt(csv, np.c_[t * 1e3, bad, 0 * q], delimiter=",", header=",".join(cols),
               comments="", fmt="%.17g")  # fmt: skip
    gains = str(resources.files("momobs_jax.studies") / "tuned" / "arm7_contact_impact.json")
    argv = ["replay", str(csv), "--preset", "franka", "--robot", "arm7", "--gains", gains,
            "--out", str(tmp_path / "o")]  # fmt: skip
    assert main(argv) == 2
    msg = capsys.readouterr().err
    assert "pass --nan skip to drop them" in msg and "nan='skip'" not in msg
    gap = logs.make_log(np.r_[t[:200], t[250:]], np.r_[q[:200], q[250:]], None,
                        np.r_[q[:200], q[250:]], None, arm.joint_names)  # fmt: skip
    bag = logs.write_rosbag(gap, tmp_path / "gap")
    assert main(["replay", str(bag), *argv[4:]]) == 2
    msg = capsys.readouterr().err
    assert "pass --gaps longest to keep" in msg and "or --gaps interpolate" in msg


def test_units_checked_against_the_robots_joint_ranges(sim, tmp_path):
    log = clean_log(sim)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert logs.check_units(log, sim.arm) == []  # rad, within arm7's ranges
    # a small motion (+-8 deg) about a pose near 0 (joint4 at its upper limit, -4 deg),
    # logged in degrees (velocities too, so the velocity check cannot see it): below two
    # turns on every joint, so the old check alone did not see it either
    rest = np.where(np.arange(7) == 3, -0.07, 0.0)
    q = rest + np.radians(8.0) * np.sin(2 * np.pi * 0.5 * log.t)[:, None]
    small = logs.make_log(log.t, np.degrees(q), np.degrees(np.gradient(q, log.t, axis=0)),
                          log.tau, None, sim.names, "small.csv")  # fmt: skip
    assert np.abs(small.q).max() < 4 * np.pi and logs.check_units(small) == []  # the old test
    with pytest.warns(logs.LogWarning) as w:
        msgs = logs.check_units(small, sim.arm)
    hinge, ranges = logs.joint_ranges(sim.arm)
    assert hinge.all() and np.all(np.isfinite(ranges))
    named = {m.split("'")[1] for m in msgs}
    assert {"joint1", "joint4", "joint6"} <= named  # joint1: 0 +- 8 deg outside +-2.9 rad
    j1 = next(m for m in msgs if m.startswith("joint 'joint1'"))
    assert "within it in degrees" in j1 and "q_scale = 0.017453292519943295" in j1
    assert all("small.csv" in str(x.message) for x in w)
    # a CSV mapping's q_scale converts them: nothing to warn about then
    cols = ["t"] + [f"q{i}" for i in range(7)] + [f"dq{i}" for i in range(7)]
    cols += [f"tau{i}" for i in range(7)]
    path = tmp_path / "deg.csv"
    np.savetxt(path, np.c_[small.t, small.q, small.qd, small.tau], delimiter=",",
               header=",".join(cols), comments="", fmt="%.17g")  # fmt: skip
    m = {"time": "t", "q": "q{i}", "qd": "dq{i}", "tau": "tau{i}", "joints": list(sim.names)}
    scaled = logs.read_csv(path, {**m, "q_scale": np.pi / 180, "qd_scale": np.pi / 180})
    np.testing.assert_allclose(scaled.q, q, rtol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert logs.check_units(scaled, sim.arm) == []
    with pytest.raises(ValueError, match=r"mapping: q_scale must be a finite number other than 0"):
        logs.read_csv(path, {**m, "q_scale": 0})
    # far outside the range and not degrees either (a column in mm): said so
    far = log._replace(q=log.q * np.where(np.arange(7) == 1, 1e3, 1.0), qd=None)
    with pytest.warns(logs.LogWarning):
        (msg,) = logs.check_units(far, sim.arm)
    assert msg.startswith("joint 'joint2'") and "another unit" in msg


def _replay_argv(csv, gains, out, *extra):
    return ["replay", str(csv), "--robot", "arm7", "--gains", str(gains), "--out", str(out),
            "--quiet", "0:2.1", *extra]  # fmt: skip


@pytest.fixture(scope="module")
def set1_gains(tmp_path_factory):
    import json

    gains = tmp_path_factory.mktemp("gains") / "gains.json"
    set1 = {"S1": 80.0, "T1": 17.9, "S2": 1600.0, "T2": 80.0}
    gains.write_text(json.dumps({"observer": "SOSML", "joints": 7,
                                 **{k: [v] * 7 for k, v in set1.items()}}))  # fmt: skip
    return gains


@pytest.mark.slow
def test_replay_of_a_named_csv_reports_the_contact_on_the_right_joint(sim, set1_gains, tmp_path):
    """A CSV whose columns are in another order than the robot's, named in its mapping:
    replay's report is the one of the same log with the columns in the robot's order."""
    import json

    from momobs_jax.apps.cli import main

    log = clean_log(sim)
    path, mapping = named_csv(sim, tmp_path / "named.csv", log)
    franka = franka_csv(tmp_path / "panda.csv", log)
    assert main(_replay_argv(path, set1_gains, tmp_path / "a", "--mapping", str(mapping))) == 0
    assert main(_replay_argv(franka, set1_gains, tmp_path / "b", "--preset", "franka")) == 0
    a, b = (json.loads((tmp_path / k / "report.json").read_text()) for k in "ab")
    np.testing.assert_allclose(a["thresholds_Nm"], b["thresholds_Nm"], rtol=1e-9)
    assert [d["joint"] for d in a["detections"]] == [d["joint"] for d in b["detections"]]
    (contact,) = a["contacts"]
    big = np.argmax(np.abs(sim.run.tau_wrench).max(axis=0))
    assert contact["first_joint"] == sim.names[big] == b["contacts"][0]["first_joint"]
    assert CONTACT[0] < contact["start_s"] < CONTACT[0] + 0.15


@pytest.mark.slow
def test_replay_writes_null_for_an_undefined_correlation_and_its_outputs_as_one_set(
    sim, set1_gains, tmp_path, monkeypatch
):
    import json

    from momobs_jax.apps import replay as replay_app
    from momobs_jax.apps.cli import main

    log = clean_log(sim)
    ref = log.tau_ext_ref.copy()
    ref[:, 2] = 0.0  # the log's own estimate is constant on joint3
    csv = franka_csv(tmp_path / "panda.csv", log._replace(tau_ext_ref=ref))
    out = tmp_path / "out"
    assert main(_replay_argv(csv, set1_gains, out, "--preset", "franka")) == 0
    text = (out / "report.json").read_text()
    rep = json.loads(text)  # strict JSON: json.loads takes NaN, so look for it too
    assert "NaN" not in text and "Infinity" not in text
    corr = rep["comparison_with_log_estimate"]["correlation"]
    assert corr[2] is None and all(c is not None for i, c in enumerate(corr) if i != 2)
    assert any("undefined (null in report.json)" in n and "'joint3'" in n for n in rep["notes"])
    assert "| undefined |" in (out / "report.md").read_text()
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {"report.json", "report.md", "estimates.png"} <= set(before)

    # a run that fails half-way (its figures and report.json written, report.md not) leaves
    # every file of the previous run byte for byte, and no temporary file behind
    def boom(*args, **kwargs):
        raise RuntimeError("injected failure while writing report.md")

    monkeypatch.setattr(replay_app, "_markdown", boom)
    with pytest.raises(RuntimeError, match="injected failure"):
        main(_replay_argv(csv, set1_gains, out, "--preset", "franka", "--margin", "3"))
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # ... and so does one that fails in its second figure (friction identified)
    monkeypatch.undo()
    monkeypatch.setattr(replay_app, "plot_friction", boom)
    with pytest.raises(RuntimeError, match="injected failure"):
        main(_replay_argv(csv, set1_gains, out, "--preset", "franka", "--friction", "identify"))
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    fresh = tmp_path / "fresh"  # a folder the failed run made is not left behind
    with pytest.raises(RuntimeError, match="injected failure"):
        main(_replay_argv(csv, set1_gains, fresh, "--preset", "franka", "--friction", "identify"))
    assert not fresh.exists()


def test_a_log_in_another_joint_order_or_without_velocities_is_refused(sim):
    """Every step that needs the robot's joint order (and velocities) refuses another order
    and a log without velocities, each in one line naming the step and the fix."""
    log = clean_log(sim)
    swapped = log._replace(joints=tuple(log.joints[i] for i in ORDER))
    steps = {
        "observer_inputs": lambda lg: logs.observer_inputs(lg, sim.arm),
        "identify_friction": lambda lg: logs.identify_friction(lg, sim.arm),
        "tuning_batch": lambda lg: tuning_batch(lg, sim.arm, quiet=[(0.0, 2.0)]),
    }
    for what, step in steps.items():
        with pytest.raises(ValueError, match=rf"^{what}: the log's joints .* \(match_joints\)$"):
            step(swapped)
        with pytest.raises(ValueError, match=rf"^{what} needs velocities; derive them first"):
            step(log._replace(qd=None))
    with pytest.raises(ValueError, match=r"^check_units: the log's joints"):
        logs.check_units(swapped, sim.arm)
