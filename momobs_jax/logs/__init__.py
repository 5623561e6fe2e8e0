"""Real robot logs: read (CSV, rosbag2), check time stamps, resample, derive velocities,
identify friction, offsets and a payload; :func:`prepare_log` does it all in one call
(docs/logs.md).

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
    FrictionMisfitWarning,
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
from momobs_jax.logs.offsets import (
    OffsetFit,
    OffsetState,
    identify_offsets,
    offsets_init,
    offsets_update,
    online_offsets,
)
from momobs_jax.logs.payload import (
    Payload,
    PayloadFit,
    identify_payload,
    payload_regressor,
    payload_torque,
    with_payload,
)
from momobs_jax.logs.prepare import PreparedLog, prepare_log, read_log
from momobs_jax.logs.quiet import default_quiet, thresholds_for_rate, time_mask
from momobs_jax.logs.rosbag import bag_topics, read_rosbag, write_rosbag
from momobs_jax.logs.timing import Resampled, TimingReport, resample, timing_report

__all__ = [
    "PRESETS",
    "PreparedLog",
    "FrictionFit",
    "FrictionMisfitWarning",
    "Fix",
    "FrictionModel",
    "JointLog",
    "LogError",
    "LogWarning",
    "OffsetFit",
    "OffsetState",
    "Payload",
    "PayloadFit",
    "Resampled",
    "TimingReport",
    "bag_topics",
    "central_difference",
    "check_time",
    "check_units",
    "compensate",
    "default_quiet",
    "friction_data",
    "first_order",
    "first_order_lag",
    "friction_torque",
    "identify_friction",
    "identify_offsets",
    "identify_payload",
    "joint_ranges",
    "load_friction",
    "load_mapping",
    "make_log",
    "observer_inputs",
    "offsets_init",
    "offsets_update",
    "online_offsets",
    "payload_regressor",
    "payload_torque",
    "prepare_log",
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
    "thresholds_for_rate",
    "time_mask",
    "timing_report",
    "to_simulation",
    "unnamed",
    "uniform_dt",
    "velocities",
    "with_payload",
    "with_velocities",
    "write_csv",
    "write_rosbag",
]
