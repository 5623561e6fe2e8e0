"""``momobs replay LOG --robot R --gains gains.json``: the observers on a real robot's log.

A subcommand of ``momobs``. It prepares the log (:func:`momobs_jax.logs.prepare_log`: CSV
with a mapping or preset, or a rosbag2; its joints matched to the robot's, its time stamps
reported and resampled, velocities derived if the log has none, friction, offsets and a
payload identified on the contact-free stretch (``--identify``), or friction loaded),
compensates them, runs the observer,
calibrates per-joint thresholds on the contact-free stretch, lists the detections, compares
with the log's own external-torque estimate, and writes ``report.md``, ``report.json`` and
plots into ``--out`` (docs/logs.md, "Replay").
"""

from __future__ import annotations

import argparse
import contextlib
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from momobs_jax import _atomic
from momobs_jax._atomic import FileSet


def register(subparsers) -> None:
    from momobs_jax.observers.registry import observers

    p = subparsers.add_parser(
        "replay",
        help="run an observer on a robot log (CSV, rosbag2): estimates, detections, report",
        description="Run an observer on a real robot's log and write a report (docs/logs.md).",
    )
    p.add_argument("log", type=Path, help="a CSV file, or a rosbag2 (folder, .db3 or .mcap)")
    p.add_argument("--robot", required=True, help="'arm7' or a path to an MJCF/URDF file")
    p.add_argument("--gains", type=Path, required=True, help="a gains.json of momobs tune")
    p.add_argument("--observer", choices=observers(), default=None,
                   help="which gains of the file (default: its own observer)")  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("replay"), help="output folder (./replay)")
    p.add_argument("--friction", default=None,
                   help="a friction.json, or 'identify' (= --identify friction)")  # fmt: skip
    p.add_argument("--identify", type=parse_identify, default=(),
                   help="what to identify on the contact-free stretch, any of "
                   "'friction,payload,offsets' (friction fits the offsets too)")  # fmt: skip
    p.add_argument("--payload-body", dest="payload_body", default=None,
                   help="the payload's body (default: the robot's end body)")  # fmt: skip
    p.add_argument("--payload-point-mass", dest="payload_inertia", action="store_false",
                   help="the payload as a point mass (default: its inertia too)")  # fmt: skip
    p.add_argument("--preset", choices=["franka", "kuka_fri"], default=None, help="CSV layout")
    p.add_argument("--mapping", type=Path, default=None, help="CSV column mapping (TOML)")
    p.add_argument("--topic", default=None, help="the rosbag2's JointState topic")
    p.add_argument("--stamp", choices=["header", "receive"], default="header",
                   help="rosbag2 time stamps: messages' header.stamp or receive time")  # fmt: skip
    p.add_argument("--nan", choices=["refuse", "skip"], default="refuse", help="rows with NaN")
    p.add_argument("--gaps", choices=["refuse", "longest", "interpolate"], default="refuse",
                   help="gaps in the time stamps")  # fmt: skip
    p.add_argument("--dt", type=float, default=None, help="resample period (default: the log's)")
    p.add_argument("--velocity", choices=["savgol", "central", "first_order"], default="savgol",
                   help="differentiator when the log has no velocities")  # fmt: skip
    p.add_argument("--quiet", default=None,
                   help="contact-free time ranges (s from the log's start), e.g. '0:2,5:6'; "
                   "default: the first 20 %% of the log, at most 2 s")  # fmt: skip
    p.add_argument("--margin", type=float, default=1.5,
                   help="thresholds: margin x the largest quiet |estimate|")  # fmt: skip
    p.add_argument("--rate", type=float, default=None,
                   help="instead: thresholds for this false-alarm rate per sample")  # fmt: skip
    p.add_argument("--localize", action="store_true",
                   help="each contact's link, point and force (momobs_jax.localize over the "
                   "contact's samples; contact.png)")  # fmt: skip
    p.add_argument("--localize-spacing", type=float, default=0.01,
                   help="--localize: candidates' spacing on the links' surfaces, m")  # fmt: skip
    p.add_argument("--thresholds", choices=["constant", "state"], default="constant",
                   help="'state': thresholds that grow with |qd|, |a|, |tau|, calibrated by "
                   "split conformal on the quiet stretch for --rate (docs/detection.md); "
                   "calibration.json is written for momobs export --calibration")  # fmt: skip
    p.add_argument("--settle", type=float, default=0.2, help="observer settling time (s)")
    p.add_argument("--merge", type=float, default=0.05,
                   help="detections less than this apart (s) count as one")  # fmt: skip
    p.add_argument("--v-c", dest="v_c", type=parse_v_c, default="identify",
                   help="width of the Coulomb friction's smoothed sign (rad/s) when friction is "
                   "identified, or 'identify' (default: per joint, from the data)")  # fmt: skip
    p.set_defaults(handler=run)


