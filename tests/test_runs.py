"""momobs_jax.runs: a run folder's identity file, the one resume scheme of studies and tuning
runs (their own checks are tested with them: studies/test_study_storage.py,
studies/test_study_trust.py, tuning/test_tune_runs.py)."""

import json

import pytest

from momobs_jax import runs


class Refused(ValueError):
    pass


def _identity(kind, h="a" * 16, **extra):
    return {"format": kind.format, "config_hash": h, **extra}


def test_a_new_folder_is_created_and_resumed_only_by_its_run(tmp_path):
    out = tmp_path / "run"
    this = _identity(runs.TUNING, config={"x": 1})
    assert runs.prepare(out, runs.TUNING, this, Refused) == this["config_hash"]
    path = out / "tune.json"
    assert json.loads(path.read_text()) == this
    (out / "checkpoint.npz").write_bytes(b"x")
    assert runs.prepare(out, runs.TUNING, this, Refused) == this["config_hash"]  # resumes
    assert json.loads(path.read_text()) == this  # created once, never rewritten
    other = _identity(runs.TUNING, "b" * 16)
    with pytest.raises(Refused, match=rf"^{out} holds another tuning run \(config a{{16}}, this "
                       r"one b{16}\) \(why\); choose another --out folder \(nothing was "
                       r"touched\)$"):  # fmt: skip
        runs.prepare(out, runs.TUNING, other, Refused, hint=lambda old: " (why)")
    # the kind's other hash of the same run: accepted, and the run goes on under it
    got = runs.prepare(out, runs.TUNING, other, Refused, fallback=lambda old: "a" * 16)
    assert got == "a" * 16
    seen = []
    runs.prepare(out, runs.TUNING, this, Refused, check=seen.append)
    assert seen == [this]  # the kind's own checks see the folder's identity


def test_files_folders_and_other_kinds_are_refused(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(Refused, match=r"is a file, not a folder; choose a folder path"):
        runs.prepare(afile, runs.STUDY, _identity(runs.STUDY), Refused)
    full = tmp_path / "full"
    full.mkdir()
    (full / "notes.txt").write_text("mine")
    with pytest.raises(Refused, match=r"is not empty and holds no study manifest"):
        runs.prepare(full, runs.STUDY, _identity(runs.STUDY), Refused)
    with pytest.raises(Refused, match=r"is not empty and holds no tuning run"):
        runs.prepare(full, runs.TUNING, _identity(runs.TUNING), Refused)
    pending = tmp_path / "pending"  # a temporary file of a write in flight is no content
    pending.mkdir()
    (pending / ".manifest.json.0a1b2c.tmp").write_text("")
    runs.prepare(pending, runs.STUDY, _identity(runs.STUDY), Refused)
    study = tmp_path / "study"
    runs.prepare(study, runs.STUDY, _identity(runs.STUDY), Refused)
    with pytest.raises(Refused, match=rf"^{study} holds a study \(manifest\.json\); choose"):
        runs.prepare(study, runs.TUNING, _identity(runs.TUNING), Refused)
    tune = tmp_path / "tune"
    runs.prepare(tune, runs.TUNING, _identity(runs.TUNING), Refused)
    with pytest.raises(Refused, match=rf"^{tune} holds a tuning run \(tune\.json\); choose"):
        runs.prepare(tune, runs.STUDY, _identity(runs.STUDY), Refused)
    assert sorted(p.name for p in full.iterdir()) == ["notes.txt"]  # nothing touched


def test_a_corrupt_or_foreign_identity_is_named(tmp_path):
    path = tmp_path / "tune.json"
    for text, match in [
        ("{", r"tune\.json is corrupt \(.*\); restore it, or move the folder away"),
        ('{"format": "momobs-study/1", "config_hash": "x"}',
         r"tune\.json is not a momobs-tune/1 tuning run; choose another --out"),
        ('{"format": "momobs-tune/1"}', r"tune\.json has no valid 'config_hash' \(str\)"),
    ]:  # fmt: skip
        path.write_text(text)
        with pytest.raises(Refused, match=match) as err:
            runs.prepare(tmp_path, runs.TUNING, _identity(runs.TUNING), Refused)
        assert "\n" not in str(err.value)
        assert path.read_text() == text
