"""The ``momobs`` command line."""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import os
import sys
import time
import traceback
import warnings
from pathlib import Path

# MJX on the CPU runs 20-100x faster with this flag under jaxlib 0.10 (docs/environment.md);
# it must be set before JAX starts its backend, so the entry point sets it (unless the user
# already chose it). jaxlib 0.11 and later do not know the flag and abort on it: not set there
# (tests/conftest.py makes the same check, before anything imports JAX).
_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _jaxlib_older_than(major: int, minor: int) -> bool:
    try:
        version = importlib.metadata.version("jaxlib").split(".")
    except importlib.metadata.PackageNotFoundError:
        return False
    return (int(version[0]), int(version[1])) < (major, minor)


SIMULATORS = ("auto", "mujoco", "mjx")
SIMULATOR_HELP = (
    "the plant's simulator, overriding [study] simulator: MuJoCo's C library on CPU threads, "
    "MJX, or auto (C without an accelerator or with >= 8 CPU threads, else MJX)"
)


def _set_xla_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _jaxlib_older_than(0, 11) and "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {_CPU_FLAG}".strip()


def _compilation_cache() -> None:
    """JAX's persistent compilation cache on for every command: a second run of the same
    study, demo or tuning compiles nothing (the same executables, so the same results).
    The folder: ``JAX_COMPILATION_CACHE_DIR`` if set (JAX reads it itself; ``""`` turns the
    cache off), else ``$XDG_CACHE_HOME/momobs-jax/jax`` (``~/.cache/...``);
    ``MOMOBS_NO_CACHE=1`` turns it off."""
    if "JAX_COMPILATION_CACHE_DIR" in os.environ or os.environ.get("MOMOBS_NO_CACHE") == "1":
        return
    import jax

    home = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
    jax.config.update("jax_compilation_cache_dir", os.path.join(home, "momobs-jax", "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def step_response_figure(out: Path) -> None:
    """The paper's Fig. 5: ``step_response.png`` and ``.json`` in ``out``."""
    from momobs_jax.apps.plots import plot_step_response
    from momobs_jax.apps.report import finite_or_none
    from momobs_jax.studies.step_response import step_response

    out.mkdir(parents=True, exist_ok=True)
    result = step_response()
    png = plot_step_response(result, out / "step_response.png")
    summary: dict = {
        "figure": "paper Fig. 5: step response, single joint",
        "mass_kg": result.mass,
        "step_N": result.amplitude,
        "t_step_s": result.t_step,
        "dt_s": float(result.t[1] - result.t[0]),
        "definitions": {
            "rise_time_90_s": "time from the step until the estimate first reaches 90 % of it",
            "convergence_time_1pct_s": "time from the step after which the estimate stays "
            "within 1 % of it (null: never)",
            "chattering_peak_to_peak_N": "max - min of the estimate after convergence, "
            "over the last 0.5 s (null: never converged)",
        },
        "observers": {
            f"set{s}/{kind}": {
                "rise_time_90_s": finite_or_none(m.rise_time_90),
                "convergence_time_1pct_s": finite_or_none(m.convergence_time_1pct),
                "chattering_peak_to_peak_N": finite_or_none(m.chattering_peak_to_peak),
            }
            for (s, kind), m in result.metrics.items()
        },
    }
    from momobs_jax import _atomic

    js = out / "step_response.json"
    _atomic.write_json(js, summary)
    print(f"{'observer':<12} {'rise 90%':>10} {'within 1%':>10} {'chatter p-p':>12}")
    for name, m in summary["observers"].items():
        row = [m["rise_time_90_s"], m["convergence_time_1pct_s"], m["chattering_peak_to_peak_N"]]
        cells = ["never" if v is None else f"{v:.4g}" for v in row]
        print(f"{name:<12} {cells[0]:>10} {cells[1]:>10} {cells[2]:>12}")
    print(f"wrote {png} and {js}")


def study(config, out: Path, seeds: int | None = None, progress: bool = True,
          simulator: str | None = None):  # fmt: skip
    """Run (or resume) a study (a config file, or a checked config); returns its checked
    config and result. ``simulator`` overrides ``[study] simulator``."""
    import dataclasses

    from momobs_jax.studies.config import StudyConfig
    from momobs_jax.studies.runner import load_study_config, run_study

    cfg = config if isinstance(config, StudyConfig) else load_study_config(config)
    if simulator is not None:
        cfg = dataclasses.replace(cfg, study=dataclasses.replace(cfg.study, simulator=simulator))
    if seeds is not None:
        if seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {seeds}")
        cfg = cfg.with_seeds(seeds)
    t0 = time.perf_counter()
    chunks: dict = {}
    result = run_study(cfg, out, progress=progress, on_chunk=chunks.__setitem__)
    assert result is not None  # None only with stop_after
    computed = sum(how == "computed" for how in chunks.values())
    print(
        f"study: {result.values.shape} values {tuple(result.manifest['dims'])} in "
        f"{time.perf_counter() - t0:.1f} s -> {out}/results.npz, summary.json "
        f"({computed} of {len(chunks)} chunks computed by this process)"
    )
    return cfg, result


def demo_config(robot: str | None = None):
    """The demo study (``momobs_jax/studies/demo.toml``), on another robot if given (a
    model file): its tuned gain set is kept only if it was tuned for that many joints."""
    from importlib import resources

    from momobs_jax._toml import read_toml
    from momobs_jax.gains_file import GainsFileError, load_gains
    from momobs_jax.studies.config import StudyConfigError, check_study_config, study_robot

    config = Path(str(resources.files("momobs_jax.studies") / "demo.toml"))
    raw = read_toml(config, "study config", "reinstall momobs-jax", StudyConfigError)
    if robot is None:
        return check_study_config(raw, str(config), base=config.parent)
    path = robot if robot in ("arm7", "point_mass") else str(Path(robot).resolve())
    raw["study"]["robot"] = path
    base = check_study_config({**raw, "gains": {"FO25": {"K": 25.0}}}, "--robot", config.parent)
    n = study_robot(base.study).nv
    for name, table in list(raw["gains"].items()):
        if isinstance(table, dict) and "file" in table:
            try:
                load_gains(config.parent / table["file"], n)
            except GainsFileError:
                print(f"demo: {name} was tuned for another robot; left out for --robot {robot}")
                del raw["gains"][name]
    return check_study_config(raw, f"{config} with --robot {robot}", base=config.parent)


def demo(
    out: Path,
    seeds: int | None = None,
    progress: bool = True,
    robot: str | None = None,
    simulator: str | None = None,
) -> int:
    """The main job: Fig. 5, then the demo study (arm7, or ``robot``: FO vs SOSML vs tuned
    SOSML over noise seeds, impact and sustained contact) and its report, all in ``out``."""
    import numpy as np

    from momobs_jax.apps.report import build_report

    t0 = time.perf_counter()
    cfg = demo_config(robot)  # fails before any compute
    out.mkdir(parents=True, exist_ok=True)
    step_response_figure(out)
    suffix = "" if seeds is None else f"_{seeds}seeds"
    cfg, result = study(cfg, out / f"study{suffix}", seeds=seeds, progress=progress,
                        simulator=simulator)  # fmt: skip
    report = build_report(cfg, result, out)
    width = max(len(name) for name in report["observers"])
    for name, o in report["observers"].items():
        parts = []
        for event, e in o["events"].items():
            cal = e["calibrated"]
            delay = cal["delay_ms_median"]
            parts.append(f"{event} detected {cal['detection_rate']:.3f}, median delay "
                         f"{'-' if delay is None else f'{delay:.1f} ms'}")  # fmt: skip
        noise = np.mean([x for x in o["noise_std_Nm_mean_per_joint"] if x is not None])
        print(f"{name:<{width}}  at calibrated thresholds: {'; '.join(parts)}; noise std "
              f"{noise:.4f} N·m")  # fmt: skip
    print(f"conclusion: {report['conclusion']['text']}")
    print(
        f"report: {out / 'report.md'} (and report.json, PNGs) in {time.perf_counter() - t0:.0f} s"
    )
    return 0


def jax_process_index() -> int:
    import jax

    return jax.process_index()


def _study_command(args) -> int:
    from momobs_jax.studies import distributed

    if args.netcdf and importlib.util.find_spec("xarray") is None:  # before any compute
        raise ValueError("--netcdf needs xarray: pip install 'momobs-jax[studies]'")
    cluster = distributed.cluster_from(args.coordinator, args.processes, args.process_id)
    if cluster is None:
        return _run_study(args)
    identity = None
    if cluster.coordinator is not None:  # what the processes must agree on, read without JAX
        identity = distributed.study_identity(
            args.config, seeds=args.seeds, simulator=args.simulator
        )
    # before anything runs on a JAX device: it raises (one line, exit 2) before JAX starts,
    # or ends the process itself once JAX has started (a failed start, another process's
    # failure or loss)
    distributed.initialize(cluster, args.timeout, identity, on_failure=_error_line)
    try:
        _run_study(args)
        distributed.finish()  # process 0: results written; the others wait for that
    except (ValueError, OSError) as err:
        distributed.abort(str(err))  # the others are told; no wait in JAX's shutdown
    except BaseException as err:  # a bug: its traceback, then the line
        distributed.abort(f"{type(err).__name__}: {err}", detail=traceback.format_exc())
    return 0


def _error_line(message: str) -> None:
    print(f"momobs study: error: {message}", file=sys.stderr, flush=True)


def _run_study(args) -> int:
    from momobs_jax import _atomic

    _, result = study(args.config, args.out, args.seeds, not args.quiet, args.simulator)
    if args.netcdf and jax_process_index() == 0:  # process 0 writes, as results.npz
        path = args.out / "results.nc"
        _atomic.write(path, bytes(result.to_xarray().to_netcdf(engine="scipy")))
        print(f"study: wrote {path} (xarray.open_dataset reads it)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``momobs`` parser: ``demo`` and ``study`` here, ``tune``, ``replay``, ``export``,
    ``compare`` and ``ros2`` from their modules (:mod:`momobs_jax.apps.tune`, ...); each
    subcommand's handler is ``args.handler``."""
    from momobs_jax.apps import compare, export, replay, ros2_node, tune

    parser = argparse.ArgumentParser(prog="momobs", description="momentum observers (momobs-jax)")
    sub = parser.add_subparsers(dest="command", required=True)
    p_demo = sub.add_parser(
        "demo", help="the main job: Fig. 5 and the arm7 Monte Carlo study with its report"
    )
    p_demo.add_argument("--out", type=Path, default=Path("out"), help="output folder (./out)")
    p_demo.add_argument("--seeds", type=int, default=None, help="noise seeds (default 256)")
    p_demo.add_argument("--quiet", action="store_true", help="no progress bar")
    p_demo.add_argument(
        "--robot", default=None, help="the study on another robot: an MJCF or URDF file"
    )
    p_demo.add_argument("--simulator", choices=SIMULATORS, default=None, help=SIMULATOR_HELP)
    p_demo.set_defaults(handler=lambda a: demo(a.out, a.seeds, not a.quiet, a.robot, a.simulator))
    p_study = sub.add_parser("study", help="run or resume a Monte Carlo study (TOML config)")
    p_study.add_argument("config", type=Path, help="a study config (see momobs_jax/studies/)")
    p_study.add_argument("--out", type=Path, required=True, help="output folder")
    p_study.add_argument("--seeds", type=int, default=None, help="override the number of seeds")
    p_study.add_argument("--quiet", action="store_true", help="no progress bar")
    p_study.add_argument("--simulator", choices=SIMULATORS, default=None, help=SIMULATOR_HELP)
    p_study.add_argument(
        "--coordinator",
        default=None,
        help="several processes/hosts: HOST:PORT of process 0 (port + 1 is used too), or "
        "'auto' for JAX's cluster detection (SLURM, ...); also MOMOBS_COORDINATOR",
    )
    p_study.add_argument(
        "--processes", type=int, default=None, help="number of processes (MOMOBS_NUM_PROCESSES)"
    )
    p_study.add_argument(
        "--process-id", type=int, default=None, help="this process, 0..N-1 (MOMOBS_PROCESS_ID)"
    )
    p_study.add_argument(
        "--timeout",
        type=float,
        default=60.0,
        help="seconds to wait for the other processes and JAX's start; a study that cannot "
        "start (a peer missing, another config, a busy port, a duplicate id) ends within it",
    )
    p_study.add_argument(
        "--netcdf",
        action="store_true",
        help="also write results.nc (an xarray Dataset; needs momobs-jax[studies])",
    )
    p_study.set_defaults(handler=_study_command)
    for command in (tune, replay, export, compare, ros2_node):
        command.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    _set_xla_flags()
    _compilation_cache()
    args = build_parser().parse_args(argv)
    # warnings (an unstable gain set, a chunk set aside) as one line each, for this command
    original = warnings.formatwarning
    warnings.formatwarning = lambda message, category, *_, **__: (
        f"momobs {args.command}: warning: {message}\n"
    )
    try:
        return args.handler(args)
    except (ValueError, OSError) as err:
        # every check raises one of these, naming the file/key/argument: one line, exit 2
        print(f"momobs {args.command}: error: {err}", file=sys.stderr)
        return 2
    finally:
        warnings.formatwarning = original


if __name__ == "__main__":
    sys.exit(main())