def parse_identify(text: str) -> tuple[str, ...]:
    """``--identify``'s ``'friction,payload'`` as a tuple of
    :data:`momobs_jax.logs.prepare.IDENTIFY`'s names."""
    from momobs_jax.logs.prepare import IDENTIFY

    items = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [x for x in items if x not in IDENTIFY]
    if bad or not items:
        raise argparse.ArgumentTypeError(
            f"{text!r}: unknown item(s) {bad}; give any of {','.join(IDENTIFY)}, comma-separated"
        )
    return items


def parse_v_c(text: str) -> float | str:
    """``--v-c``: a width in rad/s > 0, or ``identify``."""
    if text == "identify":
        return text
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r}: give a width in rad/s > 0, or 'identify'")
    return v


def parse_ranges(text: str | None) -> list[tuple[float, float]] | None:
    """``--quiet``'s ``'0:2,5:6'`` as ``[(0, 2), (5, 6)]``; None (not given) leaves the
    default to :func:`momobs_jax.logs.default_quiet`."""
    if text is None:
        return None
    out = []
    for part in text.split(","):
        bits = part.split(":")
        try:
            a, b = (float(x) for x in bits)
        except ValueError:
            raise ValueError(
                f"--quiet: {part!r} is not START:END in seconds (e.g. '0:2,5:6')"
            ) from None
        if not 0 <= a < b:
            raise ValueError(f"--quiet: range {part!r} needs 0 <= START < END")
        out.append((a, b))
    return out


def _load_gains(path: Path, n: int, observer: str | None):
    """The gains of a tuner's ``gains.json`` (checked by :func:`momobs_jax.load_gains`), the
    observer's name and the discretisation they were tuned for."""
    from momobs_jax.gains_file import load_gains

    gains, meta = load_gains(path, n, observer=observer)
    return gains, meta["observer"], meta.get("discretization", "explicit")


def _events(above: np.ndarray, t: np.ndarray, est: np.ndarray, joints, merge: float) -> list:
    """Per joint, the stretches above threshold, those less than ``merge`` s apart joined
    (a chattering estimate crosses its threshold many times during one contact)."""
    out = []
    for j, name in enumerate(joints):
        a = np.concatenate([[False], above[:, j], [False]])
        d = np.diff(a.astype(int))
        starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
        if starts.size == 0:
            continue
        keep = np.concatenate([[True], t[starts[1:]] - t[ends[:-1]] >= merge])
        s_idx = starts[keep]
        e_idx = np.concatenate([ends[np.flatnonzero(keep)[1:] - 1], ends[-1:]])
        for s, e in zip(s_idx, e_idx, strict=True):
            k = s + int(np.argmax(np.abs(est[s : e + 1, j])))
            out.append({"joint": name, "start_s": float(t[s]), "end_s": float(t[e]),
                        "peak_Nm": float(est[k, j])})  # fmt: skip
    return sorted(out, key=lambda x: x["start_s"])


def _contacts(events: list, merge: float) -> list:
    """Joint events that overlap (or lie within ``merge`` s) as one contact: its start, end,
    the first joint to detect it (isolation) and every joint involved."""
    out: list = []
    for e in events:  # sorted by start
        if out and e["start_s"] <= out[-1]["end_s"] + merge:
            c = out[-1]
            c["end_s"] = max(c["end_s"], e["end_s"])
            if e["joint"] not in c["joints"]:
                c["joints"].append(e["joint"])
            continue
        out.append({"start_s": e["start_s"], "end_s": e["end_s"], "first_joint": e["joint"],
                    "joints": [e["joint"]]})  # fmt: skip
    return out


