"""A study's config checked before any compute: nonsense values refused with one line
naming the key, gain sets read from a gains.json of momobs tune, unstable gains warned."""

import json
from pathlib import Path

import numpy as np
import pytest
from cases import cli_run, one_line, tiny, toml_text

import momobs_jax as mo
from momobs_jax.studies.runner import (
    StudyConfigError,
    check_study_config,
    config_hash,
    run_study,
)
from momobs_jax.theory.stability import DiscretizationWarning


# 3. values that passed the checks
@pytest.mark.parametrize(
    "change,message",
    [
        ({"noise_power": -1.0}, r"\[study\] noise_power must be >= 0 and <= 0\.01, got -1\.0"),
        ({"noise_power": float("nan")}, r"\[study\] noise_power must be a finite number"),
        ({"duration": 0.05}, r"\[study\] settle = 0\.1 s must be shorter than duration"),
        ({"duration": float("inf")}, r"\[study\] duration must be a finite number, got inf"),
        ({"thresholds": [float("nan")]}, r"\[study\] thresholds\[0\] must be a finite number"),
        ({"track_after": -5.0}, r"\[study\] track_after must be >= 0, got -5\.0"),
        ({"seeds": 2.5}, r"\[study\] seeds must be an integer, got 2\.5"),
        ({"perturbations": [0.1, 0.1]}, r"\[study\] perturbations has repeated values"),
        ({"scenario": {"t0": 0.5}}, r"\[\[scenarios\]\]\[0\] 'bump' \(joint_bump\) t0 must be >= 0 "
                              r"and < 0\.4, got 0\.5"),
        ({"scenario": {"width": -0.1}}, r"\[\[scenarios\]\]\[0\] 'bump' \(joint_bump\) width "
                                 r"must be > 0, got -0\.1"),
        ({"scenario": {"amplitude": "ten"}}, r"\[\[scenarios\]\]\[0\] 'bump' \(joint_bump\) "
                                      r"amplitude must be a number, got 'ten' \(str\)"),
        ({"scenario": {"joint": 1}}, r"\[\[scenarios\]\]\[0\] 'bump' joint must be >= 0 and <= 0, "
                              r"got 1"),
        ({"scenario": {"joint": "elbow"}}, r"\[\[scenarios\]\]\[0\] 'bump' joint 'elbow' is not "
                                           r"a joint of point_mass\(1 kg\); its joints are "
                                           r"\['x'\]"),
        ({"scenario": {"joint": -1}}, r"\[\[scenarios\]\]\[0\] 'bump' \(joint_bump\) joint must be "
                                      r"a name \(string\) or an index \(integer >= 0\), got -1"),
        ({"scenario": {"t0": 0.35}}, r"\[\[scenarios\]\]\[0\] 'bump': the event at 0\.35 s \+ "
                               r"track_after = 0\.1 s leaves no tracking window"),
        ({"scenario": {"noise_power": -1e-9}}, r"\[\[scenarios\]\]\[0\] 'bump' \(joint_bump\) "
                                        r"noise_power must be >= 0"),
        # finite but absurd: refused by the bounds that keep the computation finite
        ({"scenario": {"amplitude": 1e30}}, r"\[\[scenarios\]\]\[0\] 'bump' \(joint_bump\) "
                                            r"amplitude must be >= -100000 and <= 100000, got "
                                            r"1e\+30"),
        ({"scenario": {"amplitude": 1e300}}, r"'bump' \(joint_bump\) amplitude must be >= "
                                             r"-100000 and <= 100000, got 1e\+300"),
        ({"noise_power": 1.0}, r"\[study\] noise_power must be >= 0 and <= 0\.01, got 1\.0"),
        ({"gains": {"K": float("inf")}}, r"\[gains\.FO25\] K must be a finite number, got inf"),
        ({"gains": {"K": [25.0, 30.0]}}, r"\[gains\.FO25\] K has 2 entries but the robot has "
                                         r"1 joints"),
    ],
)  # fmt: skip
def test_nonsense_config_values_are_refused(change, message, tmp_path, capsys):
    raw = tiny()
    if "scenario" in change:
        raw["scenarios"][0].update(change["scenario"])
    elif "gains" in change:
        raw["gains"]["FO25"] = change["gains"]
    else:
        raw["study"].update(change)
    with pytest.raises(StudyConfigError, match=message) as err:
        check_study_config(raw, "cfg.toml")
    assert one_line(err).startswith("cfg.toml: ")
    if any(w in message for w in ("nan", "inf", "ten", "e\\+")):  # through the command line
        path = tmp_path / "cfg.toml"
        path.write_text(toml_text(raw))
        rc, err = cli_run(["study", path, "--out", tmp_path / "out"], capsys)
        assert rc == 2 and len(err) == 1 and str(path) in err[0], err
        assert not (tmp_path / "out").exists()


