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

ROOT = Path(__file__).resolve().parents[2]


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


def _meet_in_threads(port, ids, n, timeout=10.0, identity=None):
    """``rendezvous`` of processes ``ids`` of ``n`` in threads: {id: link or error}."""
    got = {}

    def one(i):
        try:
            got[i] = dist.rendezvous(dist.Cluster(f"127.0.0.1:{port}", n, i), timeout, identity)
        except Exception as err:  # noqa: BLE001 - returned
            got[i] = err

    threads = [threading.Thread(target=one, args=(i,)) for i in ids]
    for t in threads:
        t.start()
    return threads, got


def _close(links):
    for link in links:
        if not isinstance(link, Exception):
            link.close()


def test_rendezvous_of_three_processes():
    port = _free_port()
    threads, got = _meet_in_threads(port, (2, 1), 3)
    time.sleep(0.3)  # the peers start first: they retry until the coordinator listens
    coordinator = dist.rendezvous(dist.Cluster(f"127.0.0.1:{port}", 3, 0), timeout=10.0)
    for t in threads:
        t.join()
    _close([coordinator, *got.values()])
    assert not [e for e in got.values() if isinstance(e, Exception)], got


def _hello(port, line: bytes):
    """Send ``line`` to the rendezvous at ``port`` + 1 (retrying until it listens); the
    open socket."""
    deadline = time.monotonic() + 120  # a process starting on a loaded machine
    while time.monotonic() < deadline:
        try:
            sock = socket.create_connection(("127.0.0.1", port + 1), timeout=2.0)
        except OSError:
            time.sleep(0.05)
            continue
        sock.sendall(line)
        return sock
    raise RuntimeError("the rendezvous never listened")


def test_only_a_versioned_hello_counts_as_a_peer():
    """A client that sends 4 bytes (the old protocol's whole hello), a garbage line, or a
    hello of another protocol version is not counted: process 0 still waits for process 1,
    is told why in the other version's case, and meets the real process 1 afterwards."""
    port = _free_port()
    threads, got = _meet_in_threads(port, (0,), 2)
    strays = [_hello(port, (1).to_bytes(4, "big")), _hello(port, b"GET / HTTP/1.0\r\n\r\n")]
    other = _hello(port, b"momobs-rendezvous/2 study=- process=1 of=2\n")
    other.settimeout(5.0)
    assert other.recv(512).startswith(b"momobs-rendezvous/1 no process 0 speaks")
    time.sleep(0.5)
    assert 0 not in got  # none of those was counted as process 1
    member = dist.rendezvous(dist.Cluster(f"127.0.0.1:{port}", 2, 1), timeout=10.0)
    threads[0].join()
    _close([member, got[0]])
    for sock in [*strays, other]:
        sock.close()
    assert not isinstance(got[0], Exception), got


def test_another_study_or_count_is_refused_on_every_process():
    port = _free_port()
    threads, got = _meet_in_threads(port, (0, 1), 3, identity="0" * 16)
    time.sleep(0.3)
    with pytest.raises(dist.DistributedError, match=r"process 2: process 2 .* runs another study"):
        dist.rendezvous(dist.Cluster(f"127.0.0.1:{port}", 3, 2), 10.0, "1" * 16)
    for t in threads:
        t.join()
    for i in (0, 1):
        assert isinstance(got[i], dist.DistributedError), got
        assert f"process {i}: process 2" in str(got[i]) and "runs another study" in str(got[i])


def test_a_late_duplicate_is_refused_while_the_study_runs():
    port = _free_port()
    threads, got = _meet_in_threads(port, (0, 1), 2)
    for t in threads:
        t.join()
    got[0].watch()  # process 0 answers late arrivals from its thread
    t0 = time.monotonic()
    with pytest.raises(dist.DistributedError, match=r"process 1: process 0 already runs"):
        dist.rendezvous(dist.Cluster(f"127.0.0.1:{port}", 2, 1), timeout=10.0)
    assert time.monotonic() - t0 < 3.0
    _close([got[1], got[0]])


