"""Fault injection (issue 12): every way a user, a crash or a second process can feed the
observers, studies and tuning something wrong, and what happens: refused before any
compute with a one-line message naming the argument, key or file (exit code 2 from the
command line), or recovered with nothing lost."""

import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.apps import cli
from momobs_jax.studies.runner import (
    StudyConfigError,
    StudyWarning,
    _write_chunk,
    check_study_config,
    config_hash,
    load_study,
    run_study,
)
from momobs_jax.theory.stability import DiscretizationWarning, discrete_stability, warn_unstable

DT = 1e-3
SET1 = mo.SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0)
GOOD = mo.ObserverInput(jnp.zeros((10, 2)), jnp.zeros((10, 2)), jnp.zeros((10, 2)))


def one_line(err) -> str:
    text = str(err.value if hasattr(err, "value") else err)
    assert "\n" not in text.strip(), text
    return text


def step_inputs(T=3000, amplitude=20.0, t_step=0.1):
    """A point mass pushed by a step (explicit Euler, the observers' exact plant)."""
    t = np.arange(T) * DT
    tau_e = np.where(t >= t_step, amplitude, 0.0)
    p = np.concatenate([[0.0], np.cumsum(tau_e[:-1]) * DT])[:, None]
    z = jnp.zeros((T, 1), jnp.float32)
    return mo.ObserverInput(z, z, jnp.asarray(p, jnp.float32)), tau_e


# --- 5. explicit-Euler instability --------------------------------------------------------
def test_first_order_stability_limit_matches_simulation():
    """K dt < 2 is the FO's limit: K = 1990 converges to the 20 N step, K = 2010 diverges
    (the issue's K = 2001 returned 153 N); the warning fires for the second only."""
    inputs, _ = step_inputs()
    with warnings.catch_warnings():
        warnings.simplefilter("error", DiscretizationWarning)
        est = mo.observe(mo.FirstOrderGains(1990.0), inputs, DT).tau_ext
    assert abs(float(est[-1, 0]) - 20.0) < 0.1
    with pytest.warns(DiscretizationWarning, match=r"K\*dt < 2 \(K < 2000"):
        est = mo.observe(mo.FirstOrderGains(2010.0), inputs, DT).tau_ext
    assert not abs(float(est[-1, 0])) < 1e6  # diverged (or overflowed)
    s = discrete_stability(mo.FirstOrderGains(jnp.array([1990.0, 2001.0])), DT)
    np.testing.assert_allclose(s.radius, [0.99, 1.001], rtol=1e-9)
    assert s.ok.tolist() == [True, False]


def test_sosml_linear_stability_matches_jury_and_simulation():
    """400 random (dt T2, dt^2 S2): the spectral radius agrees with Jury's conditions
    (0 < b < a, b > 2a - 4) and with a direct simulation of the observer on a 20 N step:
    every radius < 0.98 converges and never diverges, every radius > 1.02 diverges."""
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0.01, 5, 400), rng.uniform(0.001, 3, 400)
    s = discrete_stability(mo.SOSMLGains(1.0, 1.0, b / DT**2, a / DT), DT)
    jury = (b < a) & (b > 2 * a - 4)
    clear = np.abs(s.radius - 1) > 1e-6
    np.testing.assert_array_equal(s.ok[clear], jury[clear])
    inputs, _ = step_inputs()
    gains = mo.SOSMLGains(jnp.ones(400), jnp.ones(400), jnp.asarray(b / DT**2), jnp.asarray(a / DT))
    axes = (mo.SOSMLGains(0, 0, 0, 0),)
    est = np.asarray(jax.jit(jax.vmap(lambda g: mo.observe(g, inputs, DT).tau_ext[:, 0],
                                      in_axes=axes))(gains))  # fmt: skip
    diverged = ~np.all(np.isfinite(est), axis=1) | (np.abs(est).max(axis=1) > 1e4)
    assert s.radius.min() < 0.98 and s.radius.max() > 1.02
    assert not diverged[s.radius < 0.98].any()
    assert diverged[s.radius > 1.02].all()
    # critically damped (set 1: S2 = T2^2/4): a double root 1 - dt T2 / 2, stable to T2 = 4/dt
    assert float(discrete_stability(SET1, DT).radius) == pytest.approx(1 - DT * 80 / 2)
    crit = discrete_stability(mo.SOSMLGains(1.0, 1.0, np.array([3990.0, 4010.0]) ** 2 / 4,
                                            np.array([3990.0, 4010.0])), DT)  # fmt: skip
    assert crit.ok.tolist() == [True, False]