# gain sets from momobs tune's gains.json
def tune_file(path: Path, **change) -> Path:
    data = {"observer": "SOSML", "joints": 1, "S1": [30.3], "T1": [6.4], "S2": [11.1],
            "T2": [3.3], "first_order": {"K_after": [115.0]}, **change}  # fmt: skip
    path.write_text(json.dumps(data))
    return path


def test_gain_set_from_a_tune_file(tmp_path):
    folder = tmp_path / "cfgs"
    folder.mkdir()
    tune_file(folder / "gains.json")
    raw = tiny()
    raw["gains"] = {"tuned": {"file": "gains.json"}, "tunedFO": {"file": "gains.json",
                                                                "observer": "FO"}}  # fmt: skip
    cfg = check_study_config(raw, "cfg.toml", base=folder)
    assert cfg["gains"]["tuned"] == mo.SOSMLGains(*(np.array([x]) for x in (30.3, 6.4, 11.1,
                                                                              3.3)))  # fmt: skip
    np.testing.assert_array_equal(cfg["gains"]["tunedFO"].K, [115.0])
    simple = tiny()
    simple["gains"] = {"tuned": "gains.json"}  # [gains] tuned = "gains.json"
    assert check_study_config(simple, "c", base=folder)["gains"]["tuned"].S1 == 30.3
    h = config_hash(cfg)
    tune_file(folder / "gains.json", S1=[31.0])  # a changed file is another study
    assert config_hash(check_study_config(raw, "cfg.toml", base=folder)) != h
    cases = {
        "nope.json": r"file '.*nope\.json' does not exist; run momobs tune first",
        "text.json": r"text\.json: not valid JSON",
        "joints.json": r"joints\.json: tuned for 7 joints, but the study's robot has 1",
        "lengths.json": r"lengths\.json: gains for \[1, 7\] joints, but the study's robot",
        "nan.json": r"nan\.json: SOSML S1 must be a finite number, got nan",
        "neg.json": r"neg\.json: SOSML T2 must be > 0, got -3\.3",
        "other.json": r"other\.json: not a gains\.json of momobs tune",
    }
    (folder / "text.json").write_text("{not json")
    tune_file(folder / "joints.json", joints=7, **{k: [1.0] * 7 for k in ("S1", "T1", "S2", "T2")})
    tune_file(folder / "lengths.json", S1=[1.0] * 7)
    (folder / "nan.json").write_text(
        json.dumps(
            {"observer": "SOSML", "S1": [float("nan")], "T1": [1.0], "S2": [1.0], "T2": [1.0]}
        )
    )
    tune_file(folder / "neg.json", T2=[-3.3])
    (folder / "other.json").write_text(json.dumps({"gains": 1}))
    for name, message in cases.items():
        raw["gains"] = {"tuned": {"file": name}}
        with pytest.raises(StudyConfigError, match=message) as err:
            check_study_config(raw, "cfg.toml", base=folder)
        one_line(err)
    # the same file, read as exporters read it: the gains and their metadata
    gains, meta = mo.load_gains(folder / "gains.json", mo.point_mass(1.0))
    assert type(gains) is mo.SOSMLGains and gains.S1.tolist() == [31.0]
    assert meta["observer"] == "SOSML" and meta["discretization"] == "explicit"
    assert meta["joints"] == 1 and "S1" not in meta
    fo, _ = mo.load_gains(folder / "gains.json", observer="FO")
    assert fo.K.tolist() == [115.0]
    with pytest.raises(mo.GainsFileError, match=r"tuned for 1 joints, but the robot has 7") as e:
        mo.load_gains(folder / "gains.json", 7)
    one_line(e)
    for name, message in cases.items():
        with pytest.raises(mo.GainsFileError, match=message.replace("the study's robot",
                                                                    "the robot")):  # fmt: skip
            mo.load_gains(folder / name, 1)


def test_study_warns_on_unstable_gains_before_any_compute(tmp_path):
    raw = tiny()
    raw["gains"]["FO2500"] = {"K": 2500.0}
    with pytest.warns(DiscretizationWarning, match=r"FirstOrderGains: explicit Euler .*K < 2000"):
        assert run_study(check_study_config(raw), tmp_path / "s", progress=False,
                         stop_after=0) is None  # fmt: skip
    assert not list((tmp_path / "s" / "chunks").glob("*.npz"))
