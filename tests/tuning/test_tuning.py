"""Gain tuning under Theorem 1: feasibility by construction, exact gradients, improvement."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import DATA

import momobs_jax as mo
from momobs_jax.tuning import FOParams, SOSMLParams, SOSMParams, from_gains, loss, to_gains, tune
from momobs_jax.tuning.config import ConfigError, load_config, validate
from momobs_jax.tuning.problems import point_mass_problem


def random_delta(rng, shape, linear=True):
    d = [rng.uniform(0, 3, shape) * (rng.uniform(size=shape) > 0.3) for _ in range(4)]
    d[1] = rng.uniform(0, 300, shape)
    if not linear:
        d[2] = d[3] = np.zeros(shape)
    return mo.Delta(*(jnp.asarray(x) for x in d))


@pytest.mark.parametrize("kind", ["SOSML", "SOSM"])
def test_every_tuned_gain_satisfies_theorem1(kind, x64):
    """Property: for 20,000 random (delta, parameters) pairs, with parameters far out in
    every direction, the constructed gains satisfy every inequality (unit-consistent form)."""
    rng = np.random.default_rng(0)
    shape = (20_000,)
    delta = random_delta(rng, shape, linear=kind == "SOSML")
    fields = SOSMLParams._fields if kind == "SOSML" else SOSMParams._fields
    raw = {f: jnp.asarray(rng.uniform(-12, 8, shape)) for f in fields}
    params = SOSMLParams(**raw) if kind == "SOSML" else SOSMParams(**raw)
    margins = mo.theorem1(to_gains(params, delta), delta)
    assert bool(jnp.all(margins.ok)), int(jnp.sum(~margins.ok))


def test_from_gains_inverts_to_gains_and_projects(x64):
    delta = mo.Delta(0.2, 30.0, 0.1, 0.5)
    feasible = mo.min_feasible_gains(delta, safety=1.5)
    back = to_gains(from_gains(feasible, delta, 3), delta)
    for a, b in zip(back, feasible, strict=True):
        np.testing.assert_allclose(a, jnp.broadcast_to(b, (3,)), rtol=1e-9)
    projected = to_gains(from_gains(mo.PAPER_GAINS[1]["SOSML"], delta, 1), delta)
    assert bool(jnp.all(mo.theorem1(projected, delta).ok))
    assert not bool(mo.theorem1(mo.PAPER_GAINS[1]["SOSML"], delta).ok)
    fo = to_gains(from_gains(mo.FirstOrderGains(25.0), delta, 2), delta)
    np.testing.assert_allclose(fo.K, [25.0, 25.0])


@pytest.fixture(scope="module")
def small_problem():
    return point_mass_problem(seeds=4, scenarios=2, lipschitz=10.0, duration=2.0)


@pytest.mark.slow
def test_loss_gradient_equals_central_differences_over_2s(x64):
    """Through a 2-second rollout (2000 samples, 2 scenarios x 2 seeds), d loss / d theta
    by autodiff equals central finite differences, relative error < 1e-3 (smoothed)."""
    problem = point_mass_problem(seeds=2, scenarios=2, lipschitz=10.0, duration=2.0)
    delta = problem.delta
    params = from_gains(mo.min_feasible_gains(delta, safety=1.3), delta, 1)

    @jax.jit
    def f(p):
        return loss(to_gains(p, delta), problem.batch, problem.dt, smoothing=1e-3)

    grad = jax.grad(f)(params)
    for name in params._fields:
        h = 1e-4
        up = params._replace(**{name: getattr(params, name) + h})
        dn = params._replace(**{name: getattr(params, name) - h})
        fd = (f(up) - f(dn)) / (2 * h)
        ad = getattr(grad, name)[0]
        assert abs(float(ad) - float(fd)) <= 1e-3 * abs(float(fd)) + 1e-12, (name, ad, fd)
    fo = FOParams(K=jnp.log(jnp.array([25.0])))
    g = jax.grad(lambda p: loss(to_gains(p, delta), problem.batch, problem.dt))(fo)
    up, dn = FOParams(fo.K + 1e-4), FOParams(fo.K - 1e-4)
    fd = (
        loss(to_gains(up, delta), problem.batch, problem.dt)
        - loss(to_gains(dn, delta), problem.batch, problem.dt)
    ) / 2e-4
    assert float(g.K[0]) == pytest.approx(float(fd), rel=1e-3)


@pytest.mark.slow
def test_tuning_beats_the_paper_and_fo_on_the_point_mass(small_problem):
    """tau_e with Lipschitz bound 10 N/s, the paper's velocity noise: the tuned SOSML
    (certified for delta = (0, 10, 0, 0) on every iterate, Euler-stable) has a lower exact
    loss than the paper's set 1 and than the FO with K_O = 25, on the same batch (the same
    noise); under constraint = "theorem1" its gains satisfy the corrected Theorem 1."""
    p = small_problem
    starts = [mo.PAPER_GAINS[1]["SOSML"]] + [mo.min_feasible_gains(p.delta, s) for s in (1.05, 1.3)]
    result = tune(starts, p.batch, p.dt, p.delta, steps=120, progress=False)
    paper = result.metrics_before["loss"]
    fo25 = tune([mo.FirstOrderGains(25.0)], p.batch, p.dt, p.delta, steps=1, progress=False)
    tuned = result.metrics_after["loss"]
    assert result.constraint == "certificate" and bool(np.all(result.certificate.ok))
    assert bool(np.all(mo.certify(result.gains, p.delta).ok))
    assert bool(np.all(mo.discrete_stability(result.gains, p.dt).ok))
    assert tuned < 0.7 * paper, (tuned, paper)
    assert tuned < 0.5 * fo25.metrics_before["loss"], (tuned, fo25.metrics_before)
    assert result.loss_history.shape[1] == 3 and result.steps >= 1
    assert tuned <= min(result.start_losses) * (1 + 1e-6)  # never worse than where it started
    thm = tune(starts, p.batch, p.dt, p.delta, steps=30, progress=False, constraint="theorem1")
    assert bool(jnp.all(thm.margins.ok)) and thm.certificate is None


def test_config_errors_name_the_fix(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown key 'seedz' in \[problem\]; allowed:"):
        validate({"problem": {"seedz": 3}})
    with pytest.raises(ConfigError, match=r"unknown section \[optimiser\]"):
        validate({"optimiser": {}})
    with pytest.raises(
        ConfigError, match=r"\[optimizer\] steps must be an integer, got '100' \(str\)"
    ):
        validate({"optimizer": {"steps": "100"}})
    with pytest.raises(
        ConfigError,
        match=r"\[observer\] kind must be one of 'FO', 'SOSM', 'SOSML', .*'KFSS', got 'PID'",
    ):
        validate({"observer": {"kind": "PID"}})
    for kind in ("FO", "FFO", "MO2"):  # one form each (the registry says)
        with pytest.raises(ConfigError, match=r"\[observer\] discretization = 'implicit' applies "
                           rf"to SOSM and SOSML only \({kind} has one form\)"):  # fmt: skip
            validate({"observer": {"kind": kind, "discretization": "implicit"}})
    with pytest.raises(ConfigError, match=r"do not apply to robot 'arm7'"):
        validate({"problem": {"robot": "arm7", "mass": 2.0}})
    with pytest.raises(ConfigError, match=r"seeds must be >= 1"):
        validate({"problem": {"seeds": 0}})
    with pytest.raises(
        ConfigError, match=r"\[observer\] compare_fo must be true or false, got 1 \(int\)"
    ):
        validate({"observer": {"compare_fo": 1}})
    bad = tmp_path / "bad.toml"
    bad.write_text("[problem\nrobot = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(FileNotFoundError, match="tuning/configs"):
        load_config(tmp_path / "missing.toml")


def test_example_configs_are_valid(tmp_path):
    import shutil
    import tomllib
    from pathlib import Path

    configs = sorted((Path(__file__).parents[2] / "tuning" / "configs").glob("*.toml"))
    assert {c.stem for c in configs} >= {"point_mass", "arm7_contact_impact", "franka_log"}
    for c in configs:
        log = tomllib.loads(c.read_text()).get("log")
        if log is None:
            load_config(c)
            continue
        # no log ships: the config read beside a file of the name it gives
        shutil.copy(c, tmp_path / c.name)
        (tmp_path / log["path"]).write_text("")
        assert load_config(tmp_path / c.name).log.path == str((tmp_path / log["path"]).resolve())


@pytest.mark.slow
def test_momobs_tune_writes_gains_json(tmp_path, capsys):
    """``momobs tune`` under the default certificate: gains.json holds the gains, their
    certificate (re-checked by load_gains: an edited gain is refused), Euler stability and
    the price of the guarantee (non-increasing as the bound falls, ending with the
    unconstrained loss), and price_of_guarantee.png; under ``constraint = "theorem1"`` the
    gains satisfy the corrected Theorem 1 and set 1's projected start is named diverged."""
    from momobs_jax.apps.cli import main

    cfg = tmp_path / "tiny.toml"
    text = ('[problem]\nrobot = "point_mass"\nduration = 1.0\nseeds = 2\nscenarios = 1\n'
            "lipschitz = 10.0\n[observer]\nsafety = [1.3]\n[optimizer]\nsteps = 20\n")  # fmt: skip
    cfg.write_text(text)
    out = tmp_path / "out"
    assert main(["tune", str(cfg), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "gains.json").read_text())
    assert summary["constraint"] == "certificate" and summary["paper_set1_certified"] is True
    assert "certified on every joint, Euler-stable" in printed and "paper set 1 " in printed
    g = mo.SOSMLGains(*(np.asarray(summary[k]) for k in ("S1", "T1", "S2", "T2")))
    assert bool(np.all(mo.certify(g, (0.0, 10.0, 0.0, 0.0)).ok))
    assert all(summary["certificate"]["ok"]) and all(summary["euler_stable"])
    assert summary["start_names"][0] == "paper set 1"
    assert summary["loss_after"] <= min(summary["start_losses"]) * (1 + 1e-6)
    price = summary["price_of_guarantee"]
    assert price["d2_fraction"] == [1.0, 0.5, 0.2, 0.0, None]
    assert all(a >= b for a, b in zip(price["loss"], price["loss"][1:], strict=False))
    assert price["loss"][0] == pytest.approx(summary["loss_after"], rel=1e-6)
    for png in ("loss.png", "price_of_guarantee.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    mo.load_gains(out / "gains.json")  # the stored certificate re-checks
    edited = dict(summary, S1=[summary["S1"][0] * 0.2])
    (tmp_path / "edited.json").write_text(json.dumps(edited))
    with pytest.raises(mo.GainsFileError, match=r"stored certificate does not prove"):
        mo.load_gains(tmp_path / "edited.json")
    # the corrected Theorem 1 instead, no price curve
    cfg.write_text(text.replace("[observer]\n", '[observer]\nconstraint = "theorem1"\n'
                                "price_levels = []\n"))  # fmt: skip
    assert main(["tune", str(cfg), "--out", str(tmp_path / "thm"), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "(paper set 1, outside Theorem 1's set for this problem's delta)" in printed
    summary = json.loads((tmp_path / "thm" / "gains.json").read_text())
    assert summary["paper_set1_theorem1_ok"] is False and summary["price_of_guarantee"] is None
    assert all(summary["margins"]["ok"]) and summary["certificate"] is None
    # projected onto the set, set 1 gets an S2 that explicit Euler cannot run at 1 kHz: that
    # start's exact loss is the divergence cap, and the line says so
    from momobs_jax.tuning.parametrize import from_gains, to_gains

    d = mo.Delta(*(jnp.full(1, x) for x in (0.0, 10.0, 0.0, 0.0)))
    projected = to_gains(from_gains(mo.PAPER_GAINS[1]["SOSML"], d, 1), d)
    assert not bool(np.any(mo.discrete_stability(projected, 1e-3).ok))
    assert summary["start_losses"][0] == pytest.approx(1e30, rel=1e-6)  # float32 1e30
    assert "paper set 1 1e+30 (diverged: the estimate is not finite)" in printed
    for key in ("S1", "T1", "S2", "T2"):
        assert len(summary[key]) == 1 and summary[key][0] > 0
    assert summary["delta"]["d2"] == [10.0]
    assert {"loss_before", "loss_after", "margins", "first_order"} <= set(summary)
    # a bad config fails before any compute, with the message on stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[problem]\nrobot = 'arm9'\n")
    assert main(["tune", str(bad), "--out", str(tmp_path / "o2")]) == 2
    assert not (tmp_path / "o2").exists()


TUNED_DIR = Path(mo.__path__[0]) / "studies" / "tuned"
SHIPPED = sorted(str(p) for p in TUNED_DIR.glob("*.json"))
#: the other families' sets, tuned on arm7's problem (`momobs tune ... --observer KIND`)
SHIPPED_LINEAR = [p for p in SHIPPED if json.loads(open(p).read())["observer"] != "SOSML"]
SHIPPED_SOSML = [p for p in SHIPPED if p not in SHIPPED_LINEAR]


@pytest.mark.parametrize("path", SHIPPED_LINEAR, ids=lambda p: p.rsplit("/", 1)[-1])
def test_shipped_linear_observer_gains_are_stable_and_beat_their_defaults(path):
    """Each family's shipped arm7 set: read back checked, explicit Euler stable at 1 kHz
    (recomputed from its poles), its poles those the file records as stable, the tuned
    exact loss at most 0.5 x the family's default gains on the same problem and no worse
    than any start, tuned on the SOSML's problem (the same config), and the demo and the
    comparison study read it as it is."""
    data = json.loads(open(path).read())
    gains, meta = mo.load_gains(path)
    kind = data["observer"]
    assert path.endswith(f"arm7_{kind}.json") and data["joints"] == 7
    assert bool(np.all(mo.discrete_stability(gains, 1e-3).ok)) and all(data["euler_stable"])
    radius = np.max(np.abs(mo.discrete_poles(gains, 1e-3)), axis=-1)
    np.testing.assert_allclose(radius, data["euler_spectral_radius"], rtol=1e-6)
    assert data["loss_after"] <= 0.5 * data["loss_before"] and data["before"] == "default gains"
    assert data["loss_after"] <= min(data["start_losses"]) * (1 + 1e-6)
    sosml = json.loads((TUNED_DIR / "arm7_contact_impact.json").read_text())
    assert data["problem"] == sosml["problem"]
    for study in ("demo", "observers"):
        cfg = mo.load_study_config(mo.__path__[0] + f"/studies/{study}.toml")
        read = cfg["gains"][f"{kind}_tuned"]
        for f in gains._fields:
            np.testing.assert_allclose(np.asarray(getattr(read, f)), data[f], rtol=1e-12)


@pytest.mark.parametrize("path", SHIPPED_SOSML, ids=lambda p: p.rsplit("/", 1)[-1])
def test_shipped_tuned_gains_are_certified_euler_stable_and_beat_set1(path, x64):
    """The gain sets the project ships (the tuner's own gains.json, as written) are certified
    on every joint for the delta they were tuned for (a fresh search, and the stored
    certificate re-checked), explicit ones keep Euler stable at the 1 kHz they run at, and
    the tuned exact loss is at most 0.8 x the paper's set 1 on the same problem and no worse
    than any start."""
    data = json.loads(open(path).read())
    assert data["observer"] == "SOSML" and data["constraint"] == "certificate"
    g = mo.SOSMLGains(*(np.asarray(data[k], dtype=float) for k in ("S1", "T1", "S2", "T2")))
    delta = tuple(np.asarray(data["delta"][k], dtype=float) for k in ("d1", "d2", "d3", "d4"))
    assert bool(np.all(mo.certify(g, delta).ok))
    stored = data["certificate"]
    again = mo.verify_certificate(g, delta, np.asarray(stored["P"]), np.asarray(stored["tau"]))
    assert bool(np.all(again.ok)) and np.allclose(again.rate, stored["rate"])
    mo.load_gains(path)  # re-checks the same certificate
    if data["discretization"] == "explicit":
        assert bool(np.all(mo.discrete_stability(g, 1e-3).ok))
        assert all(data["euler_stable"])
    assert data["loss_after"] <= 0.8 * data["loss_before"]  # the paper's set 1, as published
    assert data["loss_after"] <= min(data["start_losses"]) * (1 + 1e-6)  # float32 sums
    price = data["price_of_guarantee"]["loss"]
    assert all(a >= b for a, b in zip(price, price[1:], strict=False))  # non-increasing


@pytest.mark.parametrize("name", ["point_mass", "arm7_contact_impact"])
def test_shipped_implicit_sosml_is_no_worse_than_the_explicit(name):
    """Both shipped configs tuned twice: the implicit SOSML's exact loss is at most the
    explicit one's (each on its own observer, the same problem)."""
    explicit = json.loads((TUNED_DIR / f"{name}.json").read_text())
    implicit = json.loads((TUNED_DIR / f"{name}_implicit.json").read_text())
    assert explicit["discretization"] == "explicit" and implicit["discretization"] == "implicit"
    assert explicit["problem"] == implicit["problem"]
    assert implicit["loss_after"] <= explicit["loss_after"]


def test_demo_study_reads_the_shipped_arm7_gains():
    cfg = mo.load_study_config(mo.__path__[0] + "/studies/demo.toml")
    data = json.loads(open(mo.__path__[0] + "/studies/tuned/arm7_contact_impact.json").read())
    tuned = cfg["gains"]["SOSML_tuned"]
    for k in ("S1", "T1", "S2", "T2"):
        np.testing.assert_allclose(np.asarray(getattr(tuned, k)), data[k], rtol=1e-12)


def test_euler_penalty_marks_exactly_the_unstable_linear_parts():
    """The tuning loss's penalty is 0 where explicit Euler's linear part is stable with margin
    (det of the error map 1 - dt T2 + dt^2 S2 below 1 - 0.1 dt T2) and grows past it."""
    from momobs_jax.tuning.loss import euler_penalty

    dt = 1e-3
    T2 = np.array([0.5, 2.5, 80.0, 3.0])
    S2 = np.array([27.0, 2235.0, 1600.0, 9400.0])
    pen = np.array(
        [
            float(euler_penalty(mo.SOSMLGains(80.0, 17.9, s, t), dt))
            for s, t in zip(S2, T2, strict=True)
        ]
    )
    det = 1 - dt * T2 + dt**2 * S2
    np.testing.assert_allclose(pen, np.maximum(dt * S2 / T2 - 0.9, 0), rtol=1e-6)
    assert np.all((pen > 0) == (det > 1 - 0.1 * dt * T2))
    assert pen[3] > 0 and det[3] > 1  # the set the tuner reached without the penalty
    assert float(euler_penalty(mo.FirstOrderGains(25.0), dt)) == 0.0


def test_tuning_config_is_typed_and_params_keep_the_gains_order(tmp_path):
    """One loader for studies and tuning: a frozen TuningConfig, its input untouched, the
    robot a model file relative to the config with [[scenarios]] checked as a study's; the
    tuner's parameters list their fields in the gains' order."""
    import copy
    import dataclasses

    raw = {"problem": {"robot": "point_mass", "seeds": 2}, "observer": {"safety": [1.5]}}
    before = copy.deepcopy(raw)
    cfg = validate(raw)
    assert raw == before and cfg.problem.seeds == 2 and cfg.observer.safety == (1.5,)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.problem.seeds = 3  # type: ignore[misc]
    assert SOSMLParams._fields == mo.SOSMLGains._fields
    assert SOSMParams._fields == mo.SOSMGains._fields
    (tmp_path / "arm3.urdf").write_text(
        (Path(__file__).parents[1] / "data" / "arm3.urdf").read_text()
    )
    text = ('[problem]\nrobot = "arm3.urdf"\nduration = 0.8\nlipschitz = 20.0\n'
            '[[scenarios]]\ntype = "joint_bump"\njoint = "j2"\nt0 = 0.3\n')  # fmt: skip
    (tmp_path / "t.toml").write_text(text)
    cfg = load_config(tmp_path / "t.toml")
    assert cfg.problem.robot == str((tmp_path / "arm3.urdf").resolve())
    assert cfg.scenarios[0].joint == 1 and cfg.scenarios[0].type == "joint_bump"
    (tmp_path / "bad.toml").write_text(text.replace('"j2"', '"j9"'))
    with pytest.raises(ConfigError, match=r"\[\[scenarios\]\]\[0\] 'joint_bump0' joint 'j9' is "
                       r"not a joint of arm3"):  # fmt: skip
        load_config(tmp_path / "bad.toml")
    with pytest.raises(ConfigError, match=r"\[\[scenarios\]\] apply to robots other than"):
        validate({"scenarios": [{"type": "free"}]})


@pytest.mark.slow
def test_robot_problem_is_built_from_the_named_scenarios():
    """The tuning batch of a robot comes from the scenarios studies run: a smooth bump on
    joint j2 of the URDF arm3, holding still, gives a ground truth equal to the bump's
    closed form on that joint (the arm is free: no contact) and 0 on the others."""
    from momobs_jax.tuning.problems import robot_problem

    path = DATA / "arm3.urdf"
    sc = {"name": "b", "type": "joint_bump", "joint": "j2", "t0": 0.3, "width": 0.2,
          "amplitude": 2.0}  # fmt: skip
    p = robot_problem(str(path), [sc], duration=0.8, seeds=2, noise_power=0.0, lipschitz=20.0)
    t = np.arange(round(0.8 / p.dt)) * p.dt  # the URDF's own timestep
    bump = np.where((t >= 0.3) & (t < 0.5), 2.0 * np.sin(np.pi * (t - 0.3) / 0.2) ** 2, 0.0)
    truth = np.asarray(p.batch.tau_ext)
    assert truth.shape == (2, t.size, 3) and p.n == 3
    np.testing.assert_allclose(truth[:, :, 1], np.broadcast_to(bump, (2, t.size)), atol=1e-5)
    np.testing.assert_allclose(truth[:, :, [0, 2]], 0.0, atol=1e-5)
    onset = np.asarray(p.batch.onset[0])
    assert onset[(t >= 0.3) & (t < 0.35)].all() and not onset[t < 0.3].any()


def test_a_step_leaving_the_certified_set_is_refused():
    """The certified step: per joint, the optimiser's step is halved until the gains are
    certified at delta and Euler-stable; a joint whose every trial fails does not move. The
    certificate carried with the new gains re-verifies. Under "none" the same step passes
    (no certificate asked), and an Euler-unstable step is refused there too."""
    from momobs_jax.tuning.feasible import accept, start_certificates

    delta = mo.Delta(*(jnp.full(3, x) for x in (0.0, 50.0, 0.0, 0.0)))
    set1 = mo.PAPER_GAINS[1]["SOSML"]
    old = jax.tree.map(lambda x: x[None], from_gains(set1, delta, 3, "certificate"))  # (1, 3)
    carried = start_certificates(old, delta, 1e-3, "certificate", "explicit", ["set 1"])
    # joint 0: S1 80 -> 30 (below d2 = 50: no certificate can exist there); joint 1: 80 -> 85
    # (certified); joint 2: S1 -> 1 (every halving still below 50: the joint stays)
    cand = old._replace(S1=jnp.log(jnp.array([[30.0, 85.0, 0.5]])))
    params, new, alpha = accept(old, cand, carried, delta, 1e-3, "certificate", "explicit")
    g = to_gains(params, delta, "certificate")
    assert alpha[0, 1] == 1.0 and 0.0 < alpha[0, 0] < 1.0 and alpha[0, 2] == 0.0
    np.testing.assert_allclose(g.S1[0, 2], 80.0, rtol=1e-6)  # unmoved
    assert 50.0 < float(g.S1[0, 0]) < 80.0
    assert bool(np.all(mo.certify(g, delta).ok))
    assert bool(np.all(mo.verify_certificate(g, delta, new.P, new.tau).ok))
    free, _, alpha = accept(old, cand, carried, delta, 1e-3, "none", "explicit")
    assert np.all(alpha == 1.0)
    unstable = old._replace(S2=jnp.log(jnp.full((1, 3), 1e6)))  # dt^2 S2 = 1 > dt T2
    _, _, alpha = accept(old, unstable, carried, delta, 1e-3, "none", "explicit")
    assert np.all(alpha < 1.0)
    _, _, alpha = accept(old, unstable, carried, delta, 1e-3, "none", "implicit")
    assert np.all(alpha == 1.0)  # backward Euler is stable for any gains


def test_starts_are_inside_the_constraint_and_say_what_was_left_out():
    """Set 1 starts where it is certified; beyond its bound it is left out (with the reason)
    and rescaled in the unit of p~ until it is certified; with nothing feasible, one line."""
    from momobs_jax.tuning.starts import choose_starts

    n, dt = 2, 1e-3
    delta = lambda d2: mo.Delta(*(jnp.full(n, x) for x in (0.0, d2, 0.0, 0.0)))  # noqa: E731
    st = choose_starts("SOSML", delta(50.0), dt, n, "certificate", "explicit", (1.3,))
    assert st.names[0] == "paper set 1"
    st = choose_starts("SOSML", delta(400.0), dt, n, "certificate", "explicit", (1.3,))
    assert "paper set 1" not in st.names and "paper set 1 rescaled" in st.names
    assert ("paper set 1", "not certified for this delta on joint(s) [0, 1]") in st.skipped
    scaled = st.gains[st.names.index("paper set 1 rescaled")]
    assert bool(np.all(mo.certify(scaled, delta(400.0)).ok))
    np.testing.assert_allclose(scaled.S2, 1600.0)  # the linear gains are set 1's
    assert float(scaled.S1[0]) > 400.0
    # the smallest scale 2^(k/2) that certifies: one step smaller does not (on any joint)
    from momobs_jax.tuning.starts import rescaled

    a = np.asarray(scaled.S1) / 80.0
    np.testing.assert_allclose(np.log2(a) * 2, np.round(np.log2(a) * 2), atol=1e-9)
    smaller = rescaled(mo.PAPER_GAINS[1]["SOSML"], a / np.sqrt(2))
    assert not np.any(mo.certify(smaller, delta(400.0)).ok)
    with pytest.raises(ValueError, match=r"no start is feasible under constraint = "
                       r"'certificate'.*unstable under explicit Euler"):  # fmt: skip
        choose_starts("SOSML", delta(400.0), 0.05, n, "certificate", "explicit", (1.3,))


@pytest.mark.parametrize("chunk", [pytest.param(1, marks=pytest.mark.slow), 8])
def test_swept_start_checks_in_loss_order_and_picks_what_the_whole_family_would(
    small_problem, chunk
):
    """The swept family's start: per joint, the certified member of lowest exact loss. It is
    checked a few members at a time in order of loss; the pick equals the brute force (every
    member checked), at a bound where the best members by loss are not certified."""
    from momobs_jax.tuning.feasible import check
    from momobs_jax.tuning.loss import DEFAULT_WEIGHTS
    from momobs_jax.tuning.starts import family, swept_start

    p = small_problem
    delta = mo.Delta(*(jnp.full(p.n, x) for x in (0.0, 10.0, 0.0, 0.0)))
    best, losses = swept_start("SOSML", delta, p.dt, p.n, "certificate", "explicit", p.batch,
                               DEFAULT_WEIGHTS, chunk=chunk)  # fmt: skip
    fam = family("SOSML", delta, p.n, p.dt)
    ok, _ = check(fam, delta, p.dt, "certificate", "explicit")
    brute = np.argmin(np.where(ok, losses, np.inf), axis=0)
    assert not ok[np.argmin(losses, axis=0), np.arange(p.n)].all()  # the search is needed
    for name in fam._fields:
        np.testing.assert_array_equal(
            np.asarray(getattr(best, name)), np.asarray(getattr(fam, name))[brute, np.arange(p.n)]
        )


@pytest.mark.parametrize("kind", ["FFO", "MO2"])
def test_linear_observers_tune_from_their_defaults(small_problem, kind):
    """The filtered and second-order observers tune like any other: starts from their
    defaults (and a family of them scaled), no certificate (no Theorem 1 for them), every
    iterate Euler-stable, and the result never worse than the best start on the exact
    loss; on this problem the steps improve on it."""
    from momobs_jax.tuning.starts import choose_starts

    p = small_problem
    st = choose_starts(kind, p.delta, p.dt, 1, "certificate", "explicit", batch=p.batch)
    assert st.names[0] == "default gains"
    result = tune(st.gains, p.batch, p.dt, p.delta, steps=25, progress=False, smoothing=1e-4)
    assert result.certificate is None and result.margins is None
    assert bool(np.all(mo.discrete_stability(result.gains, p.dt).ok))
    assert result.metrics_after["loss"] <= min(result.start_losses) * (1 + 1e-6)
    assert result.metrics_after["loss"] < 0.99 * min(result.start_losses)
