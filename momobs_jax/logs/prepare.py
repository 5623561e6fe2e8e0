"""A robot log prepared for an observer, in one pipeline: read (CSV or rosbag2), joints matched
to the robot's by name, units checked against its ranges, time stamps reported and resampled,
velocities derived where the log has none, the quiet (contact-free) mask, friction, offsets
and a payload identified on it, or friction loaded (docs/logs.md). ``momobs replay`` and
``momobs tune``'s ``[log]`` table both read their log through :func:`prepare_log`.

Every error is a :class:`~momobs_jax.logs.LogError` whose ``argument`` says which input it
is about (``"path"``: the file and what it holds, ``"quiet"``, ``"friction"``,
``"identify"``, ``"payload_body"``) and whose
fixes are :func:`prepare_log`'s own keywords (``nan``, ``gaps``, ``topic``, ``quiet``,
``settle``, ...), for the front end to spell as its flags or keys (:meth:`LogError.spelled`).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from momobs_jax.logs.csv import read_csv
from momobs_jax.logs.differentiate import with_velocities
from momobs_jax.logs.friction import FrictionFit, FrictionModel, identify_friction, load_friction
from momobs_jax.logs.joint_log import (
    Fix,
    JointLog,
    LogError,
    LogWarning,
    check_units,
    match_joints,
    name_joints,
)
from momobs_jax.logs.offsets import OffsetFit, identify_offsets
from momobs_jax.logs.payload import Payload, PayloadFit, identify_payload
from momobs_jax.logs.quiet import default_quiet, time_mask
from momobs_jax.logs.rosbag import read_rosbag
from momobs_jax.logs.timing import TimingReport, resample

#: what ``identify=`` may hold (any subset); "friction" fits the offsets with it
IDENTIFY = ("friction", "payload", "offsets")

#: the keywords of the steps that :func:`prepare_log` takes under another name
_OURS = {"mask": "quiet"}  # identify_friction's mask is the quiet stretch


def read_log(
    path, *, topic=None, mapping=None, preset=None, joints=None, nan="refuse", stamp="header"
):
    """Read a log by its kind: a rosbag2 (a folder with ``metadata.yaml``, a ``.db3`` or an
    ``.mcap``; ``topic``, ``stamp`` as :func:`read_rosbag`) or a CSV (anything else, with
    ``mapping`` / ``preset`` / ``joints`` as :func:`read_csv`: ``joints`` names columns that
    carry no names, and a bag's columns always carry theirs)."""
    p = Path(path)
    if (p.is_dir() and (p / "metadata.yaml").is_file()) or p.suffix in (".db3", ".mcap"):
        if mapping is not None or preset is not None:
            raise ValueError(f"{p} is a rosbag2: mapping/preset apply to CSV logs only")
        log = read_rosbag(p, topic, stamp=stamp, nan=nan)
        if joints is not None and tuple(map(str, joints)) != log.joints:
            raise ValueError(
                f"{log.source}: joints={list(joints)} conflicts with the bag's own joint names "
                f"{list(log.joints)} (JointState.name); leave joints= out: the robot's joints "
                "are matched to them by name"
            )
        return log
    if p.is_dir():
        raise ValueError(
            f"{p} is a folder without metadata.yaml; expected a CSV file, or a rosbag2 (a "
            "folder with metadata.yaml, a .db3 or a .mcap file)"
        )
    if topic is not None:
        raise ValueError(f"{p} is not a rosbag2 (.db3, .mcap or a bag folder): topic= is for bags")
    return read_csv(p, mapping, preset=preset, joints=joints, nan=nan)


class PreparedLog(NamedTuple):
    """:func:`prepare_log`'s result.

    Attributes:
      robot: the robot the log was prepared for.
      log: the log on a uniform grid, joints in the robot's order, with velocities; not
        friction-compensated (:func:`momobs_jax.logs.compensate` with ``friction``).
      dt: the grid's period (s).
      report: the :class:`~momobs_jax.logs.TimingReport` of the original stamps.
      velocities: ``"logged"``, or ``"derived (METHOD)"``.
      ranges: the quiet ranges (s from the log's start), given or :func:`default_quiet`'s.
      quiet: ``(T,)`` True on quiet samples (not those bridged across a gap).
      friction: the friction and offsets model (identified, loaded), or None.
      fit: the friction identification (``"friction"`` identified), or None.
      notes: the messages of the warnings raised on the way (every
        :class:`~momobs_jax.logs.LogWarning`, each time).
      payload: the identified :class:`~momobs_jax.logs.Payload`, or None.
      payload_fit: its :class:`~momobs_jax.logs.PayloadFit` (with the friction and offsets
        fit beside it), or None.
      offsets_fit: the offsets-only :class:`~momobs_jax.logs.OffsetFit` (``"offsets"``
        without ``"friction"`` or ``"payload"``), or None.
    """

    robot: Any
    log: JointLog
    dt: float
    report: TimingReport
    velocities: str
    ranges: list[tuple[float, float]]
    quiet: np.ndarray
    friction: FrictionModel | None
    fit: FrictionFit | None
    notes: list[str]
    payload: Payload | None = None
    payload_fit: PayloadFit | None = None
    offsets_fit: OffsetFit | None = None

    @property
    def t(self) -> np.ndarray:
        """``(T,)`` seconds from the log's start."""
        return self.log.t - self.log.t[0]


@contextlib.contextmanager
def _about(argument: str) -> Iterator[None]:
    """Errors raised inside as a :class:`LogError` about ``argument`` (fixes renamed to
    :func:`prepare_log`'s keywords)."""
    try:
        yield
    except (ValueError, OSError) as err:
        parts = err.parts if isinstance(err, LogError) else (str(err),)
        ours = tuple(
            Fix(_OURS.get(p.name, p.name), p.value) if isinstance(p, Fix) else p for p in parts
        )
        raise LogError(*ours, argument=argument) from None


def prepare_log(
    path,
    robot,
    *,
    mapping=None,
    preset: str | None = None,
    topic: str | None = None,
    nan: str = "refuse",
    stamp: str = "header",
    dt: float | None = None,
    gaps: str = "refuse",
    velocity: str = "savgol",
    quiet=None,
    friction=None,
    v_c: float | str = 1e-2,
    settle: float = 0.2,
    identify=(),
    payload_body: str | None = None,
    payload_inertia: bool = True,
) -> PreparedLog:
    """Read a log and prepare it for ``robot``'s observer (module doc), before any compute.

    Args:
      path: a CSV file, or a rosbag2 (a folder with ``metadata.yaml``, a ``.db3`` or an
        ``.mcap``): :func:`~momobs_jax.logs.read_log` with ``mapping``, ``preset``,
        ``topic``, ``nan``, ``stamp``.
      robot: a :class:`momobs_jax.Robot`; a mapping's (or a bag's) joint names are matched to
        its joints by name, columns that carry none (a preset's) are its joints in order.
      dt, gaps: :func:`~momobs_jax.logs.resample`'s.
      velocity: the differentiator where the log has no velocities
        (:func:`~momobs_jax.logs.with_velocities`).
      quiet: contact-free ``[(start, end), ...]`` in s from the log's start, each within the
        log; default :func:`default_quiet`.
      friction: ``"identify"`` (on the quiet stretch, smoothed sign of width ``v_c`` rad/s,
        or ``v_c="identify"``: the width and the model per joint from the data, as
        :func:`identify_friction`), a ``friction.json`` path, or None.
      settle: the observer's settling time (s): at least 10 quiet samples must follow it.
      identify: what to identify on the quiet stretch, any of :data:`IDENTIFY`: ``"friction"``
        (the same as ``friction="identify"``; its offsets with it), ``"offsets"`` (alone:
        :func:`~momobs_jax.logs.identify_offsets`, the friction of a ``friction.json``
        compensated), ``"payload"`` (on ``payload_body``, default the robot's end body: one
        least squares with those of the others asked for,
        :func:`~momobs_jax.logs.identify_payload`; its inertia too unless
        ``payload_inertia=False``: a point mass).

    Returns:
      a :class:`PreparedLog`.

    Raises:
      LogError: one line naming the file or the range, ``argument`` set (module doc).
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", LogWarning)
        with _about("path"):
            log = read_log(path, topic=topic, mapping=mapping, preset=preset, nan=nan,
                           stamp=stamp)  # fmt: skip
            log = match_joints(name_joints(log, robot.joint_names), robot.joint_names)
            check_units(log, robot)
            res = resample(log, dt, gaps=gaps)
            velocities = "logged" if res.log.qd is not None else f"derived ({velocity})"
            log = with_velocities(res.log, velocity)
        t = log.t - log.t[0]
        end = float(t[-1])
        ranges = list(quiet) if quiet is not None else default_quiet(end)
        for i, (a, b) in enumerate(ranges):
            if b > end + 0.5 * res.dt:
                raise LogError(
                    Fix("quiet"),
                    f"[{i}] = [{a:g}, {b:g}] s lies outside the log (0 to {end:g} s from its "
                    "start); give ranges within it",
                    argument="quiet",
                )
        with _about("quiet"):
            mask = time_mask(t, ranges) & ~res.filled
        settled = int((mask & (t >= settle)).sum())
        if settled < 10:
            raise LogError(
                Fix("quiet"),
                f" {ranges} holds {settled} samples after the observer's settling time "
                f"({settle:g} s, ",
                Fix("settle"),
                "); give longer contact-free ranges",
                argument="quiet",
            )
        items = _identify_items(identify, friction)
        if payload_body is not None:
            try:
                robot.body_id(payload_body)
            except ValueError as err:
                raise LogError(Fix("payload_body"), f" {payload_body!r}: {err}",
                               argument="payload_body") from None  # fmt: skip
        fit, model = None, None
        payload = payload_fit = offsets_fit = None
        with _about("friction"):
            if friction is not None and friction != "identify":
                model = load_friction(friction, robot.nv)
        # friction="identify"'s errors are about "friction", as they were before identify=
        with _about("friction" if friction == "identify" else "identify"):
            if "payload" in items:
                payload_fit = identify_payload(
                    log, robot, mask=mask, body=payload_body, inertia=payload_inertia,
                    friction=True if "friction" in items else (model or False),
                    offsets="offsets" in items or "friction" in items, v_c=v_c,
                )  # fmt: skip
                payload = payload_fit.payload
                if payload_fit.friction is not None:
                    model = payload_fit.friction.model
                    fit = payload_fit.friction if "friction" in items else None
            elif "friction" in items:
                fit = identify_friction(log, robot, mask=mask, v_c=v_c)
                model = fit.model
            elif "offsets" in items:
                offsets_fit = identify_offsets(log, robot, mask=mask, friction=model)
                model = offsets_fit.model
    notes = [str(w.message) for w in caught]
    return PreparedLog(robot, log, res.dt, res.report, velocities, ranges, mask, model, fit,
                       notes, payload, payload_fit, offsets_fit)  # fmt: skip


def _identify_items(identify, friction) -> tuple[str, ...]:
    """``identify`` checked (a collection of :data:`IDENTIFY`'s names), with ``"friction"``
    added for ``friction="identify"``."""
    if isinstance(identify, str):
        identify = [identify]
    items = [str(x) for x in identify]
    bad = [x for x in items if x not in IDENTIFY]
    if bad:
        raise LogError(
            Fix("identify"),
            f" {items}: unknown item(s) {bad}; choose any of {', '.join(IDENTIFY)}",
            argument="identify",
        )
    if friction == "identify" and "friction" not in items:
        items.append("friction")
    if friction not in (None, "identify") and "friction" in items:
        raise LogError(
            Fix("identify"),
            " friction beside a friction file: identify the friction or load it, not both",
            argument="identify",
        )
    return tuple(x for x in IDENTIFY if x in items)