def test_a_silent_program_on_the_rendezvous_port_is_named():
    port = _free_port()
    with socket.create_server(("127.0.0.1", port + 1)):  # accepts (backlog), never answers
        with pytest.raises(dist.DistributedError, match="accepts connections but does not answer"):
            dist.rendezvous(dist.Cluster(f"127.0.0.1:{port}", 2, 1), timeout=1.5)


def test_a_busy_port_is_found_as_jax_would_find_it():
    with socket.create_server(("127.0.0.1", 0)) as busy:
        assert dist.port_in_use(busy.getsockname()[1])
    assert not dist.port_in_use(_free_port())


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


# --- faults injected into real `momobs study` processes -------------------------------------
#: seconds given as --timeout to the processes of a failing study, and what a process may
#: take on top of it (Python and JAX start in a few seconds; a loaded machine is slower)
FAULT_TIMEOUT, MARGIN = 10, 30


def _study(config, out, port, n, i, timeout=FAULT_TIMEOUT, *extra):
    cli = [sys.executable, "-m", "momobs_jax.apps.cli", "study", str(config), "--out", str(out),
           "--quiet", "--coordinator", f"127.0.0.1:{port}", "--processes", str(n),
           "--process-id", str(i), "--timeout", str(timeout), *extra]  # fmt: skip
    return subprocess.Popen(cli, env=_env(), cwd=ROOT, text=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)  # fmt: skip


def _ends(procs, limit):
    """Each process's exit status, seconds from now until it ended, and stderr lines; a
    process still running after ``limit`` seconds is killed (status None)."""
    t0 = time.monotonic()
    ended = [None] * len(procs)
    while None in ended and time.monotonic() - t0 < limit:
        for k, p in enumerate(procs):
            if ended[k] is None and p.poll() is not None:
                ended[k] = time.monotonic() - t0
        time.sleep(0.05)
    out = []
    for k, p in enumerate(procs):
        status = p.poll()
        if status is None:
            p.kill()
        _, err = p.communicate()
        out.append((status, ended[k], err.strip().splitlines()))
    return out


def _assert_all_fail(results, *phrases, limit=FAULT_TIMEOUT + MARGIN):
    for i, (status, seconds, lines) in enumerate(results):
        assert status == 2, (i, status, lines)
        assert seconds < limit, (i, seconds)
        assert len(lines) == 1 and lines[0].startswith("momobs study: error: "), (i, lines)
        for phrase in phrases:
            assert phrase in lines[0], (i, phrase, lines)


