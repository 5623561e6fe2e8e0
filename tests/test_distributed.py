"""Several processes on one study (``jax.distributed``), proven with local CPU processes."""

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from momobs_jax.studies import distributed as dist
from momobs_jax.studies.runner import load_study, load_study_config, run_study

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    """A port whose successor is free too (the rendezvous listens on port + 1)."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", port + 1))
            return port
        except OSError:
            continue
    raise RuntimeError("no free port pair")


def test_cluster_from_arguments_environment_and_errors():
    assert dist.cluster_from(env={}) is None
    c = dist.cluster_from("127.0.0.1:1234", 2, 1, env={})
    assert c == dist.Cluster("127.0.0.1:1234", 2, 1)
    env = {"MOMOBS_COORDINATOR": "h:99", "MOMOBS_NUM_PROCESSES": "4", "MOMOBS_PROCESS_ID": "3"}
    assert dist.cluster_from(env=env) == dist.Cluster("h:99", 4, 3)
    assert dist.cluster_from("other:5", env=env) == dist.Cluster("other:5", 4, 3)  # flag wins
    assert dist.cluster_from("auto", env={}) == dist.Cluster(None, 0, 0)
    for args, match in [
        (("h:1", 2, 2), r"--process-id must be in 0\.\.1"),
        (("h:1", 0, 0), "--processes must be >= 1"),
        (("h:1", 2, None), "needs --processes N and --process-id I"),
        ((None, 2, 1), "without --coordinator"),
        (("nohost", 2, 0), "not HOST:PORT"),
        (("h:port", 2, 0), "not HOST:PORT"),
    ]:
        with pytest.raises(dist.DistributedError, match=match):
            dist.cluster_from(*args, env={})
    with pytest.raises(dist.DistributedError, match="MOMOBS_PROCESS_ID='x' is not an integer"):
        dist.cluster_from(env={**env, "MOMOBS_PROCESS_ID": "x"})


def test_unreachable_coordinator_fails_clearly_within_the_timeout():
    port = _free_port()
    t0 = time.monotonic()
    with pytest.raises(dist.DistributedError, match=r"process 1: could not reach the coordinator"):
        dist.rendezvous(dist.Cluster(f"127.0.0.1:{port}", 2, 1), timeout=1.0)
    assert time.monotonic() - t0 < 5.0


def test_missing_peer_is_named_by_the_coordinator():
    port = _free_port()
    t0 = time.monotonic()
    told = []

    def peer():
        try:
            dist.rendezvous(dist.Cluster(f"127.0.0.1:{port}", 3, 1), timeout=30.0)
        except dist.DistributedError as err:
            told.append(str(err))

    joined = threading.Thread(target=peer)
    joined.start()
    try:
        with pytest.raises(dist.DistributedError, match=r"processes \[2\] of 3 did not join"):
            dist.rendezvous(dist.Cluster(f"127.0.0.1:{port}", 3, 0), timeout=1.5)
    finally:
        joined.join()
    assert time.monotonic() - t0 < 6.0  # the peer that came is told at once, not at its 30 s
    assert told and "gave up waiting for the other processes" in told[0]


def test_rendezvous_of_three_processes():
    port = _free_port()
    errors = []

    def peer(i):
        try:
            dist.rendezvous(dist.Cluster(f"127.0.0.1:{port}", 3, i), timeout=10.0)
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=peer, args=(i,)) for i in (2, 1)]
    for t in threads:
        t.start()
    time.sleep(0.3)  # the peers start first: they retry until the coordinator listens
    dist.rendezvous(dist.Cluster(f"127.0.0.1:{port}", 3, 0), timeout=10.0)
    for t in threads:
        t.join()
    assert not errors


def test_chunk_owners_are_fixed_and_cover_every_chunk():
    owners = [dist.owner(c, 3) for c in range(10)]
    assert owners == [0, 1, 2, 0, 1, 2, 0, 1, 2, 0]


STUDY_TOML = """
[study]
robot = "point_mass"
duration = 0.8
seeds = 12
chunk = 2
settle = 0.1
thresholds = [0.5]

[[scenarios]]
name = "bump"
type = "joint_bump"
amplitude = 3.0
width = 0.1
t0 = 0.2

[gains.FO25]
K = 25.0

[gains.set1]
S1 = 80.0
T1 = 17.9
S2 = 1600.0
T2 = 80.0
"""

# one process of a two-process study; with KILL it SIGKILLs itself after its first chunk
WORKER = """
import os, signal, sys
from momobs_jax.studies import distributed
from momobs_jax.studies.runner import load_study_config, run_study