#: how replay spells the fixes a log's errors name (:class:`momobs_jax.logs.LogError`)
_FLAGS = {"nan": "--nan", "gaps": "--gaps", "topic": "--topic", "stamp": "--stamp",
          "quiet": "--quiet", "settle": "--settle", "identify": "--identify",
          "payload_body": "--payload-body"}  # fmt: skip


def _flag(fix) -> str:
    flag = _FLAGS.get(fix.name)
    if flag is None:
        return fix.python()
    return flag if fix.value is None else f"{flag} {fix.value}"


def _correlation(a: np.ndarray, b: np.ndarray) -> float | None:
    """Pearson's correlation of two signals; None where it is undefined (a constant one)."""
    if not (np.std(a) > 0 and np.std(b) > 0):
        return None
    c = float(np.corrcoef(a, b)[0, 1])
    return c if np.isfinite(c) else None


class ReplayEstimates(NamedTuple):
    """What :func:`replay_estimates` computes: the prepared log and the observer's estimate."""

    robot: Any
    prepared: Any  # momobs_jax.logs.PreparedLog
    log: Any  # the log the observer ran on (friction compensated where asked)
    observer: str
    form: str  # "explicit" or "implicit"
    gains: Any
    tau_ext: np.ndarray  # (T, n) float64, at the prepared log's samples (prepared.t)
    tau: np.ndarray  # (T, n) the observer's torque input (the state thresholds' |tau|)


def replay_estimates(args) -> ReplayEstimates:
    """The first half of :func:`replay`: the log prepared (``prepare_log``) and the observer
    run on it, in the robot's float dtype; no file is written. ``momobs ros2``'s tests compare
    the live node with it."""
    from momobs_jax import logs
    from momobs_jax.observers.rollout import observe
    from momobs_jax.robots.load import load_robot

    robot = load_robot(args.robot)
    gains, observer, form = _load_gains(args.gains, robot.nv, args.observer)
    try:
        prepared = logs.prepare_log(
            args.log, robot, mapping=args.mapping, preset=args.preset, topic=args.topic,
            nan=args.nan, stamp=args.stamp, dt=args.dt, gaps=args.gaps, velocity=args.velocity,
            quiet=parse_ranges(args.quiet), friction=args.friction, v_c=args.v_c,
            settle=args.settle, identify=getattr(args, "identify", ()),
            payload_body=getattr(args, "payload_body", None),
            payload_inertia=getattr(args, "payload_inertia", True),
        )  # fmt: skip
    except logs.LogError as err:  # its fixes in replay's flags, not the library's keywords
        raise ValueError(err.spelled(_flag)) from None
    friction, payload = prepared.friction, prepared.payload
    log = prepared.log
    if friction is not None or payload is not None:
        log = logs.compensate(log, friction, payload=payload, robot=robot)
    inputs = logs.observer_inputs(log, robot)
    est = observe(gains, inputs, prepared.dt, discretization=form)
    tau_hat = np.asarray(est.tau_ext, np.float64)
    tau = np.asarray(inputs.tau, np.float64)
    return ReplayEstimates(robot, prepared, log, observer, form, gains, tau_hat, tau)


