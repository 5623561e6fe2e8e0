"""``momobs replay --identify friction,payload,offsets``: a CSV of a log whose momentum
balance is exact for arm7 with a payload, friction and offsets (tests/logs/test_payload.py's
builder, MuJoCo C's terms): the report's payload and friction are the simulated ones, the
compensated estimate is ~0, and bad values are one line naming the flag."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "logs"))
from test_payload import COM, FRICTION, MASS, _exact_log, _plant  # noqa: E402

import momobs_jax as mo  # noqa: E402


def _csv(log, path: Path) -> tuple[Path, Path]:
    cols = ["t"] + [f"{k}{i}" for k in ("q", "qd", "tau") for i in range(7)]
    body = np.concatenate([log.t[:, None], log.q, log.qd, log.tau], axis=1)
    np.savetxt(path, body, delimiter=",", header=",".join(cols), comments="", fmt="%.17g")
    mapping = path.with_suffix(".toml")
    names = ", ".join(f'"{n}"' for n in log.joints)
    mapping.write_text(
        f'[csv]\ntime = "t"\nq = "q{{i}}"\nqd = "qd{{i}}"\ntau = "tau{{i}}"\njoints = [{names}]\n'
    )
    return path, mapping


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    import jax

    root = tmp_path_factory.mktemp("replay_identify")
    with jax.enable_x64(True):
        arm = mo.load_robot("arm7")
        moving = _csv(_exact_log(arm, _plant(arm)), root / "moving.csv")
        still = _csv(_exact_log(arm, _plant(arm), noise=1e-4, still=True), root / "still.csv")
    gains = root / "gains.json"
    gains.write_text(json.dumps({"observer": "FO", "joints": 7, "K": [25.0] * 7}))
    return moving, still, gains


def _argv(csv, gains, out, *extra):
    path, mapping = csv
    return ["replay", str(path), "--mapping", str(mapping), "--robot", "arm7", "--gains",
            str(gains), "--out", str(out), "--quiet", "0:2.4", *extra]  # fmt: skip


@pytest.mark.slow
def test_replay_identifies_the_payload_friction_and_offsets(files, tmp_path):
    from momobs_jax.apps.cli import main

    moving, _, gains = files
    out = tmp_path / "r"
    argv = _argv(moving, gains, out, "--identify", "friction,payload", "--v-c", "0.05")
    assert main(argv) == 0
    r = json.loads((out / "report.json").read_text())
    assert r["payload"]["body"] == "link7"
    assert r["payload"]["mass_kg"] == pytest.approx(MASS, rel=1e-4)
    np.testing.assert_allclose(r["payload"]["com_m"], COM, atol=1e-5)
    assert r["payload"]["stderr"]["mass_kg"] >= 0
    for k in ("viscous", "coulomb", "offset"):
        np.testing.assert_allclose(r["friction"][k], getattr(FRICTION, k), atol=1e-3)
    # compensated for all three, the observer's estimate is round-off (before: the payload's
    # gravity, newtons-metres)
    assert max(r["noise_std_Nm"]) < 1e-3
    md = (out / "report.md").read_text()
    assert "## Payload on `link7` (identified)" in md and "| mass [kg] | 1.5" in md
    assert (out / "friction.json").is_file()


def test_replay_refuses_bad_identify_values_in_one_line(files, tmp_path, capsys):
    from momobs_jax.apps.cli import main

    moving, still, gains = files
    out = tmp_path / "o"
    with pytest.raises(SystemExit):
        main(_argv(moving, gains, out, "--identify", "friction,bias"))
    err = capsys.readouterr().err
    assert "--identify: 'friction,bias': unknown item(s) ['bias']" in err
    with pytest.raises(SystemExit):
        main(_argv(moving, gains, out, "--v-c", "0"))
    assert "give a width in rad/s > 0, or 'identify'" in capsys.readouterr().err
    assert main(_argv(moving, gains, out, "--identify", "payload", "--payload-body", "tool")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--payload-body 'tool': arm7 has no body 'tool'" in err[0]
    assert main(_argv(still, gains, out, "--identify", "payload,offsets")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "too little motion to identify a payload on 'link7'" in err[0]
    assert "--quiet" in err[0]
    assert not out.exists()
    # prepare_log's own checks, for the library's callers (momobs tune's [log] too)
    from momobs_jax import logs

    arm = mo.load_robot("arm7")
    for kw, argument, text in (
        (dict(identify=["bias"]), "identify", "unknown item(s) ['bias']"),
        (dict(identify="friction", friction="f.json"), "identify", "not both"),
        (dict(identify="payload", payload_body="tool"), "payload_body", "no body 'tool'"),
    ):
        with pytest.raises(logs.LogError, match=re.escape(text)) as err:
            logs.prepare_log(moving[0], arm, mapping=moving[1], quiet=[(0.0, 2.4)], **kw)
        assert err.value.argument == argument


@pytest.mark.slow
def test_replay_identifies_offsets_alone_on_a_log_holding_still(files, tmp_path):
    """Holding still, the offsets are the sensor's plus the payload's gravity torque, which
    the model lacks: FRICTION.offset - (qfrc_bias with the payload - without), MuJoCo C."""
    import jax
    import mujoco

    from momobs_jax.apps.cli import main

    _, still, gains = files
    out = tmp_path / "s"
    assert main(_argv(still, gains, out, "--identify", "offsets")) == 0
    r = json.loads((out / "report.json").read_text())
    with jax.enable_x64(True):
        arm = mo.load_robot("arm7")
        plant = _plant(arm)
    bias = []
    for m in (arm.mj_model, plant.mj_model):
        d = mujoco.MjData(m)
        d.qpos[:] = arm.mj_model.key_qpos[0] + 0.6 * np.sin(np.linspace(0, 2, 7))
        mujoco.mj_forward(m, d)
        bias.append(d.qfrc_bias.copy())
    want = FRICTION.offset - (bias[1] - bias[0])
    got = np.asarray(r["offsets_fit"]["offset_Nm"])
    se = np.asarray(r["offsets_fit"]["stderr_Nm"])
    assert np.all(np.abs(got - want) < 4 * se + 1e-9), (got - want, se)
    md = (out / "report.md").read_text()
    assert "## Offsets (identified alone)" in md and "friction none, offsets identified." in md
    assert r["friction"]["viscous"] == [0.0] * 7


@pytest.mark.slow
def test_replay_state_thresholds_are_calibrated_and_exported(files, tmp_path, capsys):
    """``--thresholds state --rate A`` on the payload log (not compensated: the payload's
    torque is the model error): the rule's alarms on the quiet stretch are at most A, its
    calibration.json deploys (load_deployment, the JSON export), and without --rate it is
    refused in one line."""
    from momobs_jax import detection
    from momobs_jax.apps.cli import build_parser, main
    from momobs_jax.apps.replay import replay_estimates
    from momobs_jax.export import load_deployment, to_dict

    moving, _, gains = files
    out = tmp_path / "st"
    assert main(_argv(moving, gains, out, "--thresholds", "state")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--thresholds state needs --rate" in err[0]
    argv = _argv(moving, gains, out, "--thresholds", "state", "--rate", "0.01")
    assert main(argv) == 0
    r = json.loads((out / "report.json").read_text())
    assert "split conformal" in r["thresholds_from"] and r["state_thresholds"] is not None
    cal_file = out / "calibration.json"
    dep = load_deployment(str(gains), robot=mo.load_robot("arm7"), calibration=cal_file)
    rule = dep.state_thresholds
    assert rule is not None and np.array_equal(dep.thresholds, r["thresholds_Nm"])
    assert to_dict(dep)["state_thresholds"]["qdd_cutoff"] == rule.qdd_cutoff
    # the exported rule on replay's own estimates: within the rate on the quiet stretch
    est = replay_estimates(build_parser().parse_args(argv))
    t = est.prepared.t
    quiet = est.prepared.quiet & (t >= 0.2)
    rate = detection.false_alarm_rate(rule, est.tau_ext, est.log.qd, est.prepared.dt,
                                      quiet, est.tau)  # fmt: skip
    assert rate <= 0.01 * 1.5
    assert "calibration.json" in (out / "report.md").read_text()
