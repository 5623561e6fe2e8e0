"""Several processes, or several hosts, on one study, through ``jax.distributed``.

Every process runs the same study config into the same output folder. Chunk ``c`` of the
seeds belongs to process ``c mod N`` (the split is fixed, so a restarted process resumes
exactly its own chunks); each process computes its chunks on its local devices and writes
each one as it finishes (nothing finished is lost when a process dies); at the end the
chunks are gathered to every process through JAX's collectives (``process_allgather``: no
shared file system needed) and process 0 alone writes the manifest, ``results.npz`` and the
summary. Seeds are independent, so the only communication is that final gather.

Before ``jax.distributed.initialize`` the processes meet at a small rendezvous of our own
(a TCP socket on the coordinator's port + 1): JAX's own start-up aborts the process with a
C++ ``DEADLINE_EXCEEDED`` trace when a peer is missing, where this names who is missing,
where it looked, and what to check, as a :class:`DistributedError` within ``timeout``.

Where the cluster comes from, first found wins: the arguments (``momobs study
--coordinator HOST:PORT --processes N --process-id I``), the environment
(``MOMOBS_COORDINATOR``, ``MOMOBS_NUM_PROCESSES``, ``MOMOBS_PROCESS_ID``), or ``"auto"``:
JAX's own cluster detection (SLURM, Open MPI, Kubernetes, ...), without the rendezvous.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

ENV = ("MOMOBS_COORDINATOR", "MOMOBS_NUM_PROCESSES", "MOMOBS_PROCESS_ID")


class DistributedError(ConnectionError):
    """A multi-process study could not start: a peer missing, an address unreachable, a
    flag missing (an ``OSError``: the command line prints it as one line)."""


class Cluster(NamedTuple):
    """Who this process is: ``coordinator`` ``"host:port"`` (``None``: JAX's auto-detection),
    ``num_processes`` and ``process_id`` (0 is the coordinator and writes the results)."""

    coordinator: str | None
    num_processes: int
    process_id: int


def cluster_from(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    env: Mapping[str, str] = os.environ,
) -> Cluster | None:
    """The cluster from the arguments, else from ``MOMOBS_*`` variables; ``None`` for a
    single process. ``coordinator="auto"`` asks JAX to detect the cluster (SLURM, ...)."""
    coordinator = coordinator or env.get(ENV[0])
    if num_processes is None and env.get(ENV[1]):
        num_processes = _integer(ENV[1], env[ENV[1]])
    if process_id is None and env.get(ENV[2]):
        process_id = _integer(ENV[2], env[ENV[2]])
    if coordinator is None:
        if num_processes not in (None, 1) or process_id not in (None, 0):
            raise DistributedError(
                "--processes/--process-id given without --coordinator HOST:PORT (or "
                "MOMOBS_COORDINATOR); give the address of process 0, or 'auto' on a cluster"
            )
        return None
    if coordinator == "auto":
        return Cluster(None, num_processes or 0, process_id or 0)
    _address(coordinator)
    if num_processes is None or process_id is None:
        raise DistributedError(
            f"--coordinator {coordinator} needs --processes N and --process-id I (or "
            "MOMOBS_NUM_PROCESSES and MOMOBS_PROCESS_ID)"
        )
    if num_processes < 1:
        raise DistributedError(f"--processes must be >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise DistributedError(
            f"--process-id must be in 0..{num_processes - 1} for {num_processes} processes, "
            f"got {process_id}"
        )
    return Cluster(coordinator, num_processes, process_id)


def _integer(name: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise DistributedError(f"{name}={text!r} is not an integer") from None


def _address(coordinator: str) -> tuple[str, int]:
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65535:
        raise DistributedError(
            f"coordinator address {coordinator!r} is not HOST:PORT (e.g. 10.0.0.1:12355; the "
            "port + 1 is used too, for the start-up rendezvous)"
        )
    return host, int(port)


def rendezvous(cluster: Cluster, timeout: float = 60.0) -> None:
    """Meet every process at ``coordinator``'s port + 1 within ``timeout`` seconds, or raise
    :class:`DistributedError` naming who did not come."""
    host, port = _address(str(cluster.coordinator))
    deadline = time.monotonic() + timeout
    if cluster.process_id == 0:
        with socket.create_server(("", port + 1), reuse_port=False) as server:
            server.settimeout(0.2)
            joined: set[int] = set()
            peers: list[socket.socket] = []
            answer = b"no"
            try:
                while len(joined) < cluster.num_processes - 1:
                    if time.monotonic() > deadline:
                        missing = sorted(set(range(1, cluster.num_processes)) - joined)
                        raise DistributedError(
                            f"process 0: processes {missing} of {cluster.num_processes} did not "
                            f"join at port {port + 1} within {timeout:g} s; start them with "
                            f"--coordinator <this host>:{port} and check the firewall"
                        )
                    try:
                        conn, _ = server.accept()
                    except TimeoutError:
                        continue
                    conn.settimeout(5.0)
                    pid = int.from_bytes(conn.recv(4), "big")
                    joined.add(pid)
                    peers.append(conn)
                answer = b"go"  # everyone is here
            finally:
                for conn in peers:
                    try:
                        conn.sendall(answer)
                    except OSError:
                        pass
                    conn.close()
        return
    while True:
        answer = b""
        try:
            with socket.create_connection((host, port + 1), timeout=1.0) as conn:
                conn.sendall(cluster.process_id.to_bytes(4, "big"))
                conn.settimeout(max(deadline - time.monotonic(), 0.1))
                answer = conn.recv(2)
        except OSError:
            pass  # not listening yet: try again until the deadline
        if answer == b"go":
            return
        if answer == b"no":
            raise DistributedError(
                f"process {cluster.process_id}: the coordinator at {host}:{port + 1} gave up "
                "waiting for the other processes (its own error names them)"
            )
        if time.monotonic() > deadline:
            raise DistributedError(
                f"process {cluster.process_id}: could not reach the coordinator at "
                f"{host}:{port + 1} within {timeout:g} s; start process 0 first (same "
                "--coordinator), check the address and that the port is open"
            )
        time.sleep(0.2)


def initialize(cluster: Cluster, timeout: float = 60.0) -> None:
    """``jax.distributed.initialize`` for ``cluster``, after :func:`rendezvous` (unless the
    cluster is auto-detected); CPU processes use gloo collectives. Call it before anything
    runs on a JAX device (``momobs study`` does)."""
    import jax

    if jax.distributed.is_initialized():
        return
    if cluster.coordinator is not None:
        rendezvous(cluster, timeout)
    # CPU devices talk through gloo (GPUs through NCCL, unaffected); asking which backend
    # runs would start it, which jax.distributed must precede
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if cluster.coordinator is None:
        jax.distributed.initialize(initialization_timeout=int(timeout))
    else:
        jax.distributed.initialize(
            coordinator_address=cluster.coordinator,
            num_processes=cluster.num_processes,
            process_id=cluster.process_id,
            initialization_timeout=int(timeout),
        )
    # the first collective sets up the communicators and gives up after 30 s; done here,
    # while every process is present, the final gather may wait for slower peers
    from jax.experimental import multihost_utils

    multihost_utils.process_allgather(np.zeros(1, np.float32))


def owner(chunk: int, num_processes: int) -> int:
    """The process that computes chunk ``chunk``: fixed, so a restart resumes its own."""
    return chunk % num_processes


def gather(parts: Mapping[int, np.ndarray], n_chunks: int, shape, dtype) -> list[np.ndarray]:
    """Every chunk on every process: each process gives the chunks it owns, the others are
    filled in through ``process_allgather`` (bit for bit: no conversion). ``shape(c)`` is
    chunk ``c``'s shape, ``dtype`` the values' dtype (the same on every process)."""
    import jax
    from jax.experimental import multihost_utils

    me, count = jax.process_index(), jax.process_count()
    full = []
    for c in range(n_chunks):
        mine = owner(c, count) == me
        value = np.asarray(parts[c] if mine else np.zeros(shape(c), dtype), dtype)
        stacked = np.asarray(multihost_utils.process_allgather(value))
        full.append(stacked[owner(c, count)])
    return full


def barrier(name: str) -> None:
    """Wait for every process (a no-op for one)."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