def replay(args) -> dict:
    """The replay of ``args`` (as parsed by :func:`register`'s parser); returns the report.

    Its outputs (``report.json``, ``report.md``, ``estimates.png`` and, with the friction
    identified, ``friction.png`` and ``friction.json``) are written as one set
    (:class:`momobs_jax._atomic.FileSet`): a run that fails leaves a previous run's files in
    ``--out`` as they were."""
    import jax.numpy as jnp

    from momobs_jax import logs, metrics

    t_start = time.perf_counter()
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; choose a folder")
    if not args.margin > 1:
        raise ValueError(f"--margin must be > 1, got {args.margin}")
    spacing = getattr(args, "localize_spacing", 0.01)
    if getattr(args, "localize", False) and not (0.001 <= spacing <= 0.1):
        raise ValueError(f"--localize-spacing must be between 0.001 and 0.1 m, got {spacing}")
    state = getattr(args, "thresholds", "constant") == "state"
    if state and args.rate is None:
        raise ValueError("--thresholds state needs --rate ALPHA (the false-alarm rate per sample)")
    if state and not 0 < args.rate < 1:
        raise ValueError(f"--rate must be a false-alarm rate in (0, 1), got {args.rate}")
    r = replay_estimates(args)
    robot, prepared, log, observer, form, gains = r[:6]
    tau_hat = r.tau_ext
    raw_log, dt, t, quiet = prepared.log, prepared.dt, prepared.t, prepared.quiet
    fit, friction = prepared.fit, prepared.friction
    notes = list(prepared.notes)
    calib = quiet & (t >= args.settle)  # at least 10 samples (prepare_log)
    calibration: dict[str, Any] | None = None
    h = None  # (T, n) state-dependent thresholds
    if state:
        h, thr, calibration, how = _state_thresholds(r, calib, args.rate)
    elif args.rate is not None:
        thr = logs.thresholds_for_rate(tau_hat, calib, args.rate)
        how = f"false-alarm rate {args.rate:g} per quiet sample"
    else:
        thr = np.asarray(
            metrics.calibrate_thresholds(jnp.asarray(tau_hat[None]), calib, args.margin)
        )
        how = f"{args.margin:g} x the largest |estimate| on the quiet stretch"
    if calibration is None:
        calibration = {"thresholds": thr.tolist(), "how": {"method": how}}
    judged = t >= args.settle
    above = (np.abs(tau_hat) > (thr if h is None else h)) & judged[:, None]
    events = _events(above & ~quiet[:, None], t, tau_hat, robot.joint_names, args.merge)
    contacts = _contacts(events, args.merge)
    located = None
    if getattr(args, "localize", False) and contacts:
        located = _localize(robot, log.q, tau_hat, t, contacts, spacing)
    comparison = None
    if log.tau_ext_ref is not None:
        ref = log.tau_ext_ref
        m = judged
        rmse = np.sqrt(np.mean((tau_hat[m] - ref[m]) ** 2, axis=0))
        corr = [_correlation(tau_hat[m, j], ref[m, j]) for j in range(robot.nv)]
        comparison = {"rmse_Nm": rmse.tolist(), "correlation": corr}
        flat = [name for name, c in zip(robot.joint_names, corr, strict=True) if c is None]
        if flat:
            notes.append(
                f"correlation with the log's own estimate undefined (null in report.json) for "
                f"joint(s) {flat}: the log's estimate or ours is constant there after settling"
            )
        defined = [c for c in corr if c is not None]
        if defined and np.median(defined) < -0.5:
            notes.append(
                "the log's own estimate is anti-correlated with ours (median correlation "
                f"{np.median(defined):.2f}): its sign convention is likely the opposite; set "
                "tau_ext_ref_sign = -1 in the CSV mapping"
            )
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        with FileSet(out) as files:
            fig = plot_replay(
                t, tau_hat, thr if h is None else h, quiet, robot.joint_names,
                ref=log.tau_ext_ref, events=events, title=f"{observer} on {Path(args.log).name}",
            )  # fmt: skip
            files.write_json("calibration.json", calibration)
            files.write("estimates.png", lambda f: fig.savefig(f, format="png", dpi=110))
            figures = ["estimates.png"]
            if located is not None:
                c_fig = plot_contacts(robot, contacts, located)
                files.write("contact.png", lambda f: c_fig.savefig(f, format="png", dpi=110))
                figures.append("contact.png")
            if fit is not None:
                f_fig = plot_friction(raw_log, fit)
                files.write("friction.png", lambda f: f_fig.savefig(f, format="png", dpi=110))
                figures.append("friction.png")
                files.write_json("friction.json", logs.friction_data(
                    fit.model, robot.joint_names,
                    {"stderr": fit.stderr.as_dict(), "log": str(args.log)},
                ))  # fmt: skip
            report = {
                "log": str(args.log),
                "source": log.source,
                "robot": robot.name,
                "observer": observer,
                "discretization": form,
                "gains": {k: np.asarray(v).tolist() for k, v in gains._asdict().items()},
                "timing": prepared.report.as_dict(),
                "resampled_dt_s": dt,
                "velocities": prepared.velocities,
                "quiet_ranges_s": prepared.ranges,
                "thresholds_Nm": thr.tolist(),
                "thresholds_from": how,
                "state_thresholds": calibration.get("state_thresholds"),
                "noise_std_Nm": np.std(tau_hat[calib], axis=0).tolist(),
                "contacts": contacts,
                "detections": events,
                "comparison_with_log_estimate": comparison,
                "friction": None if friction is None else friction.as_dict(),
                "friction_fit": None
                if fit is None
                else {
                    "stderr": fit.stderr.as_dict(),
                    "residual_std_Nm": fit.residual_std.tolist(),
                    "r2": fit.r2.tolist(),
                    "windows": fit.windows,
                },  # fmt: skip
                "payload": None
                if prepared.payload_fit is None
                else {
                    **prepared.payload_fit.payload.as_dict(),
                    "stderr": prepared.payload_fit.stderr.as_dict(),
                    "windows": prepared.payload_fit.windows,
                },
                "offsets_fit": None
                if prepared.offsets_fit is None
                else {
                    "offset_Nm": prepared.offsets_fit.offset.tolist(),
                    "stderr_Nm": prepared.offsets_fit.stderr.tolist(),
                    "windows": prepared.offsets_fit.windows,
                },
                "merge_s": args.merge,
                "notes": notes,
                "figures": figures,
                "wall_time_s": time.perf_counter() - t_start,
            }
            report, nulls = _atomic.with_nulls(report)
            if nulls:  # strict JSON has no NaN: say which values are missing, not crash
                report["notes"].append(
                    f"not finite, written as null: {', '.join(nulls[:8])}"
                    + (f" (+{len(nulls) - 8} more)" if len(nulls) > 8 else "")
                )
            files.write_json("report.json", report)
            files.write("report.md", _markdown(report, robot.joint_names, fit, prepared))
    except BaseException:
        if created:  # nothing of this run is left; a folder it made goes too
            with contextlib.suppress(OSError):
                out.rmdir()
        raise
    return report


