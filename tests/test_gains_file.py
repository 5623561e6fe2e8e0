"""momobs_jax.gains_file: the bounds every reader of a gains.json (and a study's gain table)
goes through: gains finite, > 0 and at most 1e9; stored thresholds at most 1e6 N·m; the writer
checks a record against the format's schema."""

import json

import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.gains_file import (
    FORMAT,
    GAIN_MAX,
    THRESHOLD_MAX,
    GainsFileError,
    check_threshold,
    gains_from_values,
    load_gains,
    write_gains,
)
from momobs_jax.studies.config import StudyConfigError, check_study_config

SOSML = {"S1": 80.0, "T1": 10.0, "S2": 7e4, "T2": 80.0}


def test_the_gain_bound_is_inclusive_at_1e9():
    ok = gains_from_values("x.json: SOSML", mo.SOSMLGains, dict(SOSML, S2=GAIN_MAX), 1)
    assert float(ok.S2) == 1e9
    above = float(np.nextafter(GAIN_MAX, np.inf))
    with pytest.raises(
        GainsFileError, match=r"^x.json: SOSML S2 = 1000000000.0000001 is beyond 1e9: "
    ):
        gains_from_values("x.json: SOSML", mo.SOSMLGains, dict(SOSML, S2=above), 1)
    with pytest.raises(GainsFileError, match=r"x.json: SOSML T1 = 1e\+30 is beyond 1e9"):
        gains_from_values("x.json: SOSML", mo.SOSMLGains, dict(SOSML, T1=[1.0, 1e30]), 2)
    with pytest.raises(GainsFileError, match=r"must be > 0"):  # the old checks still hold
        gains_from_values("x.json: SOSML", mo.SOSMLGains, dict(SOSML, T1=0.0), 1)


def test_load_gains_refuses_an_absurd_gain_or_threshold(tmp_path):
    """Replay and the exporters read gains.json through load_gains."""
    f = tmp_path / "g.json"
    f.write_text(json.dumps({"observer": "SOSML", "joints": 1, **{k: [v] for k, v in
                                                                    SOSML.items()}}))  # fmt: skip
    gains, _ = mo.load_gains(f)
    data = json.loads(f.read_text())
    f.write_text(json.dumps(dict(data, S1=[1e30])))
    with pytest.raises(GainsFileError, match=rf"^{f}: SOSML S1 = 1e\+30 is beyond 1e9: ") as e:
        mo.load_gains(f)
    assert "\n" not in str(e.value)
    f.write_text(json.dumps(dict(data, thresholds=[2e6])))
    with pytest.raises(GainsFileError, match=rf"{f}: thresholds = 2e\+06 is beyond 1e6 N·m"):
        mo.load_gains(f)
    f.write_text(json.dumps(dict(data, wrench_thresholds=[1.0] * 5 + [float("inf")])))
    with pytest.raises(GainsFileError, match=rf"{f}: wrench_thresholds must be a finite"):
        mo.load_gains(f)
    assert check_threshold("t", THRESHOLD_MAX) == 1e6


def test_a_study_gets_the_bound_too(tmp_path):
    raw = {"study": {"robot": "point_mass"}, "scenarios": [{"type": "free"}],
           "gains": {"big": {"K": 1e30}}}  # fmt: skip
    with pytest.raises(StudyConfigError, match=r"\[gains.big\] K = 1e\+30 is beyond 1e9"):
        check_study_config(raw)
    f = tmp_path / "g.json"
    f.write_text(json.dumps({"observer": "FO", "joints": 1, "K": [2e9]}))
    raw["gains"] = {"tuned": {"file": str(f)}}
    with pytest.raises(StudyConfigError, match=rf"{f}: FO K = 2e\+09 is beyond 1e9"):
        check_study_config(raw)


def _record(**extra) -> dict:
    delta = {k: [0.0] for k in ("d1", "d2", "d3", "d4")}
    return {"format": FORMAT, "observer": "SOSML", "discretization": "explicit", "joints": 1,
            "delta": delta, **{k: [v] for k, v in SOSML.items()}, **extra}  # fmt: skip


def test_write_gains_checks_the_record_and_writes_nulls(tmp_path):
    """write_gains: what load_gains reads back, non-finite numbers as null; a record without
    'observer', of another format, with a key the format lacks, a value of the wrong type or
    a gain out of bounds is refused, naming the key, and nothing is written."""
    f = tmp_path / "gains.json"
    assert write_gains(f, _record(loss_before=float("inf"), start_losses=[1.0, float("nan")],
                                  steps=3)) == f  # fmt: skip
    data = json.loads(f.read_text())
    assert data["loss_before"] is None and data["start_losses"] == [1.0, None]
    gains, meta = load_gains(f, 1)
    assert gains.S2.tolist() == [SOSML["S2"]] and meta["steps"] == 3
    bad = [
        ({k: v for k, v in _record().items() if k != "observer"}, r"has no \['observer'\]"),
        (_record(format="momobs-gains/1"), r"format 'momobs-gains/2', got 'momobs-gains/1'"),
        ({k: v for k, v in _record().items() if k != "format"}, r"must have format .*got None"),
        (_record(observer="PID"), r"observer must be one of FO, SOSM, SOSML, .*KFSS, got 'PID'"),
        (_record(colour="red"), r"momobs-gains/2 has no key \['colour'\]"),
        (_record(steps="3"), r"'steps' must be int, got '3'"),
        (_record(joints=True), r"'joints' must be int"),
        (_record(theorem1_ok=1), r"'theorem1_ok' must be bool/null"),
        (_record(discretization="rk4"), r"discretization must be one of"),
        (_record(S2=[-1.0]), r"SOSML S2 must be > 0, got -1"),
        ({k: v for k, v in _record().items() if k != "T2"}, r"SOSML gains \['T2'\] are missing"),
    ]  # fmt: skip
    for record, match in bad:
        out = tmp_path / "refused.json"
        with pytest.raises(GainsFileError, match=match) as err:
            write_gains(out, record)
        assert str(out) in str(err.value) and "\n" not in str(err.value)
        assert not out.exists()
