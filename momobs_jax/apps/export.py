"""``momobs export GAINS.json --to ros2|franka|c|json``: a subcommand of ``momobs``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

_SUFFIX = {"ros2": ".yaml", "franka": ".json", "c": ".h", "json": ".json"}


def _numbers(text: str) -> list[float]:
    try:
        return [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected numbers separated by commas, e.g. 3,3,3,2,2,2,1; got {text!r}"
        ) from None


def register(subparsers) -> None:
    from momobs_jax.observers.registry import c_observers

    p = subparsers.add_parser(
        "export",
        help="export tuned gains: ROS 2 parameters, libfranka thresholds, C header, JSON",
        description="Checks the gains (finite, > 0, Theorem 1, Euler stability at dt, the robot) "
        "before writing anything; thresholds are never invented.",
    )
    p.add_argument("gains", type=Path, help="a gains.json of momobs tune")
    p.add_argument("--to", required=True, choices=sorted(_SUFFIX), help="output format")
    p.add_argument("--out", type=Path, default=None, help="output file (default: stdout)")
    p.add_argument(
        "--observer",
        choices=c_observers(),  # the observers' registry: those the C runtime runs
        default=None,
        help="the tuned FO of a file that holds both (default: the file's observer)",
    )
    p.add_argument("--robot", default=None, help="robot name or MJCF/URDF path to check against")
    p.add_argument("--dt", type=float, default=None, help="sample period, s")
    p.add_argument(
        "--thresholds",
        type=_numbers,
        default=None,
        help="detection thresholds, N·m: one, or one per joint (comma separated)",
    )
    p.add_argument(
        "--calibration",
        type=Path,
        default=None,
        help="JSON with 'thresholds' (and optionally 'wrench_thresholds')",
    )
    p.add_argument(
        "--friction",
        type=Path,
        default=None,
        help="a friction.json (momobs replay --identify friction's) to compensate; its offsets too",
    )
    p.add_argument(
        "--noise-power",
        type=float,
        default=None,
        help="calibrate the thresholds by simulating --robot (default: the file's) without "
        "contact at this velocity-noise power, (rad/s)^2 per sample, e.g. 5e-8",
    )
    p.add_argument("--seeds", type=int, default=16, help="--noise-power: noise seeds (16)")
    p.add_argument("--margin", type=float, default=1.5, help="--noise-power: x noise floor")
    p.add_argument(
        "--calibration-out", type=Path, default=None, help="--noise-power: save the calibration"
    )
    p.add_argument(
        "--force-thresholds",
        type=_numbers,
        default=None,
        help="franka: Cartesian collision thresholds Fx,Fy,Fz,Mx,My,Mz (N, N·m)",
    )
    p.add_argument(
        "--contact-fraction",
        type=float,
        default=1.0,
        help="franka: lower (contact) = fraction x upper (collision); default 1",
    )
    p.add_argument(
        "--acceleration-factor",
        type=float,
        default=1.0,
        help="franka: acceleration-phase thresholds = factor x nominal; default 1",
    )
    p.add_argument("--node", default="momobs_observer", help="ros2: node name")
    p.add_argument("--namespace", default="", help="ros2: node namespace, e.g. /robot1")
    p.add_argument("--cpp", action="store_true", help="franka: the C++ snippet, not the JSON")
    p.add_argument("--prefix", default="momobs_gains", help="c: identifier prefix")
    p.add_argument(
        "--force",
        action="store_true",
        help="export gains failing Theorem 1 / Euler stability, or another robot's",
    )
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from momobs_jax import _atomic
    from momobs_jax import export as ex

    common = dict(
        observer=args.observer,
        robot=args.robot,
        dt=args.dt,
        thresholds=args.thresholds,
        calibration=args.calibration,
        friction=None if args.friction is None else str(args.friction),
        force=args.force,
    )
    if args.noise_power is not None:
        common["calibration"] = _calibrate(args, common)
    if args.to == "ros2":
        text = ex.to_ros2(args.gains, node=args.node, namespace=args.namespace, **common)
    elif args.to == "c":
        text = ex.to_c_header(args.gains, prefix=args.prefix, **common)
    elif args.to == "json":
        text = ex.to_json(args.gains, **common)
    else:
        franka = dict(
            contact_fraction=args.contact_fraction,
            acceleration_factor=args.acceleration_factor,
            force_thresholds=args.force_thresholds,
            **common,
        )
        if args.cpp:
            text = ex.franka_cpp(args.gains, **franka)
        else:
            record = ex.franka_thresholds(args.gains, **franka)
            text = json.dumps(record, indent=2, allow_nan=False) + "\n"
    if args.out is None:
        print(text, end="")
        return 0
    if args.out.is_dir():
        raise ValueError(f"--out {args.out} is a folder; give a file path")
    _atomic.write(args.out, text)  # never through a link planted at --out or beside it
    print(f"wrote {args.out} ({args.to})")
    return 0


def _calibrate(args, common) -> dict:
    from momobs_jax.export import ExportError, load_deployment
    from momobs_jax.export.calibrate import calibrate_from_noise, write_calibration

    if args.thresholds is not None or args.calibration is not None:
        raise ExportError(
            "--noise-power calibrates the thresholds: leave out --thresholds and --calibration"
        )
    robot = args.robot or load_deployment(args.gains, observer=args.observer, force=True).robot
    if robot is None:
        raise ExportError("--noise-power needs --robot (the gains file names none)")
    print(
        f"calibrating thresholds on {robot}: {args.seeds} contact-free runs at velocity noise "
        f"{args.noise_power:g} (one MJX compile, tens of seconds)...",
        file=sys.stderr,
    )
    kw = {k: v for k, v in common.items() if k not in ("robot", "thresholds", "calibration")}
    record = calibrate_from_noise(
        args.gains, robot, args.noise_power, seeds=args.seeds, margin=args.margin, **kw
    )
    if args.calibration_out is not None:
        write_calibration(record, args.calibration_out)
        print(f"wrote {args.calibration_out}", file=sys.stderr)
    return record
