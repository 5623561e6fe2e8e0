"""momobs tune's run folder: nonsense refused before the folder exists, study folders and
files refused, non-finite results never written, a killed run resumed bit-identical, a
folder resumed only by its own run, on its own simulator, with its robot file by content."""

import json
import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import PM_MAIN, cli_run, robot_folder, step_inputs

import momobs_jax as mo

DT = 1e-3


# --- 4. momobs tune -----------------------------------------------------------------------
TUNE = ('[problem]\nrobot = "point_mass"\nduration = 1.0\nseeds = 1\nscenarios = 1\n'
        "lipschitz = 10.0\n[observer]\nsafety = [1.3]\ncompare_fo = false\n"
        "[optimizer]\nsteps = 20\n")  # fmt: skip


@pytest.mark.parametrize(
    "extra,message",
    [
        ("noise_power = -1.0", r"\[problem\] noise_power must be >= 0 and <= 0\.01, got -1\.0"),
        ("noise_power = nan", r"\[problem\] noise_power must be a finite number, got nan"),
        ("settle = 1.5", r"\[problem\] settle must be >= 0 and < 1, got 1\.5"),
        ("mass = -1.0", r"\[problem\] mass must be > 0, got -1\.0"),
        ("duration = -1.0", r"\[problem\] duration must be > 0, got -1\.0"),
        (
            "lipschitz = 1e12",
            r"\[problem\] lipschitz must be > 0 and <= 1e\+06, got "
            r"1000000000000\.0",
        ),
    ],
)
def test_tune_nonsense_is_refused_before_out_exists(extra, message, tmp_path, capsys):
    key = extra.split(" =")[0]
    text = re.sub(rf"\n{key} = [^\n]*\n", "\n", TUNE)  # the case gives it
    text = text.replace("[problem]\n", f"[problem]\n{extra}\n")
    cfg = tmp_path / "t.toml"
    cfg.write_text(text)
    rc, err = cli_run(["tune", cfg, "--out", tmp_path / "out"], capsys)
    assert rc == 2 and len(err) == 1 and re.search(message, err[0]) and str(cfg) in err[0], err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_tune_refuses_a_study_folder_a_file_and_a_full_folder(whole, tmp_path, capsys):
    cfg = tmp_path / "t.toml"
    cfg.write_text(TUNE)
    study = whole[1]
    before = {p: p.read_bytes() for p in study.rglob("*") if p.is_file()}
    rc, err = cli_run(["tune", cfg, "--out", study], capsys)
    assert rc == 2 and err == [f"momobs tune: error: {study} holds a study (manifest.json); "
                               "choose another --out folder"]  # fmt: skip
    assert {p: p.read_bytes() for p in study.rglob("*") if p.is_file()} == before
    rc, err = cli_run(["tune", cfg, "--out", cfg], capsys)
    assert rc == 2 and "is a file, not a folder" in err[0]
    full = tmp_path / "full"
    full.mkdir()
    (full / "notes.txt").write_text("mine")
    rc, err = cli_run(["tune", cfg, "--out", full], capsys)
    assert rc == 2 and "is not empty and holds no tuning run" in err[0]


def test_tune_non_finite_results_are_not_written(tmp_path):
    from momobs_jax.tuning.config import ConfigError
    from momobs_jax.tuning.run import _check_result

    class Fake:
        gains = mo.SOSMLGains(*(np.array([1.0]),) * 3, np.array([np.nan]))
        metrics_after = metrics_before = {"loss": 1.0}

    with pytest.raises(ConfigError, match=r"gains \['T2'\].*nothing written to .*gains\.json"):
        _check_result("SOSML", Fake, tmp_path)
    Fake.gains = mo.SOSMLGains(*(np.array([1.0]),) * 4)
    Fake.metrics_after = {"loss": float("nan")}
    with pytest.raises(ConfigError, match=r"losses \[nan, 1\.0\]"):
        _check_result("SOSML", Fake, tmp_path)


@pytest.fixture(scope="module")
def tune_problem():
    """Two noisy 20 N steps on the point mass (explicit Euler, no MJX): a small batch."""
    from momobs_jax.tuning.loss import Batch
    from momobs_jax.tuning.problems import Problem

    inputs, tau_e = step_inputs(T=600)
    rng = np.random.default_rng(0)
    p = np.stack([np.asarray(inputs.p)] * 2) + 1e-4 * rng.standard_normal((2, 600, 1))
    z = jnp.zeros((2, 600, 1), jnp.float32)
    truth = jnp.asarray(np.broadcast_to(tau_e[None, :, None], (2, 600, 1)), jnp.float32)
    t = np.arange(600) * DT
    w = lambda m: jnp.asarray(np.broadcast_to(m, (2, 600)), jnp.float32)  # noqa: E731
    batch = Batch(mo.ObserverInput(z, z, jnp.asarray(p, jnp.float32)), truth, w(t > 0.2),
                  w(t < 0.1), w((t >= 0.1) & (t < 0.15)))  # fmt: skip
    return Problem(batch, DT, mo.delta_from_lipschitz(10.0), 1, "two steps")


