"""A study's run folder under faults: resumed bit-identical, bad chunks set aside and
recomputed, reordered gain tables, corrupt manifests, locks of dead and live processes,
two processes on one folder, and a robot file known by its content."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cases import PM_GEOM, PM_MAIN, cli_run, one_line, robot_folder, tiny, toml_text

from momobs_jax.studies.runner import (
    StudyConfigError,
    StudyWarning,
    _write_chunk,
    check_study_config,
    config_hash,
    load_study,
    run_study,
)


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
    root = Path(__file__).resolve().parents[2]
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