def test_sliding_mode_terms_chatter_but_never_diverge():
    """The nonlinear part is bounded for any gains (the module's claim): S1 = 1e6 at
    1 kHz chatters by about 2 dt S1, finite; no warning (chattering is not instability)."""
    inputs, _ = step_inputs()
    for S1 in (1e5, 1e6):
        g = mo.SOSMLGains(S1, 1e3, 1600.0, 80.0)
        with warnings.catch_warnings():
            warnings.simplefilter("error", DiscretizationWarning)
            est = np.asarray(mo.observe(g, inputs, DT).tau_ext[-500:, 0])
        chatter = float(discrete_stability(g, DT).chatter)
        assert chatter == pytest.approx(DT * S1)
        assert np.all(np.isfinite(est)) and 0.5 * chatter < np.ptp(est) < 3 * chatter
    sosm = discrete_stability(mo.SOSMGains(1e9, 1e5), DT)
    assert bool(sosm.ok) and np.isnan(sosm.radius)


def test_unstable_gains_warn_in_observe_stats_and_not_on_tracers():
    inputs, tau_e = step_inputs(T=200)
    truth = jnp.asarray(tau_e, jnp.float32)[:, None]
    w = jnp.ones(200)
    with pytest.warns(DiscretizationWarning, match="FirstOrderGains"):
        mo.observe_stats(mo.FirstOrderGains(jnp.array([[25.0], [2500.0]])), inputs, truth, w, w,
                         DT, fused=False)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error", DiscretizationWarning)
        jax.jit(lambda k: warn_unstable(mo.FirstOrderGains(k), DT))(2500.0)  # tracer: silent


# --- 6. values inside jit: debug=True gives the eager message ---------------------------
def _last_line(fn) -> str:
    with pytest.raises(Exception) as err:
        jax.block_until_ready(fn())
    return str(err.value).strip().splitlines()[-1]


@pytest.mark.parametrize(
    "case",
    [
        "nan_input",
        "negative_S1",
        "negative_dt",
    ],
)
def test_debug_inside_jit_reads_like_the_eager_check(case):
    p = GOOD.p.at[3, 0].set(jnp.nan)
    gains, inputs, dt = {
        "nan_input": (SET1, GOOD._replace(p=p), DT),
        "negative_S1": (SET1._replace(S1=-80.0), GOOD, DT),
        "negative_dt": (SET1, GOOD, -1e-3),
    }[case]
    with pytest.raises(ValueError) as eager:
        mo.observe(gains, inputs, dt)
    message = one_line(eager)
    jitted = jax.jit(lambda g, x, d: mo.observe(g, x, d, debug=True).tau_ext)
    assert _last_line(lambda: jitted(gains, inputs, jnp.asarray(dt))) == f"ValueError: {message}"


