"""rosbag2 logs (``.db3`` / sqlite3 and ``.mcap``) of ``sensor_msgs/msg/JointState``.

Read and written with ``rosbags`` (pure Python, no ROS install; ``pip install
momobs-jax[logs]``). A bag may be a rosbag2 folder (with ``metadata.yaml``) or a single
``.db3`` / ``.mcap`` file. One topic is read; without ``topic=`` a bag with exactly one
``JointState`` topic uses it, otherwise the error lists the topics. Joint names come from
each message's ``name`` field (they must not change within the topic); ``position``,
``velocity`` (may be empty: no velocities) and ``effort`` (required: the observer needs the
joint torques) are read in that order. Time stamps are the messages' ``header.stamp``
(``stamp="header"``, the sensor's clock) or the bag's receive times (``stamp="receive"``).

A bag that cannot be read (an empty or truncated storage file, one that ``metadata.yaml``
lists but the folder lacks, a ``metadata.yaml`` that is not rosbag2's) is a ``ValueError``
of one line naming the file at fault; rosbags' own exceptions never reach the user.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path, PurePath

import numpy as np

from momobs_jax.logs.joint_log import Fix, JointLog, LogError, make_log

JOINT_STATE = "sensor_msgs/msg/JointState"


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError(
            "reading rosbag2 logs needs the 'rosbags' package: pip install momobs-jax[logs]"
        ) from None
    return AnyReader, Writer, StoragePlugin, Stores, get_typestore


_EXPECTED = "a rosbag2 folder (with metadata.yaml), or its .db3 or .mcap file"


def _storage_files(path: Path) -> list[Path]:
    """The storage files of the bag ``path`` (a file: itself; a folder: those its
    ``metadata.yaml`` lists, which must be there); ``ValueError`` naming the file at fault."""
    if not path.exists():
        raise FileNotFoundError(f"no rosbag2 at '{path}'; expected {_EXPECTED}")
    if path.is_file():
        return [path]
    meta = path / "metadata.yaml"
    if not meta.is_file():
        raise ValueError(f"{path} is a folder without metadata.yaml; expected {_EXPECTED}")
    from ruamel.yaml import YAML  # rosbags' own YAML reader (a dependency of rosbags)
    from ruamel.yaml.error import YAMLError

    try:
        info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
        files = [path / PurePath(str(x)).name for x in info["relative_file_paths"]]
    except (YAMLError, UnicodeDecodeError, KeyError, TypeError) as err:
        detail = " ".join(str(err).split())[:160] or type(err).__name__
        raise ValueError(
            f"{meta}: not a rosbag2 metadata file ({type(err).__name__}: {detail}); expected "
            "the metadata.yaml that ros2 bag record writes (rosbag2_bagfile_information "
            "with relative_file_paths)"
        ) from None
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise ValueError(
            f"{missing[0]}: no such file, but {meta} lists it"
            + (f" ({len(missing)} storage files missing)" if len(missing) > 1 else "")
            + "; copy the whole bag folder"
        )
    return files


def _unreadable(path: Path, files: list[Path], err: Exception) -> ValueError:
    """A one-line error for a bag rosbags cannot read, naming the storage file (the bag's
    one file, or the folder where it has several)."""
    file = files[0] if len(files) == 1 else path
    size = file.stat().st_size if file.is_file() else None
    state = "empty (0 bytes)" if size == 0 else "truncated or corrupt"
    detail = " ".join(str(err).split())[:200] or type(err).__name__
    return ValueError(
        f"{file}: not a readable rosbag2 storage file, {state} ({detail}); copy or record "
        "the bag again"
    )


@contextlib.contextmanager
def _open_bag(path: Path) -> Iterator:
    """An open ``AnyReader`` on the bag; rosbags' errors (and those of its storage
    libraries: sqlite, mcap, zstd) turned into :func:`_unreadable`'s one line. Everything
    rosbags raises on a bad file is caught: its exception types vary with the storage."""
    AnyReader, _, _, Stores, get_typestore = _rosbags()
    files = _storage_files(path)
    reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
    try:
        reader.open()
    except Exception as err:
        raise _unreadable(path, files, err) from None
    try:
        yield reader, files
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def bag_topics(path) -> dict[str, str]:
    """``{topic: message type}`` of a rosbag2 folder or ``.db3`` / ``.mcap`` file."""
    with _open_bag(Path(path)) as (reader, _):
        return {c.topic: c.msgtype for c in reader.connections}


def read_rosbag(
    path,
    topic: str | None = None,
    *,
    stamp: str = "header",
    nan: str = "refuse",
) -> JointLog:
    """Read one ``JointState`` topic of a rosbag2 into a :class:`JointLog`.

    Args:
      path: a rosbag2 folder, or its ``.db3`` / ``.mcap`` file.
      topic: the topic (default: the bag's only ``JointState`` topic).
      stamp: ``"header"`` (messages' ``header.stamp``) or ``"receive"`` (bag time).
      nan: ``"refuse"`` or ``"skip"`` rows with NaN (see :func:`momobs_jax.logs.make_log`).

    Raises:
      FileNotFoundError: no such path. ValueError: a bag that cannot be read (the file at
        fault named: empty, truncated, missing from its folder, a bad metadata.yaml), no
        such topic or not a JointState (the bag's topics listed), joint names that change,
        messages with missing efforts or a wrong number of values.
    """
    if stamp not in ("header", "receive"):
        raise ValueError(f"stamp must be 'header' or 'receive', got {stamp!r}")
    path = Path(path)
    with _open_bag(path) as (reader, files):
        topics = {c.topic: c.msgtype for c in reader.connections}
        states = sorted(t for t, m in topics.items() if m == JOINT_STATE)
        listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
        if topic is None:
            if len(states) != 1:
                raise LogError(
                    f"{path}: {len(states)} {JOINT_STATE} topics; choose one with ",
                    Fix("topic"),
                    f"; the bag's topics: {listing}",
                )
            topic = states[0]
        if topic not in topics:
            raise ValueError(f"{path}: no topic {topic!r}; the bag's topics: {listing}")
        if topics[topic] != JOINT_STATE:
            raise ValueError(
                f"{path}: topic {topic!r} is {topics[topic]}, not {JOINT_STATE}; the bag's "
                f"topics: {listing}"
            )
        conns = [c for c in reader.connections if c.topic == topic]
        t, pos, vel, eff = [], [], [], []
        names: list[str] | None = None
        for k, (t_bag, msg) in enumerate(_messages(reader, conns, path, files)):
            these = [str(x) for x in msg.name]
            if names is None:
                names = these
            elif these != names:
                raise ValueError(
                    f"{path}: {topic} message {k} names joints {these}, the first named "
                    f"{names}; split the topic by joint set first"
                )
            n = len(names)
            if len(msg.position) != n or len(msg.effort) != n:
                raise ValueError(
                    f"{path}: {topic} message {k} has {len(msg.position)} positions and "
                    f"{len(msg.effort)} efforts for {n} joints; the observer needs both "
                    "(effort = joint torque)"
                )
            if len(msg.velocity) not in (0, n):
                raise ValueError(
                    f"{path}: {topic} message {k} has {len(msg.velocity)} velocities for {n} joints"
                )
            s = msg.header.stamp
            t.append(s.sec + 1e-9 * s.nanosec if stamp == "header" else 1e-9 * t_bag)
            pos.append(np.asarray(msg.position, np.float64))
            eff.append(np.asarray(msg.effort, np.float64))
            vel.append(np.asarray(msg.velocity, np.float64))
    if names is None:
        raise ValueError(f"{path}: topic {topic!r} has no messages")
    counts = {len(v) for v in vel}
    if len(counts) != 1:
        raise ValueError(f"{path}: {topic} has velocities in some messages and not in others")
    qd = np.stack(vel) if counts == {len(names)} else None
    return make_log(
        np.asarray(t), np.stack(pos), qd, np.stack(eff), None, names, f"{path}:{topic}", nan=nan
    )


def _messages(reader, conns, path: Path, files: list[Path]) -> Iterator:
    """``(receive time, message)`` of the connections, rosbags' errors on a truncated or
    corrupt file (raised while reading, after the bag opened) as :func:`_unreadable`'s."""
    it = reader.messages(connections=conns)
    while True:
        try:
            conn, t_bag, raw = next(it)
            msg = reader.deserialize(raw, conn.msgtype)
        except StopIteration:
            return
        except Exception as err:
            raise _unreadable(path, files, err) from None
        yield t_bag, msg


def write_rosbag(
    log: JointLog,
    path,
    *,
    topic: str = "/joint_states",
    storage: str = "sqlite3",
    extra_topics: dict[str, JointLog] | None = None,
    receive_delay: float = 0.0,
) -> Path:
    """Write ``log`` as ``JointState`` messages into a new rosbag2 folder ``path``
    (``storage="sqlite3"`` gives a ``.db3``, ``"mcap"`` a ``.mcap``). Stamps: ``log.t`` as
    ``header.stamp``, and ``log.t + receive_delay`` as the bag's receive time (transport
    latency). ``extra_topics`` adds more topics (for tests of topic selection). Returns the
    folder."""
    _, Writer, StoragePlugin, Stores, get_typestore = _rosbags()
    plugins = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
    if storage not in plugins:
        raise ValueError(f"storage must be one of {sorted(plugins)}, got {storage!r}")
    store = get_typestore(Stores.ROS2_HUMBLE)
    JointState = store.types[JOINT_STATE]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    path = Path(path)
    logs = {topic: log, **(extra_topics or {})}
    with Writer(path, version=9, storage_plugin=plugins[storage]) as writer:
        conns = {name: writer.add_connection(name, JOINT_STATE, typestore=store) for name in logs}
        events = sorted(
            (float(lg.t[k]), name, k) for name, lg in logs.items() for k in range(lg.samples)
        )
        for t, name, k in events:
            lg = logs[name]
            ns = int(round(t * 1e9))
            msg = JointState(
                header=Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=""),
                name=list(lg.joints),
                position=np.ascontiguousarray(lg.q[k], np.float64),
                velocity=np.zeros(0)
                if lg.qd is None
                else np.ascontiguousarray(lg.qd[k], np.float64),
                effort=np.ascontiguousarray(lg.tau[k], np.float64),
            )
            received = ns + int(round(receive_delay * 1e9))
            writer.write(conns[name], received, store.serialize_cdr(msg, JOINT_STATE))
    return path
