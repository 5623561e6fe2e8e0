"""Real robot logs: read (CSV, rosbag2), check time stamps, resample, derive velocities,
identify friction and offsets, inject synthetic contacts for tuning (docs/logs.md).

    import momobs_jax as mo
    from momobs_jax import logs

    arm = mo.load_robot("arm7")
    log = logs.read_csv("panda.csv", preset="franka", joints=arm.joint_names)
    log = logs.match_joints(log, arm.joint_names)   # by name: a mapping's joints in any order
    logs.check_units(log, arm)                 # against the robot's joint ranges
    r = logs.resample(log)                     # uniform dt, a TimingReport in r.report
    fit = logs.identify_friction(r.log, arm, mask=logs.time_mask(r.log.t, [(0, 5)]))
    clean = logs.compensate(r.log, fit.model)
    est = mo.estimate(arm, gains, clean.q, clean.qd, clean.tau, r.dt)
"""

from momobs_jax.logs.csv import PRESETS, load_mapping, read_csv, write_csv
from momobs_jax.logs.differentiate import (
    central_difference,
    first_order,
    first_order_lag,
    savgol_weights,
    savitzky_golay,
    velocities,
    with_velocities,
)
from momobs_jax.logs.friction import (
    FrictionFit,
    FrictionModel,
    compensate,
    friction_data,
    friction_torque,
    identify_friction,
    load_friction,
    save_friction,
    to_simulation,
    uniform_dt,
)
from momobs_jax.logs.inputs import observer_inputs
from momobs_jax.logs.joint_log import (
    Fix,
    JointLog,
    LogError,
    LogWarning,
    check_time,
    check_units,
    joint_ranges,
    make_log,
    match_joints,
    name_joints,
    rename_joints,
    unnamed,
)
from momobs_jax.logs.rosbag import bag_topics, read_rosbag, write_rosbag
from momobs_jax.logs.timing import Resampled, TimingReport, resample, timing_report
from momobs_jax.logs.tuning import (
    LogProblem,
    inject,
    synthetic_contacts,
    thresholds_for_rate,
    time_mask,
    tuning_batch,
)


def read_log(
    path, *, topic=None, mapping=None, preset=None, joints=None, nan="refuse", stamp="header"
):
    """Read a log by its kind: a rosbag2 (a folder with ``metadata.yaml``, a ``.db3`` or an
    ``.mcap``; ``topic``, ``stamp`` as :func:`read_rosbag`) or a CSV (anything else, with
    ``mapping`` / ``preset`` / ``joints`` as :func:`read_csv`: ``joints`` names columns that
    carry no names, and a bag's columns always carry theirs)."""
    from pathlib import Path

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


__all__ = [
    "PRESETS",
    "FrictionFit",
    "Fix",
    "FrictionModel",
    "JointLog",
    "LogError",
    "LogProblem",
    "LogWarning",
    "Resampled",
    "TimingReport",
    "bag_topics",
    "central_difference",
    "check_time",
    "check_units",
    "compensate",
    "friction_data",
    "first_order",
    "first_order_lag",
    "friction_torque",
    "identify_friction",
    "inject",
    "joint_ranges",
    "load_friction",
    "load_mapping",
    "make_log",
    "observer_inputs",
    "match_joints",
    "name_joints",
    "read_csv",
    "read_log",
    "read_rosbag",
    "rename_joints",
    "resample",
    "save_friction",
    "savgol_weights",
    "savitzky_golay",
    "synthetic_contacts",
    "thresholds_for_rate",
    "time_mask",
    "timing_report",
    "to_simulation",
    "tuning_batch",
    "unnamed",
    "uniform_dt",
    "velocities",
    "with_velocities",
    "write_csv",
    "write_rosbag",
]