#: at most this many samples of one contact are localised (evenly spread over it)
LOCALIZE_SAMPLES = 200


def _localize(robot, q, tau_hat, t, contacts: list, spacing: float) -> list:
    """Each contact's link, point and force (adds ``"localized"`` to each contact dict):
    ``momobs_jax.localize`` on up to :data:`LOCALIZE_SAMPLES` of its samples at once; the
    link most samples choose (weighted by ``|tau_hat|``), and the median point and force of
    the samples that chose it; the peak sample (largest ``|tau_hat|``) for the figure."""
    from momobs_jax.contact.candidates import contact_candidates
    from momobs_jax.contact.localize import localize

    picks, owner = [], []
    for i, c in enumerate(contacts):
        idx = np.nonzero((t >= c["start_s"]) & (t <= c["end_s"]))[0]
        idx = idx[np.linspace(0, idx.size - 1, min(idx.size, LOCALIZE_SAMPLES)).astype(int)]
        picks.append(idx)
        owner += [i] * idx.size
    idx = np.concatenate(picks)
    owner_a = np.asarray(owner)
    loc = localize(robot, q[idx], tau_hat[idx], candidates=contact_candidates(robot, spacing))
    weight = np.linalg.norm(tau_hat[idx], axis=1)
    out = []
    for i, c in enumerate(contacts):
        mine = owner_a == i
        links, inv = np.unique(loc.link[mine], return_inverse=True)
        votes = np.bincount(inv, weights=weight[mine])
        k = int(np.argmax(votes))
        on = np.nonzero(mine)[0][inv == k]
        peak = int(np.nonzero(mine)[0][np.argmax(weight[mine])])
        c["localized"] = {
            "link": str(links[k]),
            "agreement": float(votes[k] / votes.sum()),
            "point_m": np.median(loc.point[on], axis=0).tolist(),
            "force_N": np.median(loc.force[on], axis=0).tolist(),
            "residual_Nm": float(np.median(loc.residual[on])),
            "samples": int(mine.sum()),
            "peak_s": float(t[idx[peak]]),
            "peak_force_N": np.asarray(loc.force[peak]).tolist(),
            "peak_link": str(loc.link[peak]),
        }
        out.append({"q": np.asarray(q[idx[peak]], np.float64), "point": loc.point[peak],
                    "force": loc.force[peak]})  # fmt: skip
    return out