@pytest.fixture
def config(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text(STUDY_TOML)
    return path


@pytest.mark.slow
def test_another_config_in_one_folder_ends_every_process(config, tmp_path):
    """Two processes, one with another --seeds (another study), one --out: refused at the
    rendezvous, before JAX, on both (they used to hang in JAX's barriers, then abort)."""
    port = _free_port()
    out = tmp_path / "o"
    procs = [_study(config, out, port, 2, 0), _study(config, out, port, 2, 1, FAULT_TIMEOUT,
                                                      "--seeds", "10")]  # fmt: skip
    _assert_all_fail(_ends(procs, FAULT_TIMEOUT + MARGIN), "process 1 (", "runs another study")
    assert not out.exists()  # nothing started


@pytest.mark.slow
def test_a_busy_coordinator_port_ends_every_process(config, tmp_path):
    """The coordinator's port taken by another program: one line naming it and another
    port, on both processes (JAX segfaulted on process 0 and aborted process 1)."""
    port = _free_port()
    with socket.create_server(("127.0.0.1", port)):
        procs = [_study(config, tmp_path / "o", port, 2, i) for i in (0, 1)]
        results = _ends(procs, FAULT_TIMEOUT + MARGIN)
    _assert_all_fail(results, f"port {port} of --coordinator is in use", "--coordinator 127.0.0.1:")
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_a_duplicate_process_id_ends_every_process(config, tmp_path):
    """Ids 0, 1, 1 of 3: every process says which id was given twice, within --timeout
    (they used to wait 42 s and say 'start process 0 first')."""
    port = _free_port()
    procs = [_study(config, tmp_path / "o", port, 3, i) for i in (0, 1, 1)]
    _assert_all_fail(_ends(procs, FAULT_TIMEOUT + MARGIN), "two processes gave --process-id 1")


@pytest.mark.slow
def test_a_stray_client_is_no_peer_and_the_study_completes(config, tmp_path):
    """A client sending 4 bytes to port + 1 before process 1 starts is not counted (it used
    to be process 1, and the real one was then refused): the study completes with the two
    real processes, bit for bit as one process."""
    single = run_study(load_study_config(config), tmp_path / "single", progress=False)
    port = _free_port()
    out = tmp_path / "two"
    procs = [_study(config, out, port, 2, 0, 120)]
    stray = _hello(port, (1).to_bytes(4, "big"))  # and it stays connected, saying nothing else
    time.sleep(1.0)
    procs.append(_study(config, out, port, 2, 1, 120))
    results = _ends(procs, 300)
    stray.close()
    assert [r[0] for r in results] == [0, 0], results
    np.testing.assert_array_equal(load_study(out).values, single.values)


@pytest.mark.slow
def test_a_failure_after_the_start_ends_every_process(config, tmp_path):
    """Process 1's --out holds something else: it fails after JAX started; process 0 is
    told (it would wait in the final gather) and both end with one line, exit 2, through
    os._exit (not JAX's shutdown barrier)."""
    port = _free_port()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "notes.txt").write_text("not a study")
    procs = [_study(config, tmp_path / "a", port, 2, 0), _study(config, tmp_path / "b", port, 2, 1)]
    results = _ends(procs, FAULT_TIMEOUT + MARGIN)
    _assert_all_fail(results, "is not empty and holds no study manifest")
    assert results[0][2][0].startswith("momobs study: error: process 1 failed: ")


@pytest.mark.slow
def test_another_robot_file_behind_one_config_ends_every_process(tmp_path):
    """The same config text on two hosts, naming robot files that differ: the rendezvous
    cannot see it, the study hash does (once JAX runs): every process says so, exit 2,
    instead of gathering chunks of two studies into one result."""
    arm = (ROOT / "momobs_jax" / "robots" / "models" / "arm7.xml").read_text()
    text = STUDY_TOML.replace('robot = "point_mass"', 'robot = "arm.xml"')
    for host, edit in (("a", ""), ("b", "<!-- edited -->\n")):
        (tmp_path / host).mkdir()
        (tmp_path / host / "study.toml").write_text(text)
        (tmp_path / host / "arm.xml").write_text(arm + edit)
    port = _free_port()
    procs = [_study(tmp_path / h / "study.toml", tmp_path / h / "o", port, 2, i)
             for i, h in enumerate("ab")]  # fmt: skip
    _assert_all_fail(_ends(procs, FAULT_TIMEOUT + MARGIN), "the processes run different studies")


@pytest.mark.slow
def test_a_killed_process_ends_the_others(config, tmp_path):
    """Process 1 SIGKILLed once it wrote a chunk: process 0 finishes its own chunks, then
    ends with one line naming process 1, instead of waiting in the final gather."""
    port = _free_port()
    procs = [_study(config, tmp_path / "a", port, 2, 0), _study(config, tmp_path / "b", port, 2, 1)]
    deadline = time.monotonic() + 300
    while not list((tmp_path / "b" / "chunks").glob("chunk_*.npz")):
        assert time.monotonic() < deadline and procs[1].poll() is None
        time.sleep(0.05)
    procs[1].kill()
    (status, seconds, lines), _ = _ends(procs, FAULT_TIMEOUT + MARGIN)
    assert status == 2 and len(lines) == 1, (status, "\n".join(lines))
    assert "process 1 (127.0.0.1:" in lines[0] and "ended before the study finished" in lines[0]
    assert len(list((tmp_path / "a" / "chunks").glob("chunk_*.npz"))) == 3  # its own, all kept
