"""A study folder trusts nothing it reads (issue 27): chunks are signed with the user's key
over the study's identity, results are bound to their manifest, the manifest's coordinates
are checked against the config, and lock files are never followed or truncated."""

import json
import os
import shutil
import stat

import numpy as np
import pytest
from cases import tiny

from momobs_jax import _signing
from momobs_jax.studies import storage
from momobs_jax.studies.runner import (
    StudyConfigError,
    StudyWarning,
    check_study_config,
    load_study,
    run_study,
)


@pytest.mark.slow
def test_a_forged_chunk_is_refused_and_recomputed(whole, tmp_path, monkeypatch):  # noqa: F811
    """Values altered and the old plain SHA-256 recomputed (the issue's forgery), or signed
    with another key: neither verifies; each is set aside and recomputed bit-identical."""
    import hashlib

    reference, src = whole
    out = tmp_path / "s"
    shutil.copytree(src, out)
    os.remove(out / "results.npz")
    chunks = out / "chunks"
    z = dict(np.load(chunks / "chunk_00000.npz"))
    forged = z["values"] * 0.5
    h = hashlib.sha256(np.ascontiguousarray(forged).tobytes())
    h.update(np.ascontiguousarray(z["seeds"], dtype=np.int64).tobytes())
    np.savez(chunks / "chunk_00000.npz", values=forged, seeds=z["seeds"], chunk=z["chunk"],
             study=z["study"], sha256=h.hexdigest())  # fmt: skip
    with monkeypatch.context() as m:  # a valid signature, under another key
        m.setenv(_signing.ENV, "ab" * 32)
        storage.write_chunk(chunks / "chunk_00001.npz", z["values"] * 2, z["seeds"] + 2, 1,
                            str(z["study"]))  # fmt: skip
    with pytest.warns(StudyWarning) as record:
        result = run_study(check_study_config(tiny()), out, progress=False)
    messages = "\n".join(str(w.message) for w in record)
    assert "chunk_00000.npz: carries no signature" in messages
    assert "chunk_00001.npz: fails its signature" in messages
    np.testing.assert_array_equal(result.values, reference.values)


def test_lock_files_are_never_followed_nor_truncated(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    link = tmp_path / "chunk_00000.lock"
    link.symlink_to(victim)
    with pytest.raises(StudyConfigError, match=r"chunk_00000\.lock: cannot be opened as a lock"):
        storage.claim(link)
    hard = tmp_path / "chunk_00001.lock"
    os.link(victim, hard)
    with pytest.raises(StudyConfigError, match=r"chunk_00001\.lock: not a lock file"):
        storage.claim(hard)
    assert victim.read_text() == "precious"
    fd = storage.claim(tmp_path / "chunk_00002.lock")
    assert fd is not None and storage.claim(tmp_path / "chunk_00002.lock") is None
    storage.release(tmp_path / "chunk_00002.lock", fd)


@pytest.mark.slow
def test_results_and_manifest_are_bound_to_the_study(whole, tmp_path):  # noqa: F811
    """results.npz of another study, a manifest whose gain sets were reordered (the labels
    would lie: FO25's RMSE read as the SOSML's), a manifest without coords: refused, naming
    the file; on resume too."""
    reference, src = whole
    out = tmp_path / "s"
    shutil.copytree(src, out)
    np.testing.assert_array_equal(load_study(out).values, reference.values)
    manifest = json.loads((out / "manifest.json").read_text())
    swapped = json.loads(json.dumps(manifest))
    swapped["coords"]["gain_set"] = swapped["coords"]["gain_set"][::-1]
    (out / "manifest.json").write_text(json.dumps(swapped))
    with pytest.raises(StudyConfigError, match=r"results\.npz does not match manifest\.json"):
        load_study(out)
    with pytest.raises(StudyConfigError, match=r"coords \['gain_set'\] differ from what this "
                       r"study's config gives.*the manifest was edited"):  # fmt: skip
        run_study(check_study_config(tiny()), out, progress=False)
    other = dict(manifest, config_hash="0" * 16)
    (out / "manifest.json").write_text(json.dumps(other))
    with pytest.raises(StudyConfigError, match=r"results\.npz belongs to study \w+, the "
                       r"manifest to 0{16}"):  # fmt: skip
        load_study(out)
    del other["coords"]
    (out / "manifest.json").write_text(json.dumps(other))
    with pytest.raises(StudyConfigError, match=r"manifest\.json has no valid 'coords'"):
        load_study(out)


@pytest.mark.slow
def test_results_of_another_key_load_with_a_warning(whole, tmp_path, monkeypatch):  # noqa: F811
    reference, src = whole
    monkeypatch.setenv(_signing.ENV, "cd" * 32)
    with pytest.warns(StudyWarning, match=r"not signed with this user's key"):
        np.testing.assert_array_equal(load_study(src).values, reference.values)


def test_the_signing_key_must_be_private(tmp_path, monkeypatch):
    monkeypatch.delenv(_signing.ENV, raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    key = _signing.signing_key()
    path = _signing.key_path()
    assert len(key) == 32 and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert _signing.signing_key() == key  # made once
    path.chmod(0o644)
    with pytest.raises(_signing.SigningKeyError, match=r"signing\.key has mode 644"):
        _signing.signing_key()
    path.chmod(0o600)
    path.parent.chmod(0o777)
    with pytest.raises(_signing.SigningKeyError, match=r"momobs-jax has mode 777"):
        _signing.signing_key()
    path.parent.chmod(0o700)
    path.unlink()
    path.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(_signing.SigningKeyError, match=r"is a symbolic link"):
        _signing.signing_key()
    monkeypatch.setenv(_signing.ENV, "not hex")
    with pytest.raises(_signing.SigningKeyError, match=r"MOMOBS_SIGNING_KEY must be a hex"):
        _signing.signing_key()