def plot_contacts(robot, contacts: list, located: list):
    """Per contact (at most 4): the arm at the contact's peak sample (its bodies' origins,
    parent to child), the estimated contact point and force there (1 cm per N); the figure."""
    import mujoco
    from matplotlib.figure import Figure

    m = robot.mj_model
    d = mujoco.MjData(m)
    shown = list(zip(contacts, located, strict=True))[:4]
    fig = Figure(figsize=(4.2 * len(shown), 4.2), layout="constrained")
    for i, (c, at) in enumerate(shown):
        ax = fig.add_subplot(1, len(shown), i + 1, projection="3d")
        d.qpos[: robot.nv] = at["q"]
        mujoco.mj_kinematics(m, d)
        for b in range(1, m.nbody):
            a, z = d.xpos[m.body_parentid[b]], d.xpos[b]
            ax.plot([a[0], z[0]], [a[1], z[1]], [a[2], z[2]], color="0.3", lw=2)
        ax.scatter(*d.xpos[1:].T, color="0.3", s=8)
        p, f = np.asarray(at["point"]), np.asarray(at["force"]) * 0.01
        ax.scatter(*p, color="tab:red", s=30, label="estimated point")
        ax.quiver(*(p - f), *f, color="tab:red", arrow_length_ratio=0.2, label="force (1 cm/N)")
        loc = c["localized"]
        ax.set_title(f"{c['start_s']:.2f}-{c['end_s']:.2f} s: {loc['link']} "
                     f"({loc['agreement']:.0%}); at the peak ({loc['peak_s']:.2f} s) "
                     f"|F| {np.linalg.norm(loc['peak_force_N']):.1f} N", fontsize=8)  # fmt: skip
        span = np.ptp(d.xpos[1:], axis=0).max() / 2 + 0.05
        mid = d.xpos[1:].mean(axis=0)
        ax.set(xlim=(mid[0] - span, mid[0] + span), ylim=(mid[1] - span, mid[1] + span),
               zlim=(mid[2] - span, mid[2] + span), xlabel="x [m]", ylabel="y [m]",
               zlabel="z [m]")  # fmt: skip
        if i == 0:
            ax.legend(loc="upper left", fontsize=7)
    return fig


def _state_thresholds(r, calib, alpha: float):
    """``(h (T, n), base (n,), calibration record, how)``: the rule calibrated on the quiet
    stretch of one log (``unit="sample"``: its guarantee assumes exchangeable samples)."""
    from momobs_jax import detection
    from momobs_jax.export.deploy import calibration_record

    qd = r.log.qd
    dt = r.prepared.dt
    try:
        cal = detection.calibrate(r.tau_ext, qd, dt, tau=r.tau, mask=calib, alpha=alpha)
    except ValueError as err:
        raise ValueError(f"--thresholds state: {err} (lengthen --quiet, or raise --rate)") from None
    h = np.asarray(detection.threshold_series(cal.rule, qd, dt, r.tau), np.float64)
    how = f"state-dependent, split conformal for a false-alarm rate {alpha:g}: {cal.guarantee}"
    return h, np.asarray(cal.rule.base), calibration_record(cal), how


