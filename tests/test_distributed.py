"""Several processes on one study (``jax.distributed``), proven with local CPU processes."""

import socket
import threading
import time

import pytest

from momobs_jax.studies import distributed as dist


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
