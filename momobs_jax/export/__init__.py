"""Deploying tuned gains: ROS 2 parameters, libfranka collision thresholds, a C99 runtime.

- :func:`load_deployment` reads and checks a ``gains.json`` (or a gain pytree) with its
  sample period, thresholds and friction compensation: a :class:`Deployment`.
- :func:`to_ros2`, :func:`franka_thresholds` / :func:`franka_cpp`, :func:`to_c_header`,
  :func:`to_json` write it out (``momobs export GAINS --to ros2|franka|c|json``).
- ``momobs_jax/export/c/momobs_observer.h``: the dependency-free C99 runtime (FO, SOSM,
  SOSML; double and float) equal to the library's float64 observers (docs/export.md).
- :class:`OnlineObserver`: that runtime from Python, one sample at a time (ctypes, or numpy
  without a compiler; the same numbers).
"""

from momobs_jax.export.calibrate import calibrate_from_noise, write_calibration
from momobs_jax.export.cheader import to_c_header
from momobs_jax.export.deploy import (
    Deployment,
    ExportError,
    ObserverFriction,
    calibration_record,
    load_deployment,
    observer_friction,
)
from momobs_jax.export.franka import franka_cpp, franka_thresholds
from momobs_jax.export.json_export import to_dict, to_json
from momobs_jax.export.offsets import OffsetTracker
from momobs_jax.export.online import OnlineEstimate, OnlineObserver, c_rollout
from momobs_jax.export.ros2 import to_ros2
from momobs_jax.export.runtime import (
    C_DIR,
    CFLAGS,
    HEADER,
    CompilerError,
    build_library,
    find_compiler,
    load_runtime,
)

__all__ = [
    "C_DIR",
    "CFLAGS",
    "HEADER",
    "CompilerError",
    "Deployment",
    "ExportError",
    "ObserverFriction",
    "OffsetTracker",
    "OnlineEstimate",
    "OnlineObserver",
    "build_library",
    "c_rollout",
    "calibrate_from_noise",
    "calibration_record",
    "observer_friction",
    "write_calibration",
    "find_compiler",
    "franka_cpp",
    "franka_thresholds",
    "load_deployment",
    "load_runtime",
    "to_c_header",
    "to_dict",
    "to_json",
    "to_ros2",
]