def plot_replay(t, est, thr, quiet, joints, *, ref=None, events=(), title=""):
    """One panel per joint: the estimate, +-threshold (``(n,)`` constant or ``(T, n)``
    state-dependent), the log's own estimate, the quiet stretch shaded, detections marked;
    the figure (``fig.savefig(...)`` writes it)."""
    from matplotlib.figure import Figure

    n = est.shape[1]
    fig = Figure(figsize=(10, 1.6 * n + 0.8), layout="constrained")
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    for j, ax in enumerate(axes):
        ax.fill_between(t, 0, 1, where=quiet, color="0.9", transform=ax.get_xaxis_transform(),
                        label="quiet (calibration)" if j == 0 else None)  # fmt: skip
        ax.plot(t, est[:, j], color="tab:red", lw=0.8, label="estimate" if j == 0 else None)
        if ref is not None:
            ax.plot(t, ref[:, j], color="tab:blue", lw=0.7, alpha=0.8,
                    label="log's own estimate" if j == 0 else None)  # fmt: skip
        for s in (1, -1):
            if np.ndim(thr) == 1:
                ax.axhline(s * thr[j], color="k", ls="--", lw=0.6)
            else:
                ax.plot(t, s * thr[:, j], color="k", ls="--", lw=0.6)
        for e in events:
            if e["joint"] == joints[j]:
                ax.axvspan(e["start_s"], e["end_s"], color="tab:orange", alpha=0.3)
        ax.set_ylabel(f"{joints[j]}\n[N·m]")
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1].set_xlabel("time from the log's start [s]")
    return fig