# --- clear messages -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "call,error,message",
    [
        (lambda: mo.observe(SET1._replace(S1="80"), GOOD, DT), TypeError,
         r"^SOSMLGains\.S1 must be a number or an array of numbers, got str '80'$"),
        (lambda: mo.observe(SET1, GOOD, "1e-3"), TypeError, r"^dt must be a number"),
        (lambda: mo.observe(SET1, mo.ObserverInput([[0.0, 0.0]] * 3, [[0.0, 0.0]] * 3,
                                                   [[0.0, 0.0]] * 3), DT),
         TypeError, r"^ObserverInput\.tau must be an array, got a list; convert it"),
        (lambda: mo.observe(SET1, mo.ObserverInput(*(x.astype(jnp.bfloat16) for x in GOOD)), DT),
         TypeError, r"^ObserverInput\.tau must be a floating-point \(float32 or float64\) "
                    r"array, got dtype bfloat16 \(half precision"),
        (lambda: mo.observe_stats(SET1._replace(S1=jnp.array([80.0])), GOOD._replace(
            p=jnp.zeros((10, 2), jnp.int32)), GOOD.p, jnp.ones(10), jnp.ones(10), DT),
         TypeError, r"^inputs\.p must be a floating-point"),
        (lambda: mo.observe_stats(mo.FirstOrderGains(jnp.array([25.0])), mo.ObserverInput(
            *(jnp.zeros((0, 2)),) * 3), jnp.zeros((0, 2)), jnp.ones(0), jnp.ones(0), DT),
         ValueError, r"^inputs need at least one seed, sample and joint, got \(S, T, n\) = "
                     r"\(1, 0, 2\)$"),
        (lambda: mo.observe_stats(mo.FirstOrderGains(["25"]), GOOD, GOOD.p, jnp.ones(10),
                                  jnp.ones(10), DT),
         TypeError, r"^gains\.K must be a number"),
    ],
)  # fmt: skip
def test_poor_messages_are_now_one_line(call, error, message):
    with pytest.raises(error, match=message) as err:
        call()
    one_line(err)


def test_simulate_int_reference_and_zero_samples():
    robot = mo.point_mass(1.0)
    ref = mo.hold_reference(jnp.zeros(1), 5)
    dist = mo.Disturbance(jnp.zeros((5, 1)), jnp.zeros((5, 6)))
    key = jax.random.PRNGKey(0)
    with pytest.raises(TypeError, match=r"^reference\.q must be a floating-point") as err:
        mo.simulate(robot, ref._replace(q=jnp.zeros((5, 1), jnp.int32)), dist, key)
    one_line(err)
    empty = mo.Reference(jnp.zeros((0, 1)), jnp.zeros((0, 1)))
    with pytest.raises(ValueError, match=r"^reference\.q must be \(T, 1\) with T >= 1") as err:
        mo.simulate(robot, empty, mo.Disturbance(jnp.zeros((0, 1)), jnp.zeros((0, 6))), key)


# --- studies ------------------------------------------------------------------------------
TINY = {
    "study": {"robot": "point_mass", "duration": 0.4, "seeds": 6, "chunk": 2, "settle": 0.1,
              "track_after": 0.1, "thresholds": [0.5]},
    "scenarios": [{"name": "bump", "type": "joint_bump", "amplitude": 3.0, "width": 0.1,
                   "t0": 0.2}],
    "gains": {"FO25": {"K": 25.0}, "set1": {"S1": 80.0, "T1": 17.9, "S2": 1600.0, "T2": 80.0}},
}  # fmt: skip


def tiny(**study):
    raw = json.loads(json.dumps(TINY))
    raw["study"].update(study)
    return raw


