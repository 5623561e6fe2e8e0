"""``momobs_jax._cbuild``: the C library cache loads only what the user built.

Every fault is injected as another user would: a library planted under the very name the
builder computes, beside a sidecar whose key and SHA-256 match it (anyone can compute both),
with a constructor that writes a marker file, so that each test sees whether planted code
ran. The first test is the control: where the record is trusted by design (the user's own
private folder) the plant does run, so the refusals that follow are the checks' doing.
"""

import json
import os
import stat
from pathlib import Path

import pytest

import momobs_jax as mo
from momobs_jax import _atomic, _cbuild
from momobs_jax.export import OnlineObserver
from momobs_jax.export import runtime as rt

CC = _cbuild.find_compiler()
pytestmark = pytest.mark.skipif(CC is None, reason="needs a C compiler")
FLAGS = ["-O2"]
ROOT = os.geteuid() == 0

PLANTED = r"""
#include <stdio.h>
__attribute__((constructor)) static void planted(void)
{
    FILE *f = fopen(MARKER, "w");
    if (f) {
        fputs("planted code ran\n", f);
        fclose(f);
    }
}
int answer(void) { return 666; }
int momobs_abi_version(void) { return 2; }
"""


@pytest.fixture
def source(tmp_path):
    """The sources of the library the package means to build."""
    src = tmp_path / "answer.c"
    src.write_text("int answer(void) { return 42; }\n")
    return src


@pytest.fixture
def planted(tmp_path):
    """The attacker's library (its bytes) and the marker file its constructor writes."""
    folder = tmp_path / "attacker"
    folder.mkdir()
    marker = folder / "constructor_ran"
    (folder / "planted.c").write_text(PLANTED)
    _cbuild.compile_c(CC, [folder / "planted.c"], folder / "planted.so",
                      [f'-DMARKER="{marker}"'], shared=True)  # fmt: skip
    return (folder / "planted.so").read_bytes(), marker


def plant(folder: Path, data: bytes, stem="answer", sources=(), flags=FLAGS, depends=()):
    """What anyone who can write to ``folder`` can do: the library under the name the builder
    computes, and a sidecar whose key and hash match it."""
    key = _cbuild.build_key(CC, [*depends, *sources], flags, ("-lm",))
    lib = folder / f"{stem}_{key[:16]}.so"
    lib.write_bytes(data)
    record = {"key": key, "library_sha256": _cbuild.sha256(data)}
    lib.with_suffix(".json").write_text(json.dumps(record))
    return lib


def load(source, folder):
    return _cbuild.load_cached("answer", [source], FLAGS, cc=CC, directory=folder)


def test_control_the_plant_runs_where_its_record_is_trusted(tmp_path, source, planted):
    data, marker = planted
    cache = _cbuild.private_dir(tmp_path / "cache")
    plant(cache, data, sources=[source])
    lib, _ = load(source, cache)
    assert lib.answer() == 666 and marker.read_text() == "planted code ran\n"


#: each fault, and what its refusal says
FOLDER_FAULTS = {
    "mode 0777": "has mode 0777, writable by others",
    "mode 0770": "has mode 0770, writable by others",
    "owned by another uid": "is owned by uid 4242, not by you",
    "seen from another uid": "not by you (uid 4242)",
    "a symlink": "is a symbolic link",
    "below a folder others can write": "which others can change",
    "below another uid's folder": "(uid 4242, mode 0755), which others can change",
    "a file": "is not a folder",
}


@pytest.mark.parametrize("fault", FOLDER_FAULTS)
def test_a_cache_folder_others_can_write_is_refused_and_nothing_runs(
    tmp_path, source, planted, monkeypatch, fault
):
    """Refused with one line naming the folder and the fix; the plant never runs (its
    ownership by another uid made real by chown as root, and simulated by this process
    seeing itself as another uid)."""
    data, marker = planted
    parent = tmp_path / "shared" if fault.startswith("below") else tmp_path
    if "uid" in fault and not fault.startswith("seen") and not ROOT:
        pytest.skip("chown to another uid needs root (the case seen from another uid simulates it)")
    parent.mkdir(exist_ok=True)
    real = parent / "cache"
    real.mkdir()
    os.chmod(real, 0o700)
    plant(real, data, sources=[source])
    folder = real
    if fault.startswith("mode"):
        os.chmod(real, int(fault[-4:], 8))
    elif fault == "owned by another uid":
        os.chown(real, 4242, 4242)
    elif fault == "below another uid's folder":
        os.chmod(parent, 0o755)
        os.chown(parent, 4242, 4242)  # its owner can rename the cache away and replace it
    elif fault == "seen from another uid":
        monkeypatch.setattr(_cbuild.os, "geteuid", lambda: 4242)
    elif fault == "a symlink":
        folder = tmp_path / "link"
        folder.symlink_to(real)
    elif fault == "a file":
        folder = tmp_path / "file"
        folder.write_text("")
    else:
        os.chmod(parent, 0o777)  # not sticky: anyone can rename the cache away and replace it
    with pytest.raises(_cbuild.CacheError) as err:
        load(source, folder)
    message = str(err.value)
    assert "\n" not in message and f"cache {folder}" in message and FOLDER_FAULTS[fault] in message
    assert "MOMOBS_CACHE_DIR" in message  # the fix
    assert not marker.exists()