config, out, coordinator, pid, kill = sys.argv[1:]
distributed.initialize(distributed.Cluster(coordinator, 2, int(pid)), timeout=120)

def on_chunk(c, how):
    if kill == "1" and how == "computed":
        os.kill(os.getpid(), signal.SIGKILL)  # dies with its first chunk on disk

run_study(load_study_config(config), out, progress=False, on_chunk=on_chunk)
"""


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["JAX_PLATFORMS"] = "cpu"
    return env


@pytest.mark.slow
def test_two_processes_killed_and_resumed_equal_one_process_bit_for_bit(tmp_path):
    """Two local CPU processes under ``jax.distributed``: one is SIGKILLed after its first
    chunk (the other is killed too, as a scheduler would), both are started again through
    ``momobs study --coordinator``; the finished chunks are not recomputed and the results
    equal a single-process run bit for bit, written by process 0 alone."""
    config = tmp_path / "study.toml"
    config.write_text(STUDY_TOML)
    single = run_study(load_study_config(config), tmp_path / "single", progress=False)
    out = tmp_path / "two"
    worker = tmp_path / "worker.py"
    worker.write_text(WORKER)
    port = _free_port()
    args = [str(config), str(out), f"127.0.0.1:{port}"]
    procs = [
        subprocess.Popen([sys.executable, str(worker), *args, str(i), str(i)], env=_env(), cwd=ROOT)
        for i in (0, 1)
    ]
    assert procs[1].wait(timeout=300) == -signal.SIGKILL
    deadline = time.monotonic() + 300
    while len(list((out / "chunks").glob("chunk_*.npz"))) < 1 + 3 and time.monotonic() < deadline:
        time.sleep(0.2)  # process 0 finishes its 3 chunks, then waits for the dead one
    procs[0].kill()
    procs[0].wait(timeout=60)
    chunks = sorted((out / "chunks").glob("chunk_*.npz"))
    owners = sorted(int(p.stem.split("_")[1]) % 2 for p in chunks)
    assert owners == [0, 0, 0, 1], [p.name for p in chunks]  # 3 of process 0, 1 of process 1
    assert not (out / "results.npz").exists()
    stamps = {p.name: p.stat().st_mtime_ns for p in chunks}

    port = _free_port()
    cli = [sys.executable, "-m", "momobs_jax.apps.cli", "study", str(config), "--out", str(out),
           "--quiet", "--netcdf", "--coordinator", f"127.0.0.1:{port}",
           "--processes", "2"]  # fmt: skip
    again = [
        subprocess.Popen(
            [*cli, "--process-id", str(i)],
            env=_env(),
            cwd=ROOT,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )  # fmt: skip
        for i in (0, 1)
    ]
    logs = [p.communicate(timeout=300) for p in again]
    assert [p.returncode for p in again] == [0, 0], logs
    assert "(0 of 3 chunks computed" in logs[0][0], logs[0]  # process 0 had all of its own
    assert "(2 of 3 chunks computed" in logs[1][0], logs[1]  # process 1 lost none it finished
    for p in chunks:  # finished chunks were not recomputed
        assert p.stat().st_mtime_ns == stamps[p.name]
    two = load_study(out)
    np.testing.assert_array_equal(two.values, single.values)
    assert two.coords == single.coords
    import xarray as xr

    with xr.open_dataset(out / "results.nc", engine="scipy") as ds:  # written by process 0
        np.testing.assert_array_equal(ds["values"].values, single.values)
        assert list(ds["gain_set"].values) == ["FO25", "set1"]


@pytest.mark.slow
def test_cli_fails_clearly_when_the_coordinator_is_unreachable(tmp_path):
    config = tmp_path / "study.toml"
    config.write_text(STUDY_TOML)
    cli = [sys.executable, "-m", "momobs_jax.apps.cli", "study", str(config), "--out",
           str(tmp_path / "o"), "--coordinator", f"127.0.0.1:{_free_port()}", "--processes",
           "2", "--process-id", "1", "--timeout", "2"]  # fmt: skip
    t0 = time.monotonic()
    done = subprocess.run(cli, env=_env(), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done
    assert (
        done.stderr.strip()
        .splitlines()[-1]
        .startswith("momobs study: error: process 1: could not reach the coordinator at 127.0.0.1:")
    ), done.stderr
    assert time.monotonic() - t0 < 60
    assert not (tmp_path / "o").exists()  # nothing started
