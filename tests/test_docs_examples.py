"""The examples of the README and of docs/*.md run as written (public names keep working),
and print or return what the text around them says.

Each document's ```python blocks run in order in one namespace, in a folder holding the files
they name (a gains.json of momobs tune, a libfranka CSV of arm7): the examples are the doctests
of the documents. A document's block count is pinned, so a new example is a new check here."""

import re
import shutil

import numpy as np
import pytest
from cases import ROOT

import momobs_jax as mo

EXPECTED_BLOCKS = {
    "README.md": 4,
    "docs/detection.md": 1,
    "docs/export.md": 1,
    "docs/logs.md": 2,
    "docs/observers.md": 1,
}


def python_blocks(doc: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / doc).read_text(), flags=re.S)


def run_blocks(doc: str, namespace: dict, which=None) -> dict:
    for i, block in enumerate(python_blocks(doc)):
        if which is None or i in which:
            exec(compile(block, f"{doc} (python block {i + 1})", "exec"), namespace)
    return namespace


def test_every_document_with_examples_is_checked_here():
    docs = ["README.md"] + sorted(f"docs/{p.name}" for p in (ROOT / "docs").glob("*.md"))
    found = {doc: len(python_blocks(doc)) for doc in docs if python_blocks(doc)}
    assert found == EXPECTED_BLOCKS


def test_readme_first_examples_estimate_the_step_and_batch_it(capsys):
    ns = run_blocks("README.md", {}, which={0})
    assert len(python_blocks("README.md")[0].strip().splitlines()) <= 12
    printed = capsys.readouterr().out
    value = float(re.search(r"estimate at t = 0.5 s: ([-\d.]+) N", printed).group(1))
    assert value == pytest.approx(20.0, abs=0.2)
    run_blocks("README.md", ns, which={1})  # the batch example builds on the first one
    out = ns["run"](ns["batch"], ns["inputs"], ns["dt"])
    assert out.tau_ext.shape == (1000, 2000, 1)


@pytest.mark.slow
def test_readme_robot_examples_track_their_loads(capsys, monkeypatch):
    monkeypatch.chdir(ROOT)  # the iiwa example names its model by the repository's path
    ns = run_blocks("README.md", {}, which={0})
    capsys.readouterr()
    run_blocks("README.md", ns, which={2})
    err = float(capsys.readouterr().out.strip().splitlines()[-1])
    assert 0 < err < 0.5  # N·m: set 1 chattering (0.2) plus the paper velocity noise
    run_blocks("README.md", ns, which={3})
    run, est = ns["run"], ns["est"]
    after = np.asarray(run.t) > 0.45  # the 1 kg load on the iiwa's end body from 0.3 s
    e = np.abs(np.asarray(est.tau_ext) - np.asarray(run.tau_ext))[after]
    assert np.max(np.abs(np.asarray(run.tau_ext))[after]) > 1.0 and np.max(e) < 0.6


@pytest.mark.slow
def test_export_example_steps_the_online_observer(tmp_path, monkeypatch):
    shutil.copy(ROOT / "momobs_jax" / "studies" / "tuned" / "arm7_contact_impact.json",
                tmp_path / "gains.json")  # fmt: skip
    monkeypatch.chdir(tmp_path)
    arm = mo.load_robot("arm7")
    q = np.asarray(arm.mj_model.key_qpos[0])
    zero = np.zeros(7)
    ns = {"q": q, "qd": zero, "tau": zero, "beta": zero, "p": zero}
    run_blocks("docs/export.md", ns)
    tau_ext, flags = ns["est"]
    assert tau_ext.shape == (7,) and flags.dtype == bool and np.all(np.isfinite(tau_ext))
    assert ns["obs"].n == 7


@pytest.mark.slow
def test_logs_examples_run_on_a_franka_csv(sim, tmp_path, monkeypatch):
    from robot_log import clean_log, franka_csv

    franka_csv(tmp_path / "panda.csv", clean_log(sim))  # 3 s, contact-free until 2.2 s
    shutil.copy(ROOT / "momobs_jax" / "studies" / "tuned" / "arm7_contact_impact.json",
                tmp_path / "gains.json")  # fmt: skip
    monkeypatch.chdir(tmp_path)
    ns = run_blocks("docs/logs.md", {}, which={0})
    assert ns["est"].tau_ext.shape == (ns["log"].samples, 7)
    assert set(ns["fit"].model._fields) >= {"viscous", "coulomb"}
    steps = np.asarray(ns["est"].tau_ext)
    one_call = np.asarray(run_blocks("docs/logs.md", ns, which={1})["est"].tau_ext)
    np.testing.assert_allclose(one_call, steps, atol=1e-4)  # the same steps, in one call
    push = (np.arange(len(steps)) * ns["p"].dt >= 2.3) & (np.arange(len(steps)) * ns["p"].dt < 2.5)
    assert np.max(np.abs(steps[push])) > 3 * np.max(np.abs(steps[500:2000]))  # the contact


def test_adding_an_observer_example_registers_one_that_runs():
    from momobs_jax.observers.registry import unregister_observer

    try:
        ns = run_blocks("docs/observers.md", {})
        assert "LPFO" in mo.observers()
        gains = mo.default_gains("LPFO", 2, 1e-3)
        assert isinstance(gains, ns["FilteredFOGains"])
        dt, t = 1e-3, np.arange(600) * 1e-3
        push = np.where(t >= 0.1, 3.0, 0.0)  # N·m on a free point mass (explicit Euler)
        p = np.concatenate([[0.0], np.cumsum(push[:-1]) * dt])
        zero = np.zeros((600, 2), np.float32)
        x = mo.ObserverInput(zero, zero, np.stack([p, 2 * p], 1).astype(np.float32))
        est = np.asarray(mo.observe(gains, x, dt).tau_ext)
        np.testing.assert_allclose(est[-1], [3.0, 6.0], rtol=1e-2)  # K = 30, W = 60 1/s
        assert np.all(est[:100] == 0)
    finally:
        unregister_observer("LPFO")
    assert mo.observers() == ("FO", "SOSM", "SOSML", "FFO", "MO2", "ESO", "DOB", "KF", "KFSS")


def test_detection_example_calibrates_a_rule_that_grows_with_the_speed():
    ns = run_blocks("docs/detection.md", {})
    cal = ns["cal"]
    assert "1000 calibration runs" in cal.guarantee
    # the floor is 0.01 + 0.05 |qd|: the rule's slope over its base is near 5 s/rad
    assert cal.rule.qd_gain[0] / cal.rule.base[0] == pytest.approx(5.0, rel=0.3)
    assert not ns["est"].flags[0]