def test_the_runtime_online_observer_and_simulator_refuse_a_planted_cache(
    tmp_path, planted, monkeypatch
):
    """Through $MOMOBS_CACHE_DIR (mode 0777, the runtime's library planted under its real
    name): load_runtime, OnlineObserver (backend "auto" too: no quiet numpy fallback) and the
    MuJoCo C simulator's backend="auto" (no quiet MJX fallback) all raise the one line."""
    from momobs_jax.sim import native

    data, marker = planted
    cache = tmp_path / "cache"
    cache.mkdir()
    os.chmod(cache, 0o777)
    args = rt._build_args(None, None)
    plant(cache, data, args["stem"], args["sources"], args["flags"], args["depends"])
    monkeypatch.setenv("MOMOBS_CACHE_DIR", str(cache))
    gains = mo.FirstOrderGains(K=25.0)
    attempts = [rt.load_runtime, lambda: OnlineObserver(gains, dt=1e-3),
                lambda: OnlineObserver(gains, dt=1e-3, backend="c")]  # fmt: skip
    native._library.cache_clear()  # a library this process loaded before would be reused
    try:
        attempts.append(lambda: native.resolve_backend("auto"))
        for attempt in attempts:
            with pytest.raises(_cbuild.CacheError, match=f"cache {cache} has mode 0777"):
                attempt()
    finally:
        native._library.cache_clear()
    assert not marker.exists()


FILE_FAULTS = ["library a symlink", "record a symlink", "library writable by others",
               "record writable by others", "library owned by another uid",
               "record owned by another uid", "library bytes changed"]  # fmt: skip


@pytest.mark.parametrize("fault", FILE_FAULTS)
def test_a_cached_file_not_the_users_own_is_rebuilt_never_loaded(tmp_path, source, planted, fault):
    """In the private folder, a library or record that is a link, writable by others, owned
    by someone else, or that does not match: the library is rebuilt from the sources and the
    plant never runs."""
    data, marker = planted
    cache = _cbuild.private_dir(tmp_path / "cache")
    lib = plant(cache, data, sources=[source])
    target = lib if fault.startswith("library") else lib.with_suffix(".json")
    if fault.endswith("symlink"):  # the attacker's file elsewhere, linked in
        elsewhere = tmp_path / "attacker" / target.name
        target.rename(elsewhere)
        target.symlink_to(elsewhere)
    elif "writable" in fault:
        os.chmod(target, 0o666)
    elif "owned" in fault:
        if not ROOT:
            pytest.skip("chown to another uid needs root")
        os.chown(target, 4242, 4242)
    else:
        lib.write_bytes(data + b"\0")
    got, path = load(source, cache)
    assert got.answer() == 42 and not marker.exists()
    assert path == lib and not lib.is_symlink() and lib.stat().st_uid == os.geteuid()
    assert not stat.S_IMODE(lib.stat().st_mode) & 0o022


def test_a_private_folder_is_created_0700_and_a_readable_one_tightened(tmp_path):
    made = _cbuild.private_dir(tmp_path / "a" / "b" / "c")
    for folder in (made, made.parent, made.parent.parent):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    old = tmp_path / "old"  # an earlier version's cache: the user's, others may only read
    old.mkdir()
    os.chmod(old, 0o755)
    assert _cbuild.private_dir(old) == old and stat.S_IMODE(old.stat().st_mode) == 0o700


def test_the_cache_writes_through_the_atomic_writer(tmp_path, source, monkeypatch):
    """The library and its record are written by momobs_jax._atomic: links planted at both
    names are replaced, never written through, and nothing temporary is left."""
    cache = _cbuild.private_dir(tmp_path / "cache")
    key = _cbuild.build_key(CC, [source], FLAGS, ("-lm",))
    lib = cache / f"answer_{key[:16]}.so"
    victims = [tmp_path / "victim.so", tmp_path / "victim.json"]
    for victim, name in zip(victims, (lib, lib.with_suffix(".json")), strict=True):
        victim.write_text("precious")
        name.symlink_to(victim)
    written, write = [], _atomic.write
    monkeypatch.setattr(_atomic, "write", lambda path, *a, **k: written.append(path.name)
                        or write(path, *a, **k))  # fmt: skip
    assert _cbuild.build_cached("answer", [source], FLAGS, cc=CC, directory=cache) == lib
    assert sorted(written) == sorted([lib.name, lib.with_suffix(".json").name])
    assert [v.read_text() for v in victims] == ["precious", "precious"]
    assert json.loads(lib.with_suffix(".json").read_text())["library_sha256"] == (
        _cbuild.sha256(lib.read_bytes())
    )
    assert sorted(p.name for p in cache.iterdir()) == sorted([lib.name, f"answer_{key[:16]}.json"])
