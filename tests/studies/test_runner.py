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

from momobs_jax.sim import native
from momobs_jax.studies.runner import (
    StudyConfigError,
    check_study_config,
    config_hash,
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
    """The same study in a process with 4 fake CPU devices (seed axis sharded: the MJX
    path, which shards the simulation too) gives the single-device results."""
    cfg = point_mass_config(seeds=8, chunk=4, simulator="mjx")
    single = run_study(cfg, tmp_path / "single", progress=False, devices=None)
    script = textwrap.dedent(f"""
        import jax
        from tests.studies.test_runner import point_mass_config
        from momobs_jax.studies.runner import run_study
        assert len(jax.devices()) == 4, jax.devices()
        out = {str(tmp_path / "sharded")!r}
        run_study(point_mass_config(seeds=8, chunk=4, simulator="mjx"), out, progress=False)
    """)
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    root = Path(__file__).resolve().parents[2]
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
        (
            {"scenarios": [{"type": "earthquake"}]},
            r"\[\[scenarios\]\]\[0\] type 'earthquake' is not "
            r"one of",
        ),
        (
            {"scenarios": [{"type": "free", "amplitude": 2}]},
            r"unknown key 'amplitude' in \[\[scenarios\]\]\[0\] 'free0' \(free\); allowed: "
            r"\['name', 'noise_power', 'type'\]",
        ),
        ({"gains": {"x": {"K": -1.0}}}, r"\[gains.x\] K must be > 0"),
        ({"gains": {"x": {"S1": 1.0}}}, r"gains of one observer \(K \(FO\);.*L1, L2 \(KFSS\)\)"),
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


def test_contact_scenario_checks_the_robot_and_file_errors(tmp_path):
    """A press the robot's joints cannot push (the point mass slides along x; the default
    press is along -z) is refused naming the key; along x it is a valid press."""
    raw = {"study": {"robot": "point_mass"}, "scenarios": [{"type": "contact"}],
           "gains": {"g": {"K": 5.0}}}  # fmt: skip
    with pytest.raises(StudyConfigError, match=r"\[\[scenarios\]\]\[0\] 'contact0': "
                       r"press_direction \[0\.0, 0\.0, -1\.0\] moves no joint of "
                       r"point_mass\(1 kg\) at body 'mass'"):  # fmt: skip
        check_study_config(raw)
    raw["scenarios"] = [{"type": "contact", "press_direction": [1.0, 0.0, 0.0]}]
    assert check_study_config(raw).scenarios[0].body == "mass"
    with pytest.raises(StudyConfigError, match=r"body: point_mass\(1 kg\) has no body 'hand'; "
                       r"its bodies are \['mass'\]"):  # fmt: skip
        check_study_config({**raw, "scenarios": [{"type": "impact", "body": "hand"}]})
    with pytest.raises(FileNotFoundError, match="momobs_jax/studies"):
        load_study_config(tmp_path / "nope.toml")


@pytest.mark.slow
def test_the_two_simulators_agree_and_their_chunks_never_mix(tmp_path):
    """One study on MuJoCo C (float64 plant) and on MJX (float32 plant): the same metrics to
    float32 round-off for the linear FO (the SOSML's chattering is only statistically the
    same); the manifest says which ran; a folder of one is refused to the other, naming
    the simulator to set."""
    runs = {}
    for sim in ("mujoco", "mjx"):
        cfg = point_mass_config(seeds=4, simulator=sim, perturbations=[0.0, 0.3])
        runs[sim] = run_study(cfg, tmp_path / sim, progress=False)
        assert json.loads((tmp_path / sim / "manifest.json").read_text())["simulator"] == sim
    metric = runs["mjx"].coords["metric"]
    for name in ("rmse", "noise_std", "peak_error"):
        i = metric.index(name)
        c, x = runs["mujoco"].values[..., i], runs["mjx"].values[..., i]
        np.testing.assert_allclose(c[0], x[0], rtol=2e-3, err_msg=name)  # FO25
        np.testing.assert_allclose(c[1].mean(), x[1].mean(), rtol=0.1, err_msg=name)  # set1
    # the inertia error is seen by the observer (the second perturbation's own inputs)
    rmse = runs["mujoco"].values[0, :, 1, :, 0, metric.index("rmse")]  # FO25, bump
    assert np.all(rmse[:, 1] > 1.5 * rmse[:, 0]), rmse
    # the identity is the simulator that ran, not the key: "auto" resolving to MJX and an
    # explicit "mjx" are one study (and that of a config from before the key)
    assert config_hash(point_mass_config(seeds=4), "mjx") == config_hash(
        point_mass_config(seeds=4, simulator="mjx"), "mjx"
    )
    assert config_hash(point_mass_config(seeds=4), "mjx") != config_hash(
        point_mass_config(seeds=4), "mujoco"
    )
    with pytest.raises(StudyConfigError, match='simulated with mujoco.*simulator = "mujoco"'):
        run_study(point_mass_config(seeds=4, simulator="mjx", perturbations=[0.0, 0.3]),
                  tmp_path / "mujoco", progress=False)  # fmt: skip
    # "auto" resumes a folder on the simulator it began with, whatever this machine's
    # auto would take (here: MuJoCo C), also a folder from before the key (MJX)
    assert native.resolve_backend("auto") == "mujoco"
    manifest = json.loads((tmp_path / "mjx" / "manifest.json").read_text())
    del manifest["simulator"]
    (tmp_path / "mjx" / "manifest.json").write_text(json.dumps(manifest))
    os.remove(tmp_path / "mjx" / "results.npz")
    os.remove(tmp_path / "mjx" / "chunks" / "chunk_00000.npz")  # one chunk to compute again
    auto = run_study(point_mass_config(seeds=4, perturbations=[0.0, 0.3]), tmp_path / "mjx",
                     progress=False)  # fmt: skip
    np.testing.assert_array_equal(auto.values, runs["mjx"].values)
    with pytest.raises(StudyConfigError, match='simulated with mjx.*simulator = "mjx"'):
        run_study(point_mass_config(seeds=4, simulator="mujoco", perturbations=[0.0, 0.3]),
                  tmp_path / "mjx", progress=False)  # fmt: skip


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


def test_typed_config_is_frozen_and_leaves_its_input_alone():
    """check_study_config returns a frozen StudyConfig and does not modify the parsed
    TOML it was given; metrics are named by a typed key whose str is the on-disk label."""
    import copy
    import dataclasses

    from momobs_jax import MetricKey, StudyConfig

    raw = {"study": {"robot": "point_mass", "seeds": 3, "thresholds": [3, 0.5]},
           "scenarios": [{"type": "joint_bump", "joint": "x"}],
           "gains": {"FO": {"K": 25.0},
                     "tuned": {**SET1, "discretization": "implicit"}}}  # fmt: skip
    before = copy.deepcopy(raw)
    cfg = check_study_config(raw)
    assert raw == before
    assert isinstance(cfg, StudyConfig) and check_study_config(cfg) is cfg
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.study.seeds = 4  # type: ignore[misc]
    assert cfg.study.thresholds == (3.0, 0.5) and cfg["study"]["seeds"] == 3
    assert cfg.scenarios[0].joint == 0 and cfg.scenarios[0].name == "joint_bump0"
    assert cfg.discretization == {"tuned": "implicit"}
    assert cfg.with_seeds(2).study.seeds == 2 and cfg.study.seeds == 3
    assert str(MetricKey("delay", 3.0)) == "delay@3" and str(MetricKey("rmse")) == "rmse"
    assert str(MetricKey("first", 0.5)) == "first@0.5"
    with pytest.raises(ValueError, match=r"no metric 'delay'; the metrics are"):
        MetricKey("delay")


URDF = Path(__file__).parents[1] / "data" / "arm3.urdf"
MJCF = """<mujoco model="two_link">
  <option timestep="0.001" integrator="Euler"><flag eulerdamp="disable"/></option>
  <worldbody>
    <body name="upper" pos="0 0 0.5">
      <joint name="shoulder" type="hinge" axis="0 1 0" armature="0.01"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1.0"/>
      <body name="fore" pos="0.3 0 0">
        <joint name="elbow" type="hinge" axis="0 1 0" armature="0.01"/>
        <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.025" mass="0.6"/>
        <site name="tip" pos="0.25 0 0"/>
        <body name="left_finger" pos="0.25 0 0">
          <joint name="grip" type="slide" axis="0 0 1" armature="0.01"/>
          <geom type="box" size="0.01 0.01 0.02" mass="0.05"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_robot_files_and_generic_scenarios(tmp_path):
    """[study] robot = a model file relative to the config (URDF or MJCF); joints by name,
    impacts at a site, presses on a named or the default body (the deepest that is not a
    finger); bad names are refused listing what exists."""
    (tmp_path / "cfgs").mkdir()
    (tmp_path / "cfgs" / "two_link.xml").write_text(MJCF)
    (tmp_path / "cfgs" / "arm3.urdf").write_text(URDF.read_text())
    text = textwrap.dedent("""
        [study]
        robot = "two_link.xml"
        duration = 1.0
        [[scenarios]]
        type = "joint_bump"
        joint = "elbow"
        [[scenarios]]
        type = "impact"
        site = "tip"
        [[scenarios]]
        type = "contact"
        t0 = 0.4
        [gains.FO25]
        K = 25.0
    """)
    (tmp_path / "cfgs" / "s.toml").write_text(text)
    cfg = load_study_config(tmp_path / "cfgs" / "s.toml")
    assert cfg.study.robot == str((tmp_path / "cfgs" / "two_link.xml").resolve())
    bump, hit, press = cfg.scenarios
    assert bump.joint == 1 and hit.body == "fore" and hit.site == "tip"
    assert press.body == "fore"  # the deepest body that is not a finger
    urdf = text.replace('"two_link.xml"', '"arm3.urdf"').replace('"elbow"', '"j3"')
    urdf = urdf.replace('site = "tip"', 'body = "l3"')
    (tmp_path / "cfgs" / "u.toml").write_text(urdf)
    cfg = load_study_config(tmp_path / "cfgs" / "u.toml")
    assert cfg.scenarios[0].joint == 2 and cfg.scenarios[2].body == "l2"  # l3 has no geoms
    for change, message in [
        (('"two_link.xml"', '"nope.xml"'), r"\[study\] robot = 'nope\.xml': no such model file"),
        (('joint = "elbow"', 'joint = "wrist"'), r"joint 'wrist' is not a joint of two_link\.xml; "
                                                 r"its joints are \['shoulder', 'elbow', 'grip'\]"),
        (('site = "tip"', 'site = "toe"'), r"site: two_link\.xml has no site 'toe'"),
        (('t0 = 0.4', 't0 = 0.4\nbody = "hand"'), r"body: two_link\.xml has no body 'hand'; its "
                                                  r"bodies are \['upper', 'fore', 'left_finger'\]"),
    ]:  # fmt: skip
        (tmp_path / "cfgs" / "bad.toml").write_text(text.replace(*change))
        with pytest.raises(StudyConfigError, match=message) as err:
            load_study_config(tmp_path / "cfgs" / "bad.toml")
        assert "\n" not in str(err.value)


@pytest.mark.slow
def test_press_on_the_point_mass_matches_its_static_balance(tmp_path):
    """The contact scenario on the point mass, pressing along its slide (+x): the sphere is
    placed 10 µm from the mass at the reference pose (closed form: centre at 0.05 + GAP +
    radius), the ground truth is one continuous contact (no gap, no sign change) once it
    begins, and once the force ramp has settled it balances the controller's push exactly
    (static: tau_contact = -(F - Kp (q - q0)), Kp the default controller's)."""
    import jax

    import momobs_jax as mo
    from momobs_jax.sim import scenarios

    robot = mo.point_mass(1.0)
    sc = scenarios.check_scenario(
        {"name": "p", "type": "contact", "t0": 0.1, "force": 5.0, "ramp": 0.2,
         "press_direction": [1.0, 0.0, 0.0], "radius": 0.04}, 0, robot, 1.5, "x", ValueError
    )  # fmt: skip
    b = scenarios.build(robot, sc, 1.5, 0.0)
    m = b.plant.mj_model
    gid = [i for i in range(m.ngeom) if m.geom_bodyid[i] == 0][0]
    assert m.geom_pos[gid][0] == pytest.approx(0.05 + scenarios.GAP + 0.04, abs=1e-9)
    assert m.geom_solref[gid][0] >= 2 * robot.dt
    traj = mo.simulate(b.plant, b.reference, b.disturbance, jax.random.PRNGKey(0))
    contact = np.asarray(traj.tau_contact[:, 0])
    t = np.asarray(traj.t)
    on = np.flatnonzero(np.abs(contact) > 1e-3)
    assert on.size and 0.1 < t[on[0]] < 0.3  # touches during the ramp
    held = contact[on[0] :]
    assert np.all(held < 0)  # pushed back along -x, never let go
    kp = float(mo.default_controller(b.plant).kp[0])
    q = np.asarray(traj.q[:, 0])
    static = -(5.0 - kp * (q - q[0]))
    np.testing.assert_allclose(contact[t > 1.2], static[t > 1.2], rtol=2e-3)
