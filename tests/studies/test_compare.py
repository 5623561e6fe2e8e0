"""The observers' comparison (``momobs compare``): the table read off a study's stored metrics
at thresholds calibrated to a false-alarm rate, the Pareto front, the conclusions quoting the
table; against a study whose metrics are set by hand (every number below computed by hand),
and refusals naming what a study lacks."""

import json

import numpy as np
import pytest

from momobs_jax.studies.compare import CompareError, compare, markdown, pareto_front
from momobs_jax.studies.metrics import metric_keys
from momobs_jax.studies.results import StudyResult

GRID = [0.5, 1.0, 2.0]
SCENARIOS = [
    {"name": "free", "type": "free"},
    {"name": "impact", "type": "impact"},
    {"name": "free_noisy", "type": "free", "noise_power": 2e-7},
    {"name": "impact_noisy", "type": "impact", "noise_power": 2e-7},
    {"name": "contact", "type": "impact_contact"},
]
#: per gain set: (type, quiet_max, noise_std, delay at each grid threshold [s], rmse) at the
#: exact model and nominal noise; the noisy level and the 10 % model error below
SETS = {
    "A": ("FirstOrderGains", 0.6, 0.10, (0.001, 0.002, 0.004), 0.20),
    "B": ("SOSMLGains", 0.4, 0.05, (0.003, 0.006, 0.009), 0.10),
    "C": ("KalmanGains", 0.9, 0.20, (0.002, 0.004, 0.008), 0.40),  # dominated by A
}


def _study(scenarios=SCENARIOS, perturbations=(0.0, 0.1)):
    keys = metric_keys(GRID)
    labels = [str(k) for k in keys]
    seeds, joints = 4, 2
    values = np.full((len(SETS), seeds, len(scenarios), len(perturbations), joints, len(keys)),
                     np.nan)  # fmt: skip
    col = labels.index
    for g, (_, qmax, noise, delays, rmse) in enumerate(SETS.values()):
        for s, sc in enumerate(scenarios):
            for p, pert in enumerate(perturbations):
                v = values[g, :, s, p]
                noisy = sc.get("noise_power") is not None
                v[..., col("quiet_max")] = qmax * (2.0 if noisy else 1.0) + 3 * pert * (g == 0)
                v[..., col("noise_std")] = noise * (2.0 if noisy else 1.0)
                v[..., col("rmse")] = rmse * (1 + 5 * pert * (g + 1))
                for th, d in zip(GRID, delays, strict=True):
                    v[..., col(f"delay@{th:g}")] = d * (3.0 if noisy else 1.0)
    manifest = {"config": {"study": {"noise_power": 5e-8, "thresholds": GRID},
                           "scenarios": scenarios,
                           "gains": {k: {"type": v[0]} for k, v in SETS.items()}}}  # fmt: skip
    coords = {"gain_set": list(SETS), "seed": list(range(seeds)),
              "scenario": [sc["name"] for sc in scenarios], "perturbation": list(perturbations),
              "joint": ["j0", "j1"], "metric": labels}  # fmt: skip
    return StudyResult(values, coords, manifest)


def test_table_is_read_at_the_calibrated_thresholds():
    c = compare(_study())
    a, b, cc = c.row("A"), c.row("B"), c.row("C")
    assert (a.observer, b.observer, cc.observer) == ("FO", "SOSML", "KF")
    # A: quiet 0.6 -> the smallest grid value no run exceeds is 1.0 -> delay@1 = 2 ms
    assert a.delay_ms == pytest.approx(2.0) and a.detected == 1.0
    assert b.delay_ms == pytest.approx(3.0)  # 0.4 -> 0.5 -> 3 ms
    assert cc.delay_ms == pytest.approx(4.0)  # 0.9 -> 1.0 -> 4 ms
    assert (a.noise_std, a.rmse) == pytest.approx((0.10, 0.20))
    # the noisy level: quiet doubled (A 1.2 -> 2.0: 4 ms x 3), its own calibration
    assert a.by_noise[2e-7][1] == pytest.approx(12.0)
    assert b.by_noise[2e-7][1] == pytest.approx(18.0)  # 0.8 -> 1.0 -> 6 ms x 3
    # model error: RMSE x (1 + 0.5 (g + 1)); A's quiet max 0.9 at its nominal threshold
    # 1.0 raises no alarm, calibrated again it stays 1.0
    assert a.model_error[0.1][0] == pytest.approx(0.20 * 1.5)
    assert cc.model_error[0.1][0] == pytest.approx(0.40 * 2.5)
    assert a.model_error[0.1][2] == 0.0
    assert [r.pareto for r in c.rows] == [True, True, False]
    # a false-alarm rate of 0.5 changes nothing here: every run of a set has the same max
    assert compare(_study(), 0.5).row("A").delay_ms == pytest.approx(2.0)


