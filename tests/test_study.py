"""The study runner: resumption, sharding, bad configs, and the paper's claims 1-3 as small
studies (each test says in its docstring whether the claim held here)."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from momobs_jax.studies.runner import (
    StudyConfigError,
    check_study_config,
    load_study,
    load_study_config,
    run_study,
)

SET1 = {"S1": 80.0, "T1": 17.9, "S2": 1600.0, "T2": 80.0}


def point_mass_config(seeds=8, chunk=2, mass=1.0, scenarios=None, gains=None, **study):
    raw = {
        "study": {"robot": "point_mass", "mass": mass, "duration": 1.0, "seeds": seeds,
                  "chunk": chunk, "settle": 0.2, "thresholds": [0.5], **study},
        "scenarios": scenarios
        or [{"name": "free", "type": "free"},
            {"name": "bump", "type": "joint_bump", "amplitude": 3.0, "width": 0.2, "t0": 0.4}],
        "gains": gains or {"FO25": {"K": 25.0}, "set1": SET1},
    }  # fmt: skip
    return check_study_config(raw)


@pytest.mark.slow
def test_kill_and_resume_is_bit_identical(tmp_path):
    cfg = point_mass_config()
    whole = run_study(cfg, tmp_path / "whole", progress=False)
    assert run_study(cfg, tmp_path / "resumed", progress=False, stop_after=2) is None  # "killed"
    chunks = sorted((tmp_path / "resumed" / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 2
    stamps = {p.name: p.stat().st_mtime_ns for p in chunks}
    resumed = run_study(cfg, tmp_path / "resumed", progress=False)
    for p in chunks:  # finished chunks were not recomputed
        assert p.stat().st_mtime_ns == stamps[p.name]
    np.testing.assert_array_equal(resumed.values, whole.values)
    assert resumed.values.shape == (2, 8, 2, 1, 1, len(whole.coords["metric"]))
    loaded = load_study(tmp_path / "resumed")
    np.testing.assert_array_equal(loaded.values, whole.values)
    manifest = json.loads((tmp_path / "whole" / "manifest.json").read_text())
    assert manifest["dims"] == ["gain_set", "seed", "scenario", "perturbation", "joint", "metric"]
    assert {"jax", "mujoco", "numpy"} <= set(manifest["versions"])
    summary = json.loads((tmp_path / "whole" / "summary.json").read_text())
    assert "FO25/bump/perturbation=0/rmse" in summary["stats"]


@pytest.mark.slow
def test_sharded_over_4_cpu_devices_equals_single_device(tmp_path):
    """The same study in a process with 4 fake CPU devices (seed axis sharded) gives the
    single-device results."""
    cfg = point_mass_config(seeds=8, chunk=4)
    single = run_study(cfg, tmp_path / "single", progress=False, devices=None)
    script = textwrap.dedent(f"""
        import jax
        from tests.test_study import point_mass_config
        from momobs_jax.studies.runner import run_study
        assert len(jax.devices()) == 4, jax.devices()
        out = {str(tmp_path / "sharded")!r}
        run_study(point_mass_config(seeds=8, chunk=4), out, progress=False)
    """)
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    root = Path(__file__).resolve().parents[1]
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    subprocess.run([sys.executable, "-c", script], check=True, env=env, cwd=root, timeout=600)
    manifest = json.loads((tmp_path / "sharded" / "manifest.json").read_text())
    assert len(manifest["versions"]["devices"]) == 4
    sharded = load_study(tmp_path / "sharded")
    np.testing.assert_allclose(sharded.values, single.values, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize(
    "raw,message",
    [
        ({"study": {"sedes": 3}}, r"unknown key 'sedes' in \[study\]"),
        ({"study": {"seeds": "8"}}, r"\[study\] seeds must be an integer"),
        ({"study": {"thresholds": []}}, r"thresholds must be a non-empty list"),
        ({"study": {"perturbations": []}}, r"perturbations must be a non-empty list"),
        ({"scenarios": []}, r"no \[\[scenarios\]\]"),
        ({"scenarios": [{"type": "earthquake"}]}, r"type 'earthquake' is not one of"),
        ({"scenarios": [{"type": "free", "amplitude": 2}]}, r"unknown key\(s\) \['amplitude'\]"),
        ({"gains": {"x": {"K": -1.0}}}, r"\[gains.x\] K must be > 0"),
        ({"gains": {"x": {"S1": 1.0}}}, r"give K \(first order\), S and T"),
        ({"bogus": {}}, r"unknown section \[bogus\]"),
    ],
)
def test_bad_study_config_fails_before_compute(raw, message):
    base = {
        "study": {"robot": "point_mass"},
        "scenarios": [{"type": "free"}],
        "gains": {"g": {"K": 5.0}},
    }
    for key, value in raw.items():
        base[key] = {**base.get(key, {}), **value} if key == "study" else value
    with pytest.raises(StudyConfigError, match=message):
        check_study_config(base)


def test_contact_scenario_needs_arm7_and_file_errors(tmp_path):
    with pytest.raises(StudyConfigError, match="needs robot = 'arm7'"):
        check_study_config({"study": {"robot": "point_mass"}, "scenarios": [{"type": "contact"}],
                            "gains": {"g": {"K": 5.0}}})  # fmt: skip
    with pytest.raises(FileNotFoundError, match="momobs_jax/studies"):
        load_study_config(tmp_path / "nope.toml")


@pytest.mark.slow
def test_output_folder_of_another_study_is_refused_and_kept(tmp_path):
    out = tmp_path / "out"
    run_study(point_mass_config(seeds=2, chunk=2), out, progress=False)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(StudyConfigError, match="holds another study's results"):
        run_study(point_mass_config(seeds=4, chunk=2), out, progress=False)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before  # nothing lost
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    with pytest.raises(StudyConfigError, match="not empty and holds no study manifest"):
        run_study(point_mass_config(seeds=2, chunk=2), stranger, progress=False)
    assert (stranger / "notes.txt").read_text() == "mine"


def _noise(mass, gains, tmp_path):
    free = [{"name": "free", "type": "free"}]
    cfg = point_mass_config(
        seeds=8, chunk=8, mass=mass, scenarios=free, gains=gains, duration=2.0, settle=0.3
    )
    r = run_study(cfg, tmp_path / f"m{mass}", progress=False)
    return {g: float(r.sel(gain_set=g, metric="noise_std").mean()) for g in gains}


@pytest.fixture(scope="module")
def noise_study(tmp_path_factory):
    gains = {f"FO{k:g}": {"K": k} for k in (20.0, 50.0, 80.0)}
    gains |= {
        f"SOSML{s:g}": {"S1": s, "T1": 2 * np.sqrt(s), "S2": 1600.0, "T2": 80.0}
        for s in (20.0, 80.0, 320.0)
    }
    tmp = tmp_path_factory.mktemp("noise")
    return {m: _noise(m, gains, tmp) for m in (1.0, 4.0)}


@pytest.mark.slow
def test_claim1_fo_noise_proportional_to_gain_and_inertia(noise_study):
    """Claim 1 HELD here: FO estimate noise scales with K_O (20 -> 50 -> 80: x2.5, x4.0
    measured within 5 %) and with the link mass (1 -> 4 kg: x4.0)."""
    n1, n4 = noise_study[1.0], noise_study[4.0]
    assert n1["FO50"] / n1["FO20"] == pytest.approx(2.5, rel=0.05)
    assert n1["FO80"] / n1["FO20"] == pytest.approx(4.0, rel=0.05)
    for k in ("FO20", "FO50", "FO80"):
        assert n4[k] / n1[k] == pytest.approx(4.0, rel=0.05)


@pytest.mark.slow
def test_claim2_sosml_noise_grows_with_S1_and_barely_with_mass(noise_study):
    """Claim 2 HELD, with a caveat: SOSML noise grows with S1 — not 'slightly' but about
    x3 per x4 of S1 (T1 = 2 sqrt S1, S2 = 1600, T2 = 80) — and it is much less sensitive to
    the link mass than the FO's: 1 -> 4 kg multiplies it by about 1.3 (the FO's by 4)."""
    n1, n4 = noise_study[1.0], noise_study[4.0]
    assert n1["SOSML20"] < n1["SOSML80"] < n1["SOSML320"]
    assert 2.0 < n1["SOSML80"] / n1["SOSML20"] < 4.0
    for s in ("SOSML20", "SOSML80", "SOSML320"):
        assert 1.0 < n4[s] / n1[s] < 1.6


@pytest.mark.slow
def test_claim3_lag_versus_noise_power(tmp_path):
    """Claim 3 HELD: with a 2 Hz, 5 N sinusoidal tau_e, the FO's lag is 36 ms whatever the
    velocity-noise power (0 to 5 uW), while the SOSML's (set 1 linear part, S1 = 80) grows
    from about 1 ms without noise to about 15 ms at 5 uW."""
    powers = (0.0, 50e-9, 500e-9, 5e-6)
    scenarios = [{"name": f"P{p:g}", "type": "joint_sine", "amplitude": 5.0, "freq": 2.0,
                  "t0": 0.0, "noise_power": p} for p in powers]  # fmt: skip
    gains = {
        "FO25": {"K": 25.0},
        "SOSML80": {"S1": 80.0, "T1": 2 * np.sqrt(80.0), "S2": 1600.0, "T2": 80.0},
    }
    cfg = point_mass_config(seeds=8, chunk=8, scenarios=scenarios, gains=gains, duration=2.0,
                            settle=0.3, max_lag=200)  # fmt: skip
    r = run_study(cfg, tmp_path / "lag", progress=False)
    lag = {
        g: [float(r.sel(gain_set=g, scenario=f"P{p:g}", metric="lag").mean()) for p in powers]
        for g in gains
    }
    assert max(lag["FO25"]) - min(lag["FO25"]) <= 1e-3  # unchanged (one sample)
    assert lag["FO25"][0] == pytest.approx(0.036, abs=0.002)
    assert all(a < b for a, b in zip(lag["SOSML80"], lag["SOSML80"][1:], strict=False))
    assert lag["SOSML80"][-1] > 5 * max(lag["SOSML80"][0], 1e-3)
