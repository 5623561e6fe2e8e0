"""``momobs tune`` on a robot log (a ``[log]`` table, docs/logs.md "Tuning on a log").

The log is the simulated arm7 log of ``tests/robot_log.py`` (the ``sim`` fixture and the
writers the log tests use): friction, offsets, noise and a 25 N push from 2.2 to 2.6 s,
written as libfranka's ``logToCSV`` writes it. The checks are independent of the command:
the stored certificate checked in exact rational arithmetic (``tests/cases.py``), the loss
re-evaluated through the library on the same problem, the false alarms counted on an
observer run made here.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from cases import exact_proof
from robot_log import CONTACT, ORDER, TRUE_FRICTION, bag_cases, clean_log, franka_csv, named_csv

import momobs_jax as mo
from momobs_jax import logs
from momobs_jax.apps.cli import main
from momobs_jax.tuning.config import ConfigError, load_config
from momobs_jax.tuning.log_problem import tuning_batch

QUIET = (0.0, 2.1)  # s: contact-free (the push starts at 2.2 s)
RATE = 0.01


def _tight(x, thr) -> np.ndarray:
    """Per joint: at the largest sample of ``x`` (N, n) below ``thr`` by more than its
    rounding margin (1e-5 relative; thresholds_for_rate's is 8 ulps), more than RATE of the
    samples would count as alarms (no threshold lower than that meets the rate)."""
    below = np.where(x <= thr * (1 - 1e-5), x, -np.inf).max(axis=0)
    return (x >= below).mean(axis=0) > RATE


def _write_config(tmp_path, log_table: str, extra: str = "") -> str:
    cfg = tmp_path / "tune_log.toml"
    cfg.write_text(f"[log]\n{log_table}\n{extra}")
    return str(cfg)


def _log_files(sim, tmp_path):  # noqa: F811
    """The arm7 log as a franka CSV, and the friction identified on its quiet stretch."""
    log = clean_log(sim)
    csv = franka_csv(tmp_path / "panda.csv", log)
    quiet = logs.time_mask(log.t, [QUIET])
    fit = logs.identify_friction(log, sim.arm, mask=quiet, window=20, v_c=0.02)
    logs.save_friction(fit.model, tmp_path / "friction.json", sim.names)
    return csv


@pytest.mark.slow
def test_momobs_tune_on_a_log_writes_gains_and_thresholds(sim, tmp_path):  # noqa: F811
    from momobs_jax.export.deploy import load_deployment
    from momobs_jax.tuning.loss import LossWeights, evaluate

    _log_files(sim, tmp_path)
    table = (
        'path = "panda.csv"\nformat = "franka"\nrobot = "arm7"\nfriction = "friction.json"\n'
        f"quiet = [[{QUIET[0]}, {QUIET[1]}]]\ncontacts = 2\nseed = 1\n"
        f"false_alarm_rate = {RATE}\n"
    )
    extra = (
        '[observer]\nkind = "SOSML"\nsafety = [1.3]\ncompare_fo = true\n'
        "[optimizer]\nsteps = 6\npatience = 6\nlearning_rate = 0.1\n"
    )
    cfg = _write_config(tmp_path, table, extra)
    out = tmp_path / "out"
    assert main(["tune", cfg, "--out", str(out), "--quiet"]) == 0
    gains, meta = mo.load_gains(out / "gains.json", sim.arm)
    data = json.loads((out / "gains.json").read_text())
    assert meta["observer"] == "SOSML" and data["dt"] == pytest.approx(sim.arm.dt)
    assert data["joint_names"] == list(sim.names) and data["robot"] == "arm7"

    # the certificate of the tuned gains at the file's delta, checked joint by joint in exact
    # rational arithmetic from the stored matrices (independent of the float64 check)
    d = data["delta"]
    assert all(x == 0 for k in ("d1", "d3", "d4") for x in d[k])
    d2 = np.asarray(d["d2"])
    cert = data["certificate"]
    assert np.all(d2 > 0) and all(cert["ok"])
    for j in range(7):
        gj = mo.SOSMLGains(*(float(np.asarray(x)[j]) for x in gains))
        dj = tuple(float(d[k][j]) for k in ("d1", "d2", "d3", "d4"))
        assert exact_proof(gj, dj, np.asarray(cert["P"][j]), np.asarray(cert["tau"][j])), j

    # the loss went down from the feasible starts (the paper's set 1, outside Theorem 1's
    # set, is not one): the tuned gains re-evaluated on the same log problem
    log = logs.read_csv(tmp_path / "panda.csv", preset="franka", joints=sim.names)
    log = logs.resample(log).log
    quiet = logs.time_mask(log.t - log.t[0], [QUIET])
    friction = logs.load_friction(tmp_path / "friction.json", 7)
    prob = tuning_batch(log, sim.arm, quiet=quiet, friction=friction, contacts=2, seed=1)
    weights = LossWeights(1.0, 0.0, 3.0)  # the config's [loss] defaults
    after = evaluate(gains, prob.batch, prob.dt, weights)["loss"]
    assert after == pytest.approx(data["loss_after"], rel=1e-3)
    assert after < min(data["start_losses"])

    # the thresholds: at most RATE false alarms on the quiet stretch after settling (counted
    # here, on an observer run made here), and tight: at the quiet sample just below it
    # (beyond rounding), each joint would pass more than RATE
    est = mo.observe(gains, logs.observer_inputs(logs.compensate(log, friction), sim.arm),
                     prob.dt)  # fmt: skip
    tau_hat = np.asarray(est.tau_ext, np.float64)
    t = log.t - log.t[0]
    calib = quiet & (t >= 0.2)
    thr = np.asarray(data["thresholds"])
    assert thr.shape == (7,) and np.all(thr > 0)
    rate = (np.abs(tau_hat[calib]) > thr).mean(axis=0)
    assert np.all(rate <= RATE), rate
    assert np.all(_tight(np.abs(tau_hat[calib]), thr))
    # the tuned first-order gain has thresholds of its own, for the same rate
    fo, _ = mo.load_gains(out / "gains.json", sim.arm, observer="FO")
    inputs = logs.observer_inputs(logs.compensate(log, friction), sim.arm)
    fo_hat = np.abs(np.asarray(mo.observe(fo, inputs, prob.dt).tau_ext, np.float64))
    fo_thr = np.asarray(data["first_order"]["thresholds"])
    assert np.all((fo_hat[calib] > fo_thr).mean(axis=0) <= RATE)
    assert np.all(_tight(fo_hat[calib], fo_thr))
    push = (t >= CONTACT[0]) & (t < CONTACT[1])
    assert np.any(np.abs(tau_hat[push]) > thr)  # the real push is detected at them
    # momobs export reads them from the gains file
    dep = load_deployment(out / "gains.json", robot=sim.arm)
    np.testing.assert_array_equal(dep.thresholds, thr)
    dep_fo = load_deployment(out / "gains.json", robot=sim.arm, observer="FO")
    np.testing.assert_array_equal(dep_fo.thresholds, fo_thr)  # the FO's own, not SOSML's
    assert dep.dt == pytest.approx(sim.arm.dt)


def _small_csv(tmp_path, seconds=1.0):
    """A short arm7 log at rest (its key pose, gravity torques), as a franka CSV."""
    arm = mo.load_robot("arm7")
    T = int(seconds / arm.dt)
    q = np.tile(np.asarray(arm.mj_model.key_qpos[0]), (T, 1))
    log = logs.make_log(np.arange(T) * arm.dt, q, 0 * q, 0 * q, 0 * q, arm.joint_names)
    return logs.write_csv(log, tmp_path / "rest.csv", "franka")


def test_log_config_errors_name_the_key(tmp_path, capsys):
    _small_csv(tmp_path)
    good = 'path = "rest.csv"\nformat = "franka"\nrobot = "arm7"\n'
    cases = [
        ('path = "missing.csv"\nformat = "franka"\nrobot = "arm7"\n', "",
         r"\[log\] path = 'missing.csv': no such file"),
        (good, "[[scenarios]]\nname = 'hit'\ntype = 'impact'\n",
         r"\[log\] and \[\[scenarios\]\] exclude each other"),
        (good, "[problem]\nseeds = 2\n", r"\[problem\] does not apply with \[log\]"),
        (good + "false_alarm_rate = 1.0\n", "", r"\[log\] false_alarm_rate must be .*< 1"),
        (good + "false_alarm_rate = 0\n", "", r"\[log\] false_alarm_rate must be .*> 0"),
        (good + "quiet = [[0.5, 0.2]]\n", "", r"\[log\] quiet\[0\] = \[0.5, 0.2\] needs start"),
        (good + "quiet = [0.5, 0.2]\n", "", r"\[log\] quiet\[0\] must be a \[start, end\] pair"),
        (good + "amplitude = [5.0]\n", "", r"\[log\] amplitude must be \[low, high\]"),
        ('path = "rest.csv"\nrobot = "arm7"\n', "", r"is a CSV: give mapping"),
        (good + "topic = '/joint_states'\n", "", r"\[log\] topic applies to rosbag2"),
        ('path = "rest.csv"\nformat = "franka"\n', "", r"\[log\] needs robot"),
    ]  # fmt: skip
    for table, extra, match in cases:
        with pytest.raises(ConfigError, match=match) as err:
            load_config(_write_config(tmp_path, table, extra))
        assert "\n" not in str(err.value)
    cfg = load_config(_write_config(tmp_path, good))
    assert cfg.log.format == "franka" and cfg.log.path == str((tmp_path / "rest.csv").resolve())
    assert "problem" not in cfg.as_dict() and cfg.as_dict()["log"]["false_alarm_rate"] == 1e-3
    # --out resumes the same run on the same log, and refuses it once the log has changed
    from momobs_jax.tuning.storage import prepare_out

    prepare_out(tmp_path / "run", cfg)
    prepare_out(tmp_path / "run", cfg)
    csv = tmp_path / "rest.csv"
    csv.write_bytes(csv.read_bytes() + b"\n")  # any byte of the log
    with pytest.raises(ConfigError, match="holds another tuning run"):
        prepare_out(tmp_path / "run", cfg)
    # a quiet range beyond the log's 1 s: refused by the command before any compute, and
    # nothing written to --out
    bad = _write_config(tmp_path, good + "quiet = [[0.2, 0.5], [0.6, 4.0]]\n")
    out = tmp_path / "o"
    assert main(["tune", bad, "--out", str(out)]) == 2
    msg = capsys.readouterr().err
    assert "[log] quiet[1] = [0.6, 4] s lies outside the log (0 to 0.999 s" in msg
    assert len(msg.strip().splitlines()) == 1 and not out.exists()


def test_thresholds_survive_rounding_of_a_rerun():
    """Calibrated at the boundary sample itself, a threshold is passed by a rerun whose
    estimates are one float32 ulp larger (a chattering observer's rerun can be); set midway
    (and 8 ulps above), it is not: at most the rate, on both runs."""
    rng = np.random.default_rng(0)
    x = np.round(np.abs(rng.normal(0, 1, (2000, 2))), 2).astype(np.float32)  # many ties
    mask = np.ones(2000, bool)
    thr = logs.thresholds_for_rate(x, mask, RATE)
    for est in (x, np.nextafter(x, np.float32(np.inf))):
        assert np.all((est > thr.astype(np.float32)).mean(axis=0) <= RATE)
    assert np.all((x > thr).mean(axis=0) >= RATE / 2)


@pytest.mark.slow  # 13 s, and 7 s for the arm7 log
def test_log_table_reads_csv_and_rosbag_alike_and_identifies_friction(sim, tmp_path):  # noqa: F811
    """``friction = "identify"`` fits the simulated friction on the quiet stretch (within 10 %
    of the simulated values); a rosbag2 of the same log, format found from the folder, gives
    the same samples; without ``quiet``, replay's default (first 20 %, at most 2 s)."""
    from momobs_jax.tuning.log_problem import read_config_log

    log = clean_log(sim)
    franka_csv(tmp_path / "panda.csv", log)
    logs.write_rosbag(log, tmp_path / "bag", topic="/joint_states")
    common = f'robot = "arm7"\nquiet = [[{QUIET[0]}, {QUIET[1]}]]\n'
    csv = load_config(_write_config(tmp_path, 'path = "panda.csv"\nformat = "franka"\n'
                                    + common + 'friction = "identify"\nv_c = 0.02\n'))  # fmt: skip
    got = read_config_log(csv)
    assert got.fit is not None and got.ranges == [QUIET]
    for key in ("viscous", "coulomb", "offset"):
        np.testing.assert_allclose(getattr(got.friction, key), TRUE_FRICTION[key], rtol=0.1)
    bag = load_config(_write_config(tmp_path, 'path = "bag"\n' + common))
    assert bag.log.format == "rosbag"
    from_bag = read_config_log(bag)
    np.testing.assert_allclose(from_bag.log.q, got.log.q, atol=1e-12)
    np.testing.assert_allclose(from_bag.log.tau, got.log.tau, atol=1e-12)
    assert np.array_equal(from_bag.quiet, got.quiet) and from_bag.friction is None
    plain = load_config(_write_config(tmp_path, 'path = "bag"\nrobot = "arm7"\n'))
    assert read_config_log(plain).ranges == [(0.0, pytest.approx(0.2 * log.t[-1]))]


def test_log_table_matches_a_mappings_joints_by_name(sim, tmp_path):  # noqa: F811
    """A CSV whose columns are in another order than the robot's, named in its mapping: the
    tuner's log is the one read without joints= and matched by name (the contact on the
    joint it loads), the same as the in-order franka CSV's."""
    from momobs_jax.tuning.log_problem import read_config_log

    log = clean_log(sim)
    path, mapping = named_csv(sim, tmp_path / "named.csv", log)
    franka_csv(tmp_path / "panda.csv", log)
    common = f'robot = "arm7"\nquiet = [[{QUIET[0]}, {QUIET[1]}]]\n'
    named = read_config_log(load_config(_write_config(
        tmp_path, f'path = "named.csv"\nmapping = "{mapping.name}"\n' + common)))  # fmt: skip
    truth = logs.match_joints(logs.read_csv(path, mapping), sim.names)  # no joints=
    inorder = read_config_log(load_config(_write_config(
        tmp_path, 'path = "panda.csv"\nformat = "franka"\n' + common)))  # fmt: skip
    for got in (named, inorder):
        np.testing.assert_allclose(got.log.tau_ext_ref, logs.resample(truth).log.tau_ext_ref,
                                   atol=1e-12)  # fmt: skip
    big = np.argmax(np.abs(sim.run.tau_wrench).max(axis=0))  # the joint the push loads most
    assert np.argmax(np.abs(named.log.tau_ext_ref).max(axis=0)) == big
    assert named.log.joints == tuple(sim.names) and ORDER[0] != 0


def test_broken_logs_in_tune_are_one_line_naming_the_file_and_the_log_key(tmp_path, capsys):
    arm = mo.load_robot("arm7")
    T = 400
    t = np.arange(T) * arm.dt
    q = np.tile(np.asarray(arm.mj_model.key_qpos[0]), (T, 1))
    log = logs.make_log(t, q, 0 * q, 0 * q, None, arm.joint_names)
    out = tmp_path / "o"
    for bag, file in bag_cases(log, tmp_path):
        cfg = _write_config(tmp_path, f'path = "{bag.name}"\nrobot = "arm7"\n')
        assert main(["tune", cfg, "--out", str(out)]) == 2
        msg = capsys.readouterr().err
        assert len(msg.strip().splitlines()) == 1 and f"[log] path: {file}: " in msg, msg
        assert "Traceback" not in msg and not out.exists()
    # the fixes a log's errors name are [log] keys, never replay's flags
    bad = q.copy()
    bad[7, 2] = np.nan
    cols = ["time"] + [f"state.q[{i}]" for i in range(7)] + [f"state.tau_J[{i}]" for i in range(7)]
    np.savetxt(tmp_path / "nan.csv", np.c_[t * 1e3, bad, 0 * q], delimiter=",",
               header=",".join(cols), comments="", fmt="%.17g")  # fmt: skip
    gap = log.select(np.r_[0:200, 250:T])
    logs.write_rosbag(gap, tmp_path / "gap")
    for table, fix in [
        ('path = "nan.csv"\nformat = "franka"\n', "pass [log] nan = 'skip' to drop them"),
        ('path = "gap"\n', "pass [log] gaps = 'longest' to keep the longest stretch without "
         "one, or [log] gaps = 'interpolate' to bridge them"),
        ('path = "gap"\ngaps = "longest"\nquiet = [[0.0, 0.1]]\nsettle = 0.0\n'
         'friction = "identify"\n',
         "for the friction fit; need at least 6: give a longer contact-free stretch ([log] "
         "quiet) or a shorter window"),
    ]:  # fmt: skip
        assert main(["tune", _write_config(tmp_path, table + 'robot = "arm7"\n'),
                     "--out", str(out)]) == 2  # fmt: skip
        msg = capsys.readouterr().err
        assert fix in msg and "--" not in msg and len(msg.strip().splitlines()) == 1, msg
    folder = tmp_path / "gdir"
    folder.mkdir()
    with pytest.raises(ConfigError, match=r"gdir is a folder without metadata.yaml; expected a"):
        load_config(_write_config(tmp_path, 'path = "gdir"\nrobot = "arm7"\n'))


def test_log_table_warns_of_a_log_in_degrees(tmp_path):
    """+-8 deg about a pose near 0 (joint4 at its limit), positions in degrees: the tuner's
    notes name the joints, and the mapping key that converts them."""
    from momobs_jax.tuning.log_problem import read_config_log

    arm = mo.load_robot("arm7")
    T = 2000
    t = np.arange(T) * arm.dt
    q = np.where(np.arange(7) == 3, -0.07, 0.0) + np.radians(8) * np.sin(2 * np.pi * t)[:, None]
    cols = ["t"] + [f"q{i}" for i in range(7)] + [f"tau{i}" for i in range(7)]
    np.savetxt(tmp_path / "deg.csv", np.c_[t, np.degrees(q), 0 * q], delimiter=",",
               header=",".join(cols), comments="", fmt="%.17g")  # fmt: skip
    (tmp_path / "deg.toml").write_text('time = "t"\nq = "q{i}"\ntau = "tau{i}"\n')
    table = 'path = "deg.csv"\nmapping = "deg.toml"\nrobot = "arm7"\n'
    notes = read_config_log(load_config(_write_config(tmp_path, table))).notes
    j1 = [n for n in notes if "joint 'joint1'" in n]
    assert len(j1) == 1 and "within it in degrees" in j1[0] and "q_scale" in j1[0]
    (tmp_path / "deg.toml").write_text(
        'time = "t"\nq = "q{i}"\ntau = "tau{i}"\nq_scale = 0.017453292519943295\n'
    )
    assert read_config_log(load_config(_write_config(tmp_path, table))).notes == []