def test_conclusions_quote_the_table():
    c = compare(_study())
    text = " ".join(c.conclusions)
    assert "A detects the impact first: mean 2.0 ms (100 % detected)" in text
    assert "The slowest is C (KF), +2.0 ms" in text
    assert "B (SOSML) tracks the sustained contact closest: RMSE 0.1000 N·m" in text
    assert "C, 4.0x that" in text
    assert "Pareto front: A and B" in text
    assert "grows least for A (+10.0 ms) and most for C (+20.0 ms)" in text
    # model error: A adds 0.1 (+ rounding), B 0.1, C 0.6 N·m
    assert "adds 0.1000 (B) to 0.6000 N·m (C) to the contact RMSE;" in text
    assert "0 of 3 sets raise false alarms" in text
    md = markdown(c)
    assert "| A | FO | 0.1000 | 2.0 | 1.00 | 0.2000 | 12.0 | 0.3000 | yes |" in md
    json.dumps(c.conclusions)  # plain strings


def test_pareto_front_by_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.uniform(size=(40, 2))
    pts[5] = np.nan
    front = pareto_front(pts)
    for i, p in enumerate(pts):
        if not np.all(np.isfinite(p)):
            assert not front[i]
            continue
        dominated = any(np.all(q <= p) and np.any(q < p) for j, q in enumerate(pts)
                        if j != i and np.all(np.isfinite(q)))  # fmt: skip
        assert front[i] == (not dominated)


def test_a_study_without_a_role_is_refused_naming_it():
    with pytest.raises(CompareError, match=r"needs a sustained contact"):
        compare(_study(SCENARIOS[:4]))
    with pytest.raises(CompareError, match=r"needs a 'free' and an 'impact' scenario at the "
                       r"study's noise power \(5e-08\)"):  # fmt: skip
        compare(_study(SCENARIOS[2:]))
    with pytest.raises(CompareError, match=r"needs perturbation 0"):
        compare(_study(perturbations=(0.1,)))
    with pytest.raises(CompareError, match=r"false_alarm must be in \[0, 1\), got 1.5"):
        compare(_study(), 1.5)


@pytest.mark.slow
def test_momobs_compare_on_a_real_study(tmp_path, capsys):
    """``momobs compare DIR`` on the shipped comparison study (2 seeds, three of its gain
    sets): its files, and FO25's delay recomputed from the stored metrics by hand (per joint
    the smallest grid threshold no contact-free run's max exceeds; the first joint over it)."""
    import dataclasses

    import momobs_jax as mo
    from momobs_jax.apps.cli import main

    cfg = mo.load_study_config(mo.__path__[0] + "/studies/observers.toml").with_seeds(2)
    keep = [g for g in cfg.gain_sets if g.name in ("FO25", "SOSML_set1", "KF_tuned")]
    cfg = dataclasses.replace(cfg, gain_sets=tuple(keep))
    mo.run_study(cfg, tmp_path / "study", progress=False)
    assert main(["compare", str(tmp_path / "study"), "--out", str(tmp_path / "cmp")]) == 0
    out = capsys.readouterr().out
    assert "| FO25 | FO |" in out and "## Conclusions" in out
    assert (tmp_path / "cmp" / "pareto.png").read_bytes()[:4] == b"\x89PNG"
    rec = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert [r["name"] for r in rec["rows"]] == ["FO25", "SOSML_set1", "KF_tuned"]
    assert rec["event"] == "touch" and len(rec["rows"][0]["by_noise"]) == 3
    study = mo.load_study(tmp_path / "study")
    grid = np.asarray(sorted(set(cfg.study.thresholds)))

    def sel(scenario, metric, g="FO25"):
        return study.sel(gain_set=g, scenario=scenario, perturbation=0.0, metric=metric)

    thr = [grid[np.argmax(grid >= m)] for m in sel("free", "quiet_max").max(axis=0)]
    first = np.min([sel("touch", f"delay@{t:g}")[:, j] for j, t in enumerate(thr)], axis=0)
    assert rec["rows"][0]["delay_ms"] == pytest.approx(1e3 * first[np.isfinite(first)].mean())
    assert rec["rows"][0]["noise_std_Nm"] == pytest.approx(sel("free", "noise_std").mean())
    # nonsense refused in one line
    assert main(["compare", str(tmp_path / "study"), "--false-alarm", "1.5"]) == 2
    assert main(["compare", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "--false-alarm must be in [0, 1)" in err[0] and "no study" in err[1]