@pytest.mark.slow
def test_tune_killed_resumes_bit_identical(tune_problem, tmp_path):
    """A tune stopped after 10 of 20 steps (its checkpoint written) and run again ends with
    the gains, history and losses of an uninterrupted run; a corrupt or foreign checkpoint
    is named, set aside and the run starts over."""
    from momobs_jax.tuning.optimize import tune

    p = tune_problem
    starts = [mo.PAPER_GAINS[1]["SOSML"], mo.min_feasible_gains(p.delta, 1.3)]
    kw = dict(steps=20, progress=False, smoothing=1e-4)
    whole = tune(starts, p.batch, p.dt, p.delta, **kw)
    ck = tmp_path / "checkpoint.npz"
    assert tune(starts, p.batch, p.dt, p.delta, checkpoint=ck, stop_after=13, **kw) is None
    assert ck.is_file()
    resumed = tune(starts, p.batch, p.dt, p.delta, checkpoint=ck, **kw)
    for a, b in zip(resumed.gains, whole.gains, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(resumed.loss_history, whole.loss_history)
    assert resumed.metrics_after == whole.metrics_after and resumed.steps == whole.steps
    ck.write_bytes(ck.read_bytes()[:100])  # truncated
    with pytest.warns(UserWarning, match=r"checkpoint\.npz: unreadable .*set aside as "
                      r"checkpoint\.npz\.bad, starting over"):  # fmt: skip
        again = tune(starts, p.batch, p.dt, p.delta, checkpoint=ck, **kw)
    np.testing.assert_array_equal(again.loss_history, whole.loss_history)
    with pytest.warns(UserWarning, match="belongs to another tuning run.*checkpoint.npz.bad1"):
        tune(starts[:1], p.batch, p.dt, p.delta, checkpoint=ck, stop_after=0, **kw)
    assert (tmp_path / "checkpoint.npz.bad").is_file()  # the first one kept
    # this run's identity over a loop state of other shapes (an older layout): set aside
    assert tune(starts, p.batch, p.dt, p.delta, checkpoint=ck, stop_after=10, **kw) is None
    with np.load(ck) as z:
        fields = dict(z)
    fields["leaf0"] = fields["leaf0"][:1]
    np.savez(ck, **fields)
    with pytest.warns(UserWarning, match="other shapes than this run's.*checkpoint.npz.bad2"):
        again = tune(starts, p.batch, p.dt, p.delta, checkpoint=ck, **kw)
    np.testing.assert_array_equal(again.loss_history, whole.loss_history)


def test_tune_out_folder_resumes_only_its_own_run(tmp_path):
    from momobs_jax.tuning.config import ConfigError, validate
    from momobs_jax.tuning.storage import prepare_out

    out = tmp_path / "t"
    cfg = validate({"problem": {"seeds": 1}})
    prepare_out(out, cfg)
    (out / "checkpoint_SOSML.npz").write_bytes(b"x")
    prepare_out(out, cfg)  # the same run: accepted (it resumes from its checkpoints)
    with pytest.raises(ConfigError, match=r"holds another tuning run .*nothing was touched"):
        prepare_out(out, validate({"problem": {"seeds": 2}}))
    (out / "tune.json").write_text("{")
    with pytest.raises(ConfigError, match=r"tune\.json is corrupt"):
        prepare_out(out, cfg)


def test_tune_under_auto_resumes_on_the_simulator_it_began_with(tmp_path):
    """A run begun on MJX (as auto takes it on an accelerator host) and resumed where auto
    takes MuJoCo C (here): it resumes on MJX; a new folder keeps auto."""
    from momobs_jax.sim import native
    from momobs_jax.tuning.config import ConfigError, validate
    from momobs_jax.tuning.storage import prepare_out, resume_simulator

    assert native.resolve_backend("auto") == "mujoco"
    out = tmp_path / "t"
    prepare_out(out, validate({"problem": {"seeds": 1, "simulator": "mjx"}}))
    auto = validate({"problem": {"seeds": 1}})
    with pytest.raises(ConfigError, match="holds another tuning run"):
        prepare_out(out, auto)  # auto alone would be MuJoCo C: another run
    resumed = resume_simulator(auto, out)
    assert resumed.problem.simulator == "mjx"
    prepare_out(out, resumed)
    assert resume_simulator(auto, tmp_path / "new").problem.simulator == "auto"
    assert resume_simulator(validate({"problem": {"seeds": 2}}), out).problem.simulator == "auto"


def test_tune_folder_follows_its_robot_file_by_content(tmp_path, monkeypatch):
    """tune.json identifies a robot model file by its content: the run resumes after the
    model's folder (with the config) moved, an edited model is another run, and a run begun
    with the path-based identity still resumes."""
    from momobs_jax.tuning import storage as tune_storage
    from momobs_jax.tuning.config import ConfigError, load_config

    robot_folder(tmp_path / "a")
    (tmp_path / "a" / "t.toml").write_text(
        '[problem]\nrobot = "pm.xml"\nseeds = 1\n[[scenarios]]\ntype = "joint_bump"\n'
    )
    out = tmp_path / "run"
    tune_storage.prepare_out(out, load_config(tmp_path / "a" / "t.toml"))
    shutil.move(tmp_path / "a", tmp_path / "b")
    moved = load_config(tmp_path / "b" / "t.toml")
    tune_storage.prepare_out(out, moved)  # the same run: accepted
    (tmp_path / "b" / "pm.xml").write_text(
        PM_MAIN.replace('name="mass"', 'name="mass" pos="0 0 1"')
    )
    with pytest.raises(ConfigError, match="holds another tuning run"):
        tune_storage.prepare_out(out, load_config(tmp_path / "b" / "t.toml"))
    (tmp_path / "b" / "pm.xml").write_text(PM_MAIN)
    old = tmp_path / "old"  # a run from before: its tune.json hash by path
    identity = tune_storage._config_hash
    with monkeypatch.context() as m:
        m.setattr(tune_storage, "_config_hash", lambda cfg, **_: identity(cfg, by_path=True))
        tune_storage.prepare_out(old, moved)
    legacy = json.loads((old / "tune.json").read_text())["config_hash"]
    assert legacy == identity(moved, by_path=True) != identity(moved)
    tune_storage.prepare_out(old, moved)  # resumes


@pytest.mark.slow
def test_tune_steps_are_optax_adam_and_share_one_compiled_step(tune_problem, monkeypatch):
    """tune's step is optax's Adam at exponential_decay(rate, steps, 0.1) (the reference
    here: make_step with that optimiser, looped by hand), compiled once for every call of a
    run: another delta, rate or step budget reuses it, and with the starts padded (as on a
    GPU) two and three starts share one program with the same losses as unpadded."""
    import optax

    from momobs_jax.tuning import from_gains, optimize
    from momobs_jax.tuning.optimize import _adam_step, _exact_losses, make_step, tune

    p = tune_problem
    starts = [mo.PAPER_GAINS[1]["SOSML"], mo.min_feasible_gains(p.delta, 1.3)]
    kw = dict(constraint="theorem1", progress=False, smoothing=1e-4, eval_every=100)
    res = tune(starts, p.batch, p.dt, p.delta, steps=6, learning_rate=0.2, **kw)
    opt = optax.adam(optax.exponential_decay(0.2, transition_steps=6, decay_rate=0.1))
    _, update = make_step(p.batch, p.dt, res.delta, opt, smoothing=1e-4, constraint="theorem1")
    params = jax.tree.map(lambda *x: jnp.stack(x),
                          *[from_gains(g, res.delta, 1, "theorem1") for g in starts])  # fmt: skip
    state, values = opt.init(params), []
    for _ in range(6):
        params, state, v = update(params, state)
        values.append(np.asarray(v))
    np.testing.assert_allclose(res.loss_history, np.stack(values), rtol=2e-5)

    compiled = _adam_step._cache_size(), _exact_losses._cache_size()
    other = p.delta._replace(d2=0.5 * np.asarray(p.delta.d2))
    tune(starts, p.batch, p.dt, other, steps=3, learning_rate=0.1, **kw)
    assert (_adam_step._cache_size(), _exact_losses._cache_size()) == compiled

    monkeypatch.setattr(optimize, "_start_multiple", lambda: 4)
    padded = tune(starts, p.batch, p.dt, p.delta, steps=6, learning_rate=0.2, **kw)
    np.testing.assert_allclose(padded.loss_history, res.loss_history, rtol=1e-5)
    np.testing.assert_allclose(padded.start_losses, res.start_losses, rtol=1e-5)
    compiled = _adam_step._cache_size()
    three = tune([*starts, starts[0]], p.batch, p.dt, p.delta, steps=2, **kw)
    assert _adam_step._cache_size() == compiled and three.loss_history.shape == (2, 3)
