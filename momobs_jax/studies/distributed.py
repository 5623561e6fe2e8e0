"""Several processes, or several hosts, on one study, through ``jax.distributed``.

Every process runs the same study config into the same output folder. Chunk ``c`` of the
seeds belongs to process ``c mod N`` (the split is fixed, so a restarted process resumes
exactly its own chunks); each process computes its chunks on its local devices and writes
each one as it finishes (nothing finished is lost when a process dies); at the end the
chunks are gathered to every process through JAX's collectives (``process_allgather``: no
shared file system needed) and process 0 alone writes the manifest, ``results.npz`` and the
summary. Seeds are independent, so the only communication is that final gather.

Before ``jax.distributed.initialize`` the processes meet at a rendezvous of our own, a TCP
socket on the coordinator's port + 1, where everything JAX would meet with a hang or a C++
abort is settled first, as one :class:`DistributedError` line on every process within
``timeout``. Each process says, in one line::

    momobs-rendezvous/1 study=<16 hex digits> process=<i> of=<N>

(:data:`MAGIC`; ``study`` is :func:`study_identity`, the config as given). Process 0 checks
that its port is free (JAX would segfault on a busy one), counts only hellos of that exact
form (anything else is ignored: a port scanner is no peer), refuses the study on every
process when one runs another study or two give the same id, and answers each hello
``momobs-rendezvous/1 wait`` at once (it counts), then ``momobs-rendezvous/1 go`` or
``momobs-rendezvous/1 no <why>`` (the line every process prints). After ``go`` the sockets
stay open as a control line: a process that fails says ``fail <line>`` and every process
ends with that line (exit 2, through :func:`abort`, never in JAX's barriers); a process that
vanishes is noticed (the others finish their own chunks, then stop); process 0 says
``done`` once the results are written; a late or duplicate process is refused. What the
rendezvous cannot see (the robot and gain files' contents, what ``simulator = "auto"``
resolves to) is compared by :func:`agree` once JAX runs.

Where the cluster comes from, first found wins: the arguments (``momobs study
--coordinator HOST:PORT --processes N --process-id I``), the environment
(``MOMOBS_COORDINATOR``, ``MOMOBS_NUM_PROCESSES``, ``MOMOBS_PROCESS_ID``), or ``"auto"``:
JAX's own cluster detection (SLURM, Open MPI, Kubernetes, ...), without the rendezvous.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import selectors
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import NamedTuple, NoReturn

import numpy as np

ENV = ("MOMOBS_COORDINATOR", "MOMOBS_NUM_PROCESSES", "MOMOBS_PROCESS_ID")

#: the rendezvous protocol and its version: the first word of every line it sends
MAGIC = "momobs-rendezvous/1"
_HELLO = re.compile(rb"momobs-rendezvous/1 study=([0-9a-f]{16}|-) process=(\d{1,6}) of=(\d{1,6})")
_LINE_MAX = 512  # bytes: a longer first line is no hello
_SAY_WITHIN = 3.0  # seconds a connection has to say its hello before it is dropped
_GRACE = 2.0  # seconds process 0 waits for the others to end after telling them to stop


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


def study_identity(config, **overrides) -> str:
    """What every process must agree on before JAX starts: a digest of the config file as
    parsed (not its layout) and of the command line's ``overrides`` (``seeds``,
    ``simulator``; ``None`` for none). It is read without JAX (checking a config loads the
    robot onto a device, which ``jax.distributed`` must precede); what it cannot see (the
    robot and gain files' contents, what ``simulator = "auto"`` resolves to) is compared
    once JAX runs, by :func:`agree` on the study's hash."""
    from momobs_jax._toml import read_toml
    from momobs_jax.studies.config import StudyConfigError

    raw = read_toml(config, "study config", "see momobs_jax/studies/*.toml", StudyConfigError)
    text = json.dumps({"config": raw, **overrides}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _hello(cluster: Cluster, identity: str | None) -> bytes:
    study = identity or "-"
    return (
        f"{MAGIC} study={study} process={cluster.process_id} of={cluster.num_processes}\n".encode()
    )


def port_in_use(port: int) -> bool:
    """Whether ``port`` cannot be bound on every address, as JAX's coordination service
    binds it (``[::]``, dual stack; a port in ``TIME_WAIT`` counts as free, as for JAX)."""
    for family, host in ((socket.AF_INET6, "::"), (socket.AF_INET, "")):
        try:
            probe = socket.socket(family, socket.SOCK_STREAM)
        except OSError:
            continue  # no IPv6 here
        with probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6:
                with contextlib.suppress(OSError):
                    probe.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
            try:
                probe.bind((host, port))
            except OSError as err:
                if err.errno == errno.EADDRINUSE:
                    return True
                continue  # IPv6 present but unusable: try IPv4
            return False
    return False


def _free_pair() -> int | None:
    """A port that is free here, with its successor (for a suggestion in a message)."""
    for _ in range(20):
        with socket.socket() as s:
            s.bind(("", 0))
            port = s.getsockname()[1]
        if port < 65534 and not port_in_use(port) and not port_in_use(port + 1):
            return port
    return None


def _another(host: str) -> str:
    port = _free_pair()
    if port is None:
        return "choose another --coordinator port for every process"
    return f"start every process with another port, e.g. --coordinator {host}:{port}"


def _name(addr) -> str:
    return f"{addr[0]}:{addr[1]}"


def _report(message: str) -> None:
    print(f"error: {message}", file=sys.stderr, flush=True)


class _Conn:
    """A connection at process 0: its socket, where from, what it has said so far, when it
    came, and its process id once its hello was accepted."""

    def __init__(self, sock: socket.socket, addr):
        self.sock, self.addr, self.buf = sock, _name(addr), b""
        self.since, self.pid = time.monotonic(), -1

    def lines(self) -> list[bytes] | None:
        """The complete lines it sent since the last call; ``None`` once it closed."""
        try:
            data = self.sock.recv(4096)
        except (BlockingIOError, TimeoutError):
            return []
        except OSError:
            return None
        if not data:
            return None
        self.buf += data
        *lines, self.buf = self.buf.split(b"\n")
        return lines

    def say(self, line: str) -> None:
        """Send one line (short: it fits the socket's buffer, so no blocking needed)."""
        with contextlib.suppress(OSError):
            self.sock.sendall(line.encode() + b"\n")


class _Link:
    """This process's side of the rendezvous once everyone met: the control line to the
    others (module docstring), the phase of the study, and a peer found missing."""

    def __init__(self, cluster: Cluster, where: str):
        self.cluster, self.where = cluster, where
        self.lock = threading.Lock()
        self.phase = "compute"  # then "gather", then "done"
        self.lost: str | None = None
        self.finished = threading.Event()
        self.closed = False

    # what the watcher finds
    def _vanished(self, message: str, after_gather_too: bool) -> None:
        with self.lock:
            if self.closed or (self.phase == "done" and not after_gather_too):
                return
            self.lost = self.lost or message
            if self.phase == "compute":  # its own chunks are still worth finishing
                return
        abort(message, relayed=False)  # the main thread may be stuck in a collective

    def enter_gather(self) -> None:
        with self.lock:
            self.phase = "gather"
            lost = self.lost
        if lost is not None:
            raise DistributedError(lost)

    def lost_within(self, seconds: float) -> str | None:
        """The process found gone, waiting up to ``seconds`` for the watcher to notice."""
        end = time.monotonic() + seconds
        while self.lost is None and time.monotonic() < end:
            time.sleep(0.05)
        return self.lost

    def leave_gather(self) -> None:
        with self.lock:
            self.phase = "done"

    def watch(self) -> None:
        """Serve the control line from a thread of its own, until the process ends."""
        threading.Thread(target=self._watch, name="momobs-rendezvous", daemon=True).start()

    def _watch(self) -> None:
        raise NotImplementedError

    def send_failure(self, line: str, relayed: bool, source: int = -1) -> None:
        """Tell the others that the study stops (``line``: what they print); ``relayed``:
        it came from ``source`` (process 0 passes it on to the rest)."""
        raise NotImplementedError

    def finish(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _Coordinator(_Link):
    """Process 0's side: the listening socket and one connection per other process."""

    def __init__(self, cluster: Cluster, identity: str | None, host: str, port: int,
                 server: socket.socket):  # fmt: skip
        super().__init__(cluster, f"port {port + 1}")
        self.identity, self.host, self.port, self.server = identity or "-", host, port, server
        server.setblocking(False)
        self.sel = selectors.DefaultSelector()
        self.sel.register(server, selectors.EVENT_READ, None)
        self.joined: dict[int, _Conn] = {}
        self.refusal: str | None = None
        self.told: set[int] = set()
        self.ignored: list[str] = []
        self.started = False

    def _drop(self, c: _Conn) -> None:
        with contextlib.suppress(KeyError, ValueError):
            self.sel.unregister(c.sock)
        c.sock.close()

    def refuse(self, why: str) -> None:
        """Stop the study on every process: those that joined are told now, those that
        come later when they come."""
        if self.refusal is None:
            self.refusal = why
        for pid, c in list(self.joined.items()):
            c.say(f"{MAGIC} no {self.refusal}")
            self.told.add(pid)
            self._drop(c)
        self.joined.clear()

    def meet(self, deadline: float, timeout: float) -> None:
        n = self.cluster.num_processes
        if port_in_use(self.port):
            self.refuse(
                f"port {self.port} of --coordinator is in use on process 0's host; "
                + _another(self.host)
            )
        while True:
            if self.refusal is None and len(self.joined) == n - 1:
                if not port_in_use(self.port):  # once more: it may have been taken since
                    for c in self.joined.values():
                        c.say(f"{MAGIC} go")
                    self.started = True
                    return
                self.refuse(f"port {self.port} of --coordinator was taken on process 0's host "
                            f"during the rendezvous; {_another(self.host)}")  # fmt: skip
            if self.refusal is not None and self.told >= set(range(1, n)):
                raise DistributedError(f"process 0: {self.refusal}")
            now = time.monotonic()
            if now > deadline:
                if self.refusal is not None:
                    raise DistributedError(f"process 0: {self.refusal}")
                missing = sorted(set(range(1, n)) - set(self.joined))
                seen = f" (ignored: {'; '.join(self.ignored[-3:])})" if self.ignored else ""
                why = (
                    f"processes {missing} of {n} did not join at port {self.port + 1} within "
                    f"{timeout:g} s{seen}; start them with --coordinator <this host>:"
                    f"{self.port} and check the firewall"
                )
                for c in self.joined.values():
                    c.say(f"{MAGIC} no process 0 gave up waiting for the other processes: {why}")
                    self._drop(c)
                raise DistributedError(f"process 0: {why}")
            self._serve(min(0.2, max(deadline - now, 0.01)))

    def _serve(self, wait: float) -> None:
        """Accept, read and answer for up to ``wait`` seconds (before and after ``go``)."""
        for key, _ in self.sel.select(wait):
            if key.data is None:
                try:
                    sock, addr = self.server.accept()
                except OSError:
                    continue
                sock.setblocking(False)
                self.sel.register(sock, selectors.EVENT_READ, _Conn(sock, addr))
                continue
            c: _Conn = key.data
            lines = c.lines()
            if c.pid >= 0:  # a process that joined
                if lines is None:
                    self._drop(c)
                    if self.joined.get(c.pid) is c:
                        del self.joined[c.pid]
                        if self.started:
                            self._vanished(
                                f"process {c.pid} ({c.addr}) ended before the study finished "
                                "(its finished chunks are kept: start every process again to "
                                "resume)",
                                after_gather_too=False,
                            )
                    continue
                for line in lines:
                    if line.startswith(b"fail ") and self.started:
                        abort(line[5:].decode(errors="replace"), relayed=True, source=c.pid)
                continue
            if lines is None or (not lines and len(c.buf) > _LINE_MAX):
                self._ignore(c, c.buf)
            elif lines:
                self._greet(c, lines[0])
        now = time.monotonic()
        for key in list(self.sel.get_map().values()):
            c = key.data
            if c is not None and c.pid < 0 and now - c.since > _SAY_WITHIN:
                self._ignore(c, c.buf)

    def _ignore(self, c: _Conn, said: bytes) -> None:
        self.ignored.append(f"{c.addr} sent {said[:40]!r}, not a {MAGIC} hello")
        self._drop(c)

    def _greet(self, c: _Conn, line: bytes) -> None:
        n = self.cluster.num_processes
        hello = _HELLO.fullmatch(line.strip())
        if hello is None:
            if line.startswith(MAGIC.split("/")[0].encode()):  # another version of ours
                c.say(f"{MAGIC} no process 0 speaks {MAGIC}; install the same momobs-jax on "
                      "every host")  # fmt: skip
            self._ignore(c, line)
            return
        study, pid, count = hello[1].decode(), int(hello[2]), int(hello[3])
        if not 0 < pid < count:
            self._ignore(c, line)
            return
        if self.started:
            c.say(
                f"{MAGIC} no process 0 already runs its study with all {n} processes (process "
                f"{pid} joined from {self.joined[pid].addr if pid in self.joined else 'elsewhere'}"
                "): a duplicate --process-id, or a restart while the others run? stop every "
                "process, then start them all"
            )
            self._drop(c)
            return
        if self.refusal is None and (study != self.identity or count != n):
            self.refuse(
                f"process {pid} ({c.addr}) runs another study than process 0 (study {study} of "
                f"{count} processes there, {self.identity} of {n} at process 0): start every "
                "process with the same config file, --seeds, --simulator and --processes"
            )
        if self.refusal is None and pid in self.joined:
            first = self.joined[pid]
            if _alive(first.sock):
                self.refuse(
                    f"two processes gave --process-id {pid} ({first.addr} and {c.addr}): give "
                    f"each process its own id in 0..{n - 1}"
                )
            else:  # the first went away (killed and started again): the new one counts
                self._drop(first)
                del self.joined[pid]
        if self.refusal is not None:
            c.say(f"{MAGIC} no {self.refusal}")
            self.told.add(pid)
            self._drop(c)
            return
        c.pid = pid
        self.joined[pid] = c
        c.say(f"{MAGIC} wait")

    def _watch(self) -> None:
        while not self.closed:
            try:
                self._serve(0.5)
            except (OSError, ValueError):  # closed under us
                if self.closed:
                    return
                raise

    def send_failure(self, line: str, relayed: bool, source: int = -1) -> None:
        with self.lock:
            self.closed = True  # what happens next is no news
        peers = [c for pid, c in self.joined.items() if pid != source]
        for c in peers:
            c.say(f"fail {line}")
        end = time.monotonic() + _GRACE  # let them end first: process 0 holds JAX's service
        for c in peers:
            with contextlib.suppress(OSError):
                c.sock.setblocking(True)
                while time.monotonic() < end:
                    c.sock.settimeout(max(end - time.monotonic(), 0.01))
                    if not c.sock.recv(4096):
                        break

    def finish(self) -> None:
        with self.lock:
            self.phase = "done"
        for c in list(self.joined.values()):
            c.say("done")

    def close(self) -> None:
        with self.lock:
            self.closed = True
        for key in list(self.sel.get_map().values()):
            if key.data is not None:
                key.data.sock.close()
        self.server.close()


def _alive(sock: socket.socket) -> bool:
    """Whether the other end of a connection is still there (it said nothing yet)."""
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) != b""
    except BlockingIOError:
        return True
    except OSError:
        return False


class _Member(_Link):
    """The side of a process other than 0: its connection to process 0."""

    def __init__(self, cluster: Cluster, where: str, sock: socket.socket, rest: bytes = b""):
        super().__init__(cluster, where)
        self.sock, self.rest = sock, rest  # rest: what came after ``go``

    def _watch(self) -> None:
        buf = self.rest
        self.sock.settimeout(None)
        while True:
            try:
                data = self.sock.recv(4096)
            except OSError:
                data = b""
            if not data:
                if self.finished.is_set():
                    return
                self._vanished(
                    f"process 0 (at {self.where}) ended before the study finished (the finished "
                    "chunks are kept: start every process again to resume)",
                    after_gather_too=True,
                )
                return
            buf += data
            *lines, buf = buf.split(b"\n")
            for line in lines:
                if line == b"done":
                    self.finished.set()
                elif line.startswith(b"fail "):
                    abort(line[5:].decode(errors="replace"), relayed=True)

    def send_failure(self, line: str, relayed: bool, source: int = -1) -> None:
        with self.lock:
            self.closed = True
        if not relayed:
            with contextlib.suppress(OSError):
                self.sock.settimeout(1.0)
                self.sock.sendall(f"fail {line}\n".encode())

    def finish(self) -> None:
        with self.lock:
            self.phase = "done"
        self.finished.wait()  # process 0 writes the results; a failure ends this process

    def close(self) -> None:
        with self.lock:
            self.closed = True
        self.sock.close()


def rendezvous(cluster: Cluster, timeout: float = 60.0, identity: str | None = None) -> _Link:
    """Meet every process at ``coordinator``'s port + 1 within ``timeout`` seconds (module
    docstring: the hello, what is refused); the open control line, to :func:`initialize`.

    Raises:
      DistributedError: one line, on every process: who did not come, a busy port, another
        study (``identity``, :func:`study_identity`) or process count, a duplicate id.
    """
    host, port = _address(str(cluster.coordinator))
    deadline = time.monotonic() + timeout
    if cluster.process_id == 0:
        try:
            server = socket.create_server(("", port + 1), reuse_port=False)
        except OSError as err:
            raise DistributedError(
                f"process 0: port {port + 1} (--coordinator's port + 1, the rendezvous) is "
                f"in use here ({err.strerror or err}): another study's process 0? " + _another(host)
            ) from None
        coordinator = _Coordinator(cluster, identity, host, port, server)
        try:
            coordinator.meet(deadline, timeout)
        except BaseException:
            coordinator.close()
            raise
        return coordinator
    me = f"process {cluster.process_id}"
    where = f"{host}:{port + 1}"
    note, waited, silent = "", False, False
    while True:
        line, rest, sock = b"", b"", None
        try:
            sock = socket.create_connection((host, port + 1), timeout=1.0)
            sock.sendall(_hello(cluster, identity))
            line, rest = _readline(sock, deadline)
            if line == f"{MAGIC} wait".encode():  # process 0 counted us: wait for the others
                waited = True
                line, rest = _readline(sock, deadline, rest)
            else:
                silent = silent or not line
        except OSError:
            pass  # not listening yet, or gone: try again until the deadline
        if line == f"{MAGIC} go".encode():
            assert sock is not None
            return _Member(cluster, where, sock, rest)
        if sock is not None:
            sock.close()
        if line.startswith(f"{MAGIC} no ".encode()):
            raise DistributedError(f"{me}: {line[len(MAGIC) + 4 :].decode(errors='replace')}")
        if line.startswith(MAGIC.split("/")[0].encode()):
            raise DistributedError(
                f"{me}: process 0 at {where} speaks {line.split()[0].decode(errors='replace')}, "
                f"this process {MAGIC}; install the same momobs-jax on every host"
            )
        if line:
            note = f"; something else answers there ({line[:40]!r})"
        elif silent and not waited:
            note = "; something there accepts connections but does not answer (another program?)"
        if time.monotonic() > deadline:
            if waited:
                raise DistributedError(
                    f"{me}: process 0 at {where} did not start the study within {timeout:g} s "
                    "(it waits for the other processes; its own error names them)"
                )
            raise DistributedError(
                f"{me}: could not reach the coordinator at {where} within {timeout:g} s{note}; "
                "start process 0 first (same --coordinator), check the address and that the "
                "port is open"
            )
        time.sleep(0.2)


def _readline(sock: socket.socket, deadline: float, buf: bytes = b"") -> tuple[bytes, bytes]:
    """One line (without its newline) from ``sock`` before ``deadline``, after ``buf`` (what
    came already): what came if the other end closed, sent too much or the time ran out,
    and what came after the line."""
    while b"\n" not in buf and len(buf) <= _LINE_MAX:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        sock.settimeout(left)
        try:
            data = sock.recv(_LINE_MAX)
        except TimeoutError:
            break
        if not data:
            break
        buf += data
    line, _, rest = buf.partition(b"\n")
    return line, rest


#: this process's control line, once :func:`initialize` has met the others
_LINK: _Link | None = None
#: held by the first failure reported: a second one (a relayed one) waits for the exit
_ONCE = threading.Lock()
_ON_FAILURE: list[Callable[[str], object]] = [_report]


def abort(message: str, relayed: bool = False, source: int = -1, detail: str = "") -> NoReturn:
    """End this process: tell the other processes (unless ``relayed``: it came from
    them), report ``message`` (``initialize``'s ``on_failure``: one line) and exit with
    status 2 through ``os._exit``, not through JAX's shutdown barrier, which would wait for
    the processes that this failure stops (and may abort). Safe from any thread; only the
    first failure of a process is reported (``detail``, a traceback, before its line)."""
    _ONCE.acquire()  # never released: the process ends below
    message = (message.strip().splitlines() or ["failed"])[0]
    try:
        if detail:
            sys.stderr.write(detail)
        link = _LINK
        if link is not None:
            me = link.cluster.process_id
            line = message
            if not relayed:
                line = f"process {me} failed: {message.removeprefix(f'process {me}: ')}"
            link.send_failure(line, relayed, source)
            if relayed:
                message = line
        _ON_FAILURE[0](message)
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(2)


def initialize(
    cluster: Cluster,
    timeout: float = 60.0,
    identity: str | None = None,
    on_failure: Callable[[str], object] | None = None,
) -> None:
    """``jax.distributed.initialize`` for ``cluster``, after :func:`rendezvous` (unless the
    cluster is auto-detected); CPU processes use gloo collectives. Call it before anything
    runs on a JAX device (``momobs study`` does).

    It returns, or raises :class:`DistributedError` before JAX was touched, or ends the
    process (:func:`abort`, after ``on_failure(line)``; default: the line on stderr) where
    JAX's start fails or does not finish within ``timeout`` seconds after the rendezvous.
    Afterwards a failure or the loss of another process ends this process the same way."""
    global _LINK
    import jax

    if jax.distributed.is_initialized():
        return
    if on_failure is not None:
        _ON_FAILURE[0] = on_failure
    me = f"process {cluster.process_id}"
    if cluster.coordinator is not None:
        link = rendezvous(cluster, timeout, identity)
        _LINK = link
        link.watch()
        where = f"port {_address(cluster.coordinator)[1]}"
    else:
        where = "the cluster's coordinator"
    watchdog = threading.Timer(
        timeout,
        abort,
        [
            f"{me}: JAX's distributed start did not finish within {timeout:g} s after the "
            f"rendezvous; check that {where} is open between the hosts"
        ],  # fmt: skip
    )
    watchdog.daemon = True
    watchdog.start()
    try:
        # CPU devices talk through gloo (GPUs through NCCL, unaffected); asking which backend
        # runs would start it, which jax.distributed must precede
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        # JAX's own deadline (a C++ abort) later than ours: the watchdog speaks first
        late = int(timeout) + 60
        if cluster.coordinator is None:
            jax.distributed.initialize(initialization_timeout=late)
        else:
            jax.distributed.initialize(
                coordinator_address=cluster.coordinator,
                num_processes=cluster.num_processes,
                process_id=cluster.process_id,
                initialization_timeout=late,
            )
        # the first collective sets up the communicators and gives up after 30 s; done here,
        # while every process is present, the final gather may wait for slower peers
        from jax.experimental import multihost_utils

        multihost_utils.process_allgather(np.zeros(1, np.float32))
    except Exception as err:  # noqa: BLE001 - JAX half started: no way back but out
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        abort(f"{me}: JAX's distributed start failed ({first}); {where} open between the hosts?")
    finally:
        watchdog.cancel()


def finish() -> None:
    """The study is done on this process: process 0 tells the others (its results are
    written); the others wait for that (a failure of process 0 ends them). A no-op without
    the rendezvous."""
    if _LINK is not None:
        _LINK.finish()


def agree(value: str, what: str = "study hash") -> None:
    """Every process has the same ``value`` (the study's hash once its config is checked:
    robot and gain files, the simulator ``"auto"`` resolved to), or every process raises
    :class:`DistributedError` naming who has which. A collective: every process calls it."""
    import jax

    if jax.process_count() == 1:
        return
    from jax.experimental import multihost_utils

    data = np.frombuffer(value.encode()[:64].ljust(64), np.uint8)
    with _collective():
        rows = np.asarray(multihost_utils.process_allgather(data))
    values = [bytes(row).decode(errors="replace").strip() for row in rows]
    if len(set(values)) > 1:
        who: dict[str, list[int]] = {}
        for i, v in enumerate(values):
            who.setdefault(v, []).append(i)
        seen = ", ".join(f"{v} on processes {ids}" for v, ids in who.items())
        raise DistributedError(
            f"process {jax.process_index()}: the processes run different studies ({what}: "
            f"{seen}): give every host the same config, robot and gain files, and set [study] "
            "simulator where 'auto' resolves differently"
        )


@contextlib.contextmanager
def _collective():
    """A collective fails (gloo: a connection reset) when another process vanished: the
    control line notices it within moments and names the process; wait for that, and
    raise it instead of JAX's error."""
    try:
        yield
    except Exception:
        lost = None if _LINK is None else _LINK.lost_within(_GRACE)
        if lost is not None:
            raise DistributedError(lost) from None
        raise


def owner(chunk: int, num_processes: int) -> int:
    """The process that computes chunk ``chunk``: fixed, so a restart resumes its own."""
    return chunk % num_processes


def gather(parts: Mapping[int, np.ndarray], n_chunks: int, shape, dtype) -> list[np.ndarray]:
    """Every chunk on every process: each process gives the chunks it owns, the others are
    filled in through ``process_allgather`` (bit for bit: no conversion). ``shape(c)`` is
    chunk ``c``'s shape, ``dtype`` the values' dtype (the same on every process).

    Raises :class:`DistributedError` instead where another process was found gone while
    this one computed (the gather would wait for it)."""
    import jax
    from jax.experimental import multihost_utils

    link = _LINK
    if link is not None:
        link.enter_gather()
    me, count = jax.process_index(), jax.process_count()
    full = []
    for c in range(n_chunks):
        mine = owner(c, count) == me
        value = np.asarray(parts[c] if mine else np.zeros(shape(c), dtype), dtype)
        with _collective():
            stacked = np.asarray(multihost_utils.process_allgather(value))
        full.append(stacked[owner(c, count)])
    if link is not None:
        link.leave_gather()
    return full


def barrier(name: str) -> None:
    """Wait for every process (a no-op for one)."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
