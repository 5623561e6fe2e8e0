"""``momobs demo`` writes what it promises, on the bundled robot and on another one."""

import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_demo_writes_png_json_and_report(tmp_path):
    """The main job at a small size (the full one is `make demo`: 256 seeds)."""
    from momobs_jax.apps.cli import main

    assert main(["demo", "--out", str(tmp_path), "--seeds", "4", "--quiet"]) == 0
    check_demo_outputs(tmp_path)


DEMO_SETS = {"FO25", "FO_tuned", "SOSML_set1", "SOSML_tuned", "SOSML_implicit_tuned",
             *(f"{k}_tuned" for k in ("FFO", "MO2", "ESO", "DOB", "KF", "KFSS"))}  # fmt: skip


def check_demo_outputs(tmp_path):
    """What `momobs demo --seeds 4` must have written to ``tmp_path``."""
    import momobs_jax as mo

    report = json.loads((tmp_path / "report.json").read_text())
    assert set(report["observers"]) == DEMO_SETS
    assert report["seeds"] == 4 and list(report["events"]) == ["impact", "light_touch"]
    for name in ("noise", "operating", "estimates"):
        assert (tmp_path / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
    md = (tmp_path / "report.md").read_text()
    assert "| FO25 |" in md and "Calibrated thresholds" in md
    # the calibrated thresholds, recomputed from the study's stored metrics: per joint the
    # smallest grid value that no contact-free run's largest |estimate| exceeds
    study = mo.load_study(tmp_path / "study_4seeds")
    grid = np.asarray(report["threshold_grid_Nm"])
    for name, o in report["observers"].items():
        qmax = study.sel(gain_set=name, scenario="free", perturbation=0.0, metric="quiet_max")
        expect = [grid[np.argmax(grid >= m)] for m in qmax.max(axis=0)]
        np.testing.assert_allclose(o["calibrated_threshold_Nm_per_joint"], expect)
        assert 0.0 <= o["false_positive_runs_at_threshold"] <= 1.0
        for e in o["events"].values():
            assert e["calibrated"]["false_alarm_rate"] == 0.0  # none of the runs, by definition
    fo, sosml = report["observers"]["FO25"], report["observers"]["SOSML_set1"]
    assert max(fo["noise_std_Nm_mean_per_joint"]) < max(sosml["noise_std_Nm_mean_per_joint"])
    # the sustained contact is one contact: from its first sample on, no sample out of
    # contact and no sign flip of the most loaded joint's contact torque (it bounced before)
    c = report["contact"]
    assert c["press_start_s"] <= c["contact_start_s"] <= c["press_ramp_end_s"]
    assert c["contact_gaps"] == 0 and c["contact_sign_flips"] == 0, c
    assert f"the contact from {c['contact_start_s']:.3f} s on" in md
    # the report opens with its conclusion, and the numbers it quotes are the table's
    assert md.split("\n\n")[2].startswith("**Conclusion.** ")
    conclusion = report["conclusion"]
    rows: dict = {}
    for line in md.splitlines():  # the first table's rows (the others follow)
        if line.startswith("| ") and "---" not in line:
            rows.setdefault(line.split("|")[1].strip(), [x.strip() for x in line.split("|")[2:-1]])
    # columns: false alarms, then (detected, median, p90) per event, noise, RMSE
    noise = {name: float(r[7]) for name, r in rows.items() if name in report["observers"]}
    rmse = {name: float(r[8]) for name, r in rows.items() if name in report["observers"]}
    assert conclusion["quietest"] == min(noise, key=noise.get)
    assert conclusion["closest_contact_tracking"] == min(rmse, key=rmse.get)
    text = conclusion["text"]
    for name in report["observers"]:
        assert f"{name} {rows[name][8]} N·m" in text or f"RMSE {rows[name][8]} N·m" in text
        assert f"({rows[name][7]} N·m)" in text or f"{name} {rows[name][7]} N·m" in text
    for col, event in ((1, "impact"), (4, "light_touch")):
        tied = conclusion["first_per_event"][event]
        detected = [n for n in report["observers"] if rows[n][col + 1] != "-"]
        key = lambda n, col=col: (-float(rows[n][col]), float(rows[n][col + 1]))  # noqa: E731
        best = min(key(n) for n in detected)
        assert set(tied) == {n for n in detected if key(n) == best}
        assert f"median delay {rows[tied[0]][col + 1]} ms" in text
    hardest = conclusion["hardest_event"]
    assert f"Pick {conclusion['first_to_detect']} to detect collisions (first on the {hardest})" \
        in text  # fmt: skip
    png = tmp_path / "step_response.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((tmp_path / "step_response.json").read_text())
    obs = summary["observers"]
    assert set(obs) == {f"set{s}/{k}" for s in (1, 2) for k in ("FO", "SOSM", "SOSML")}
    A = summary["step_N"]
    # SOSM rises with slope S: 90 % of the step after 0.9 A / S (80 and 20 N/s)
    assert obs["set1/SOSM"]["rise_time_90_s"] == pytest.approx(0.9 * A / 80.0, rel=0.03)
    assert obs["set2/SOSM"]["rise_time_90_s"] == pytest.approx(0.9 * A / 20.0, rel=0.03)
    # FO: 90 % after ln(10) / K (discrete: ln 10 / -ln(1 - K dt))
    for s, K in ((1, 25.0), (2, 5.0)):
        expected = np.log(10) / -np.log(1 - K * 1e-3) * 1e-3
        assert obs[f"set{s}/FO"]["rise_time_90_s"] == pytest.approx(expected, abs=1.5e-3)
    for name, m in obs.items():
        assert m["convergence_time_1pct_s"] is not None, name
    # the finite-time observers settle within a chattering band of a few S1 dt
    assert obs["set1/SOSML"]["chattering_peak_to_peak_N"] < 3 * 80.0 * 1e-3


@pytest.mark.slow
def test_demo_on_another_robot_is_configured_for_it(capsys):
    """``momobs demo --robot PATH``: the demo study on the URDF arm3, its scenarios on arm3's
    bodies (the impact on the last body, the press on the deepest one with geometry), the
    gain set tuned for arm7's 7 joints left out with a note; a missing file is one line."""
    from momobs_jax.apps.cli import demo_config, main

    cfg = demo_config(str(ROOT / "tests" / "data" / "arm3.urdf"))
    assert cfg.gain_names == ["FO25", "SOSML_set1"]
    assert "SOSML_tuned was tuned for another robot" in capsys.readouterr().out
    by_name = {sc.name: sc for sc in cfg.scenarios}
    assert by_name["impact"].body == "l3" and by_name["impact_contact"].body == "l2"
    assert demo_config().gain_names == [
        "FO25",
        "FO_tuned",
        "SOSML_set1",
        "SOSML_tuned",
        "SOSML_implicit_tuned",
        *(f"{k}_tuned" for k in ("FFO", "MO2", "ESO", "DOB", "KF", "KFSS")),
    ]
    assert main(["demo", "--robot", "nowhere.xml", "--out", "/tmp/momobs_never"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "robot = " in err[0] and "no such model file" in err[0], err