def plot_friction(log, fit):
    """Per joint: the points the friction was fitted to (each window's unexplained torque
    against its mean velocity) and the identified curve; the figure."""
    from matplotlib.figure import Figure

    from momobs_jax.logs import friction_torque

    n = log.n
    cols = min(n, 4)
    rows = -(-n // cols)
    fig = Figure(figsize=(3.2 * cols, 2.6 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for j in range(n):
        ax = axes[j]
        v = fit.velocity[:, j]
        ax.plot(v, fit.torque[:, j], ".", ms=2, color="tab:blue", alpha=0.5,
                label=f"windows ({fit.window} samples)")  # fmt: skip
        grid = np.linspace(v.min(), v.max(), 400)
        curve = friction_torque(fit.model, np.repeat(grid[:, None], n, axis=1))
        ax.plot(grid, curve[:, j], "k-", lw=1.2, label="identified")
        ax.set_title(log.joints[j], fontsize=9)
        ax.set_xlabel("qd [rad/s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("unexplained torque [N·m]")
    axes[0].legend(fontsize=7)
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig


def _markdown(r: dict, joints, fit, prepared=None) -> str:
    lines = [
        f"# Replay: {r['observer']} on `{r['log']}`",
        "",
        f"Robot `{r['robot']}`, {r['observer']} ({r['discretization']}), velocities "
        f"{r['velocities']}, friction "
        + _friction_label(r, fit, prepared)
        + (f", a payload on `{r['payload']['body']}` identified" if r.get("payload") else "")
        + ".",
        "",
        "## Time stamps",
        "",
        _timing_text(r["timing"]) + f" Resampled at {1e3 * r['resampled_dt_s']:.4g} ms "
        "(linear interpolation).",
        "",
        "## Estimates and detections",
        "",
        f"Contact-free (quiet) stretch: {r['quiet_ranges_s']} s. Thresholds: "
        f"{r['thresholds_from']}. They are in calibration.json, for `momobs export GAINS "
        "--calibration calibration.json`"
        + (" (the thresholds below are their values at rest)." if r["state_thresholds"] else "."),
        "",
        "![estimates](estimates.png)",
        "",
        "| joint | threshold [N·m] | quiet noise std [N·m] |"
        + (" RMSE vs log [N·m] | correlation |" if r["comparison_with_log_estimate"] else ""),
        "|---|---|---|" + ("---|---|" if r["comparison_with_log_estimate"] else ""),
    ]
    cmp_ = r["comparison_with_log_estimate"]
    for j, name in enumerate(joints):
        row = f"| {name} | {_g(r['thresholds_Nm'][j])} | {_g(r['noise_std_Nm'][j])} |"
        if cmp_:
            row += f" {_g(cmp_['rmse_Nm'][j])} | {_g(cmp_['correlation'][j], '.3f')} |"
        lines.append(row)
    lines += ["", f"{len(r['contacts'])} contact(s) detected outside the quiet stretch "
              f"(detections less than {r['merge_s']:g} s apart joined):", ""]  # fmt: skip
    if r["contacts"]:
        lines += ["| start [s] | end [s] | first joint | joints (peak N·m) |", "|---|---|---|---|"]
        for c in r["contacts"][:50]:
            peaks: dict[str, float] = {}
            for e in r["detections"]:
                if c["start_s"] <= e["start_s"] <= c["end_s"]:
                    old = peaks.get(e["joint"], 0.0)
                    peaks[e["joint"]] = e["peak_Nm"] if abs(e["peak_Nm"]) > abs(old) else old
            cells = ", ".join(f"{j} ({p:.3g})" for j, p in peaks.items())
            lines.append(
                f"| {c['start_s']:.3f} | {c['end_s']:.3f} | {c['first_joint']} | {cells} |"
            )
        located = [c for c in r["contacts"][:50] if "localized" in c]
        if located:
            lines += ["", "Where (`--localize`: the link most of each contact's samples choose, "
                      "the median point and force of those samples, world frame):", "",
                      "| start [s] | link (agreement) | point [m] | force [N] | residual [N·m] |",
                      "|---|---|---|---|---|"]  # fmt: skip
            for c in located:
                lc = c["localized"]
                point = ", ".join(f"{x:.3f}" for x in lc["point_m"])
                force = ", ".join(f"{x:.1f}" for x in lc["force_N"])
                lines.append(f"| {c['start_s']:.3f} | {lc['link']} ({lc['agreement']:.0%}) | "
                             f"({point}) | ({force}) | {lc['residual_Nm']:.3g} |")  # fmt: skip
            lines += ["", "![contact](contact.png)"]
    if fit is not None:
        lines += ["", "## Friction and offsets (identified)", "", fit.table(joints), "",
                  "![friction](friction.png)"]  # fmt: skip
    pfit = None if prepared is None else prepared.payload_fit
    if pfit is not None:
        lines += ["", f"## Payload on `{pfit.payload.body}` (identified)", "",
                  f"From {pfit.windows} windows of {pfit.window} samples, with the friction "
                  "and offsets in the same least squares; standard errors from it.", "",
                  pfit.table()]  # fmt: skip
    ofit = None if prepared is None else prepared.offsets_fit
    if ofit is not None:
        lines += ["", "## Offsets (identified alone)", "", "| joint | offset [N·m] |",
                  "|---|---|"]  # fmt: skip
        lines += [f"| {name} | {o:.4g} ± {s:.2g} |"
                  for name, o, s in zip(joints, ofit.offset, ofit.stderr, strict=True)]  # fmt: skip
    if r["notes"]:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in r["notes"]]
    return "\n".join(lines) + "\n"


def _friction_label(r: dict, fit, prepared) -> str:
    """How the report's friction came: none, identified, only its offsets, from a file."""
    if r["friction"] is None:
        return "none"
    if fit is not None:
        return "identified"
    pfit = None if prepared is None else prepared.payload_fit
    if r.get("offsets_fit") or (pfit is not None and pfit.friction is not None):
        return "none, offsets identified"
    return "from file"


def _g(x, spec: str = ".3g") -> str:
    """A report's number for a table; a null one (undefined, not finite) as 'undefined'."""
    return "undefined" if x is None else format(x, spec)


def _timing_text(d: dict) -> str:
    from momobs_jax.logs import TimingReport

    d = dict(d)
    d["gaps"] = tuple(tuple(g) for g in d["gaps"])
    return TimingReport(**d).summary() + "."


def run(args: argparse.Namespace) -> int:
    r = replay(args)
    n_det = len(r["detections"])
    print(
        f"replay: {r['observer']} on {r['log']}: {n_det} detection(s); thresholds "
        + ", ".join(_g(x) for x in r["thresholds_Nm"])
        + f" N·m -> {args.out}/report.md ({r['wall_time_s']:.1f} s)"
    )
    for note in r["notes"]:
        print(f"  note: {note}")
    return 0