def toml_text(raw) -> str:
    """A study config as TOML (the subset these tests use)."""

    def value(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, float) and not np.isfinite(v):
            return "nan" if np.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(v)

    lines = ["[study]"] + [f"{k} = {value(v)}" for k, v in raw["study"].items()]
    for sc in raw["scenarios"]:
        lines += ["[[scenarios]]"] + [f"{k} = {value(v)}" for k, v in sc.items()]
    for name, table in raw["gains"].items():
        lines += [f"[gains.{name}]"] + [f"{k} = {value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def cli_run(args, capsys):
    """``momobs ...`` in this process: exit code and the stderr lines."""
    rc = cli.main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """The tiny study, uninterrupted: the reference every recovery must reproduce."""
    out = tmp_path_factory.mktemp("whole") / "study"
    return run_study(check_study_config(tiny()), out, progress=False), out


# 1. the gain tables' order
@pytest.mark.slow
def test_resume_with_gain_tables_reordered_is_refused(whole, tmp_path):
    """The issue's silent mix (FO25 noise for seeds 12-15, the SOSML's after): refused,
    killed or finished, and nothing in the folder changes."""
    out = tmp_path / "s"
    assert run_study(check_study_config(tiny()), out, progress=False, stop_after=1) is None
    swapped = tiny()
    swapped["gains"] = dict(reversed(list(swapped["gains"].items())))
    for folder in (out, whole[1]):
        before = {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}
        with pytest.raises(
            StudyConfigError,
            match=r"gain sets are in another order: "
            r"\['FO25', 'set1'\] there, \['set1', 'FO25'\] here",
        ) as err:
            run_study(check_study_config(swapped), folder, progress=False)
        one_line(err)
        assert {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()} == before


# 2. chunks trusted by file name
@pytest.mark.slow
def test_bad_chunks_are_named_set_aside_and_recomputed(whole, tmp_path):
    """A chunk copied into another slot, another study's chunk, a truncated, a bit-flipped,
    an altered (values changed, file valid) and an empty chunk: each is named in a warning,
    renamed *.bad (its bytes kept) and recomputed; the result equals the uninterrupted run."""
    reference, src = whole
    out = tmp_path / "s"
    shutil.copytree(src, out)
    chunks = out / "chunks"
    raw = {c: (chunks / f"chunk_{c:05d}.npz").read_bytes() for c in range(3)}
    os.remove(out / "results.npz")
    (chunks / "chunk_00001.npz").write_bytes(raw[0])  # copied into another slot
    # another study's chunk 0: same index, seeds and shape, its own (valid) checksum
    z = dict(np.load(chunks / "chunk_00000.npz"))
    _write_chunk(chunks / "chunk_00000.npz", z["values"] * 2, z["seeds"], 0,
                 config_hash(check_study_config(tiny(seed=1))))  # fmt: skip
    faults = {0: r"belongs to another study", 1: r"holds chunk 0 \(seeds \[0, 1\]\), not 1"}
    with pytest.warns(StudyWarning) as record:
        result = run_study(check_study_config(tiny()), out, progress=False)
    np.testing.assert_array_equal(result.values, reference.values)
    messages = [str(w.message) for w in record]
    for c, why in faults.items():
        assert any(f"chunk_{c:05d}.npz" in m and re.search(why, m)
                   for m in messages), messages  # fmt: skip
        assert (chunks / f"chunk_{c:05d}.npz.bad").exists()
    assert (chunks / "chunk_00001.npz.bad").read_bytes() == raw[0]  # set aside, not deleted
    # truncated, bit-flipped, values altered (a valid file), empty
    z = dict(np.load(chunks / "chunk_00002.npz"))
    z["values"] = z["values"] + 1.0
    flipped = bytearray(raw[1])
    flipped[len(flipped) // 2] ^= 0xFF
    (chunks / "chunk_00000.npz").write_bytes(raw[0][: len(raw[0]) // 2])
    (chunks / "chunk_00001.npz").write_bytes(bytes(flipped))
    np.savez(chunks / "chunk_00002.npz", **z)
    with pytest.warns(StudyWarning) as record:
        result = run_study(check_study_config(tiny()), out, progress=False)
    np.testing.assert_array_equal(result.values, reference.values)
    messages = "\n".join(str(w.message) for w in record)
    assert "chunk_00000.npz: unreadable" in messages
    assert "chunk_00001.npz: " in messages
    assert "chunk_00002.npz: fails its signature" in messages
    (chunks / "chunk_00000.npz").write_bytes(b"")
    with pytest.warns(StudyWarning, match=r"chunk_00000\.npz: unreadable .*set aside as "
                      r"chunk_00000\.npz\.bad2"):  # fmt: skip
        result = run_study(check_study_config(tiny()), out, progress=False)
    np.testing.assert_array_equal(result.values, reference.values)
    np.testing.assert_array_equal(load_study(out).values, reference.values)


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


# poor messages: --out, manifest, sel
@pytest.mark.slow
def test_out_folder_problems_and_corrupt_manifest(whole, tmp_path, capsys):
    path = tmp_path / "cfg.toml"
    path.write_text(toml_text(tiny()))
    afile = tmp_path / "afile"
    afile.write_text("x")
    rc, err = cli_run(["study", path, "--out", afile], capsys)
    assert rc == 2 and err == [f"momobs study: error: --out {afile} is a file, not a folder; "
                               "choose a folder path"]  # fmt: skip
    rc, err = cli_run(["study", path, "--out", "/sys/momobs_unwritable"], capsys)
    assert rc == 2 and len(err) == 1, err
    assert "cannot write to --out /sys/momobs_unwritable (" in err[0]
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "manifest.json").write_text('{"format": "momobs-study/1", ')
    rc, err = cli_run(["study", path, "--out", bad], capsys)
    assert rc == 2 and len(err) == 1 and f"{bad / 'manifest.json'} is corrupt" in err[0], err
    with pytest.raises(StudyConfigError, match=r"manifest\.json is corrupt"):
        load_study(bad)
    with pytest.raises(FileNotFoundError, match=r"no study in .* run momobs study first"):
        load_study(tmp_path / "nowhere")
    result = whole[0]
    with pytest.raises(
        KeyError,
        match=r"sel: no dimension \['gainset'\]; the dimensions are "
        r"\['gain_set', 'seed', 'scenario', 'perturbation', 'joint', 'metric'\]",
    ):
        result.sel(gainset="FO25")  # fmt: skip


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


# concurrency
@pytest.mark.slow
def test_a_dead_process_lock_does_not_block(whole, tmp_path):
    """A lock file left by a killed process holds no flock: the chunk is computed."""
    out = tmp_path / "s"
    run_study(check_study_config(tiny()), out, progress=False, stop_after=0)
    (out / "chunks" / "chunk_00000.lock").write_text("999999 somehost\n")
    seen = {}
    result = run_study(check_study_config(tiny()), out, progress=False, on_chunk=seen.__setitem__)
    assert seen == {0: "computed", 1: "computed", 2: "computed"}
    np.testing.assert_array_equal(result.values, whole[0].values)


@pytest.mark.slow
def test_a_chunk_claimed_by_another_process_is_waited_for(whole, tmp_path):
    """Another process holds chunk 1's claim (an flock on its lock file): this run computes
    chunks 0 and 2, waits, and takes chunk 1 as the other process writes it; it computes
    chunk 1 itself only if the claim is broken."""
    import fcntl
    import threading

    out = tmp_path / "s"
    run_study(check_study_config(tiny()), out, progress=False, stop_after=0)
    lock = os.open(out / "chunks" / "chunk_00001.lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(lock, fcntl.LOCK_EX)  # "the other process"
    seen, box = {}, {}
    runner = threading.Thread(
        target=lambda: box.setdefault(
            "r",
            run_study(
                check_study_config(tiny()),
                out,
                progress=False,
                poll=0.05,
                on_chunk=seen.__setitem__,
            ),
        )
    )
    runner.start()
    for _ in range(1200):
        if len(seen) == 2 or not runner.is_alive():
            break
        runner.join(0.05)
    assert seen == {0: "computed", 2: "computed"}
    tmp = out / "chunks" / "incoming.tmp"
    shutil.copy(whole[1] / "chunks" / "chunk_00001.npz", tmp)
    os.replace(tmp, out / "chunks" / "chunk_00001.npz")
    os.close(lock)  # "the other process" finished chunk 1
    runner.join(60)
    assert seen[1] == "found"
    np.testing.assert_array_equal(box["r"].values, whole[0].values)


@pytest.mark.slow
def test_two_processes_share_one_folder(whole, tmp_path):
    """Two `momobs study` on one --out at once: both end rc 0 with the uninterrupted
    results, and every chunk is computed once, by one of them."""
    path = tmp_path / "cfg.toml"
    path.write_text(toml_text(tiny()))
    out = tmp_path / "shared"
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root))
    cmd = [sys.executable, "-m", "momobs_jax.apps.cli", "study", str(path), "--out", str(out),
           "--quiet"]  # fmt: skip
    procs = [subprocess.Popen(cmd, env=env, cwd=root, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]  # fmt: skip
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    computed = [int(o.split("(")[-1].split(" of ")[0]) for o, _ in outs]
    assert sum(computed) == 3, outs  # 3 chunks, each computed once
    np.testing.assert_array_equal(load_study(out).values, whole[0].values)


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


def test_study_warns_on_unstable_gains_before_any_compute(tmp_path):
    raw = tiny()
    raw["gains"]["FO2500"] = {"K": 2500.0}
    with pytest.warns(DiscretizationWarning, match=r"FirstOrderGains: explicit Euler .*K < 2000"):
        assert run_study(check_study_config(raw), tmp_path / "s", progress=False,
                         stop_after=0) is None  # fmt: skip
    assert not list((tmp_path / "s" / "chunks").glob("*.npz"))


# 4. a robot file: its content is the study, not its path
PM_MAIN = """<mujoco model="pm">
  <option gravity="0 0 0" timestep="0.001" integrator="Euler"/>
  <worldbody><body name="mass"><joint name="x" type="slide" axis="1 0 0"/>
    <include file="geom.xml"/></body></worldbody>
</mujoco>
"""
PM_GEOM = '<mujoco><geom type="sphere" size="0.05" mass="{mass}"/></mujoco>\n'


def robot_folder(where: Path) -> Path:
    where.mkdir(parents=True)
    (where / "pm.xml").write_text(PM_MAIN)
    (where / "geom.xml").write_text(PM_GEOM.format(mass=1.0))
    return where / "pm.xml"


@pytest.mark.slow
def test_robot_file_identity_is_its_content(tmp_path, monkeypatch):
    """A study of a model file resumes after the file (and its include) moved, and equals
    the uninterrupted run; an edited file, or an edited include (which only the compiled
    model shows), is refused naming the robot and nothing in the folder changes; a study
    begun before the content joined the identity (path-based hash, no robot_model in its
    manifest) still resumes, its chunks keeping their hash."""
    from momobs_jax.studies import runner

    robot = robot_folder(tmp_path / "a")
    reference = run_study(check_study_config(tiny(robot=str(robot))), tmp_path / "ref",
                          progress=False)  # fmt: skip
    out = tmp_path / "s"
    assert run_study(check_study_config(tiny(robot=str(robot))), out, progress=False,
                     stop_after=1) is None  # fmt: skip
    shutil.move(tmp_path / "a", tmp_path / "b")
    moved = tmp_path / "b" / "pm.xml"
    (tmp_path / "b" / "geom.xml").write_text(PM_GEOM.format(mass=2.0))  # an edited include
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(StudyConfigError, match=rf"the robot {re.escape(str(moved))} compiles "
                       r"to another model than the study began with") as err:  # fmt: skip
        run_study(check_study_config(tiny(robot=str(moved))), out, progress=False)
    one_line(err)
    (tmp_path / "b" / "geom.xml").write_text(PM_GEOM.format(mass=1.0))
    moved.write_text(PM_MAIN.replace('name="mass"', 'name="mass" pos="0 0 0.1"'))  # edited
    with pytest.raises(StudyConfigError, match=r"holds another study's results .* \(the robot "
                       r"file .*pm\.xml is not the one the study began with") as err:  # fmt: skip
        run_study(check_study_config(tiny(robot=str(moved))), out, progress=False)
    one_line(err)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    moved.write_text(PM_MAIN)  # the same content again, at another path: the same study
    result = run_study(check_study_config(tiny(robot=str(moved))), out, progress=False)
    np.testing.assert_array_equal(result.values, reference.values)

    # a study from before: its hash by path, no robot_model in the manifest
    def by_path(cfg, simulator="mjx", **_):
        return config_hash(cfg, simulator, robot_by_path=True)

    old = tmp_path / "old"
    cfg = check_study_config(tiny(robot=str(moved)))
    with monkeypatch.context() as m:
        m.setattr(runner, "config_hash", by_path)
        assert run_study(cfg, old, progress=False, stop_after=1) is None
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest["robot_model"]
    (old / "manifest.json").write_text(json.dumps(manifest))
    legacy = by_path(cfg, manifest["simulator"])
    assert legacy == manifest["config_hash"] != config_hash(cfg, manifest["simulator"])
    result = run_study(cfg, old, progress=False)
    np.testing.assert_array_equal(result.values, reference.values)
    for chunk in sorted((old / "chunks").glob("chunk_*.npz")):
        assert str(np.load(chunk)["study"]) == legacy
    assert str(np.load(old / "results.npz")["study"]) == legacy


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
