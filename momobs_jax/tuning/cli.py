"""``momobs tune CONFIG.toml --out DIR``: a plugin of the ``momobs`` command (registered
through the ``momobs.commands`` entry point, so the library never imports this package)."""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
from pathlib import Path

import numpy as np


def register(subparsers) -> None:
    p = subparsers.add_parser("tune", help="tune observer gains under Theorem 1 (optax)")
    p.add_argument("config", type=Path, help="a TOML config (see tuning/configs/)")
    p.add_argument("--out", type=Path, required=True, help="output folder for gains.json")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--discretization", choices=("explicit", "implicit"), default=None,
                   help="override [observer] discretization (e.g. tune the implicit SOSML on a "
                   "config written for the explicit one)")  # fmt: skip
    p.set_defaults(handler=run)


def _lists(tree) -> dict:
    return {
        k: np.atleast_1d(np.asarray(v, dtype=float)).tolist() for k, v in tree._asdict().items()
    }


FORMAT = "momobs-tune/1"


def _config_hash(cfg, *, by_path: bool = False) -> str:
    """The run's identity in ``tune.json``: the config, the simulator auto resolves to, and
    the files it reads by their content (a robot model file, the log, its mapping and
    friction files), not where they are: the folders may move, an edited file is another
    run. ``by_path``: the identity runs had before (the files' absolute paths in it), to
    resume those."""
    from momobs_jax.sim.native import resolve_backend
    from momobs_jax.studies.config import robot_file_digest
    from momobs_jax.tuning.config import ConfigError

    record = cfg.as_dict()
    problem = record.get("problem") or {}
    asked = problem.pop("simulator", "auto")  # runs from before the key keep their identity
    if resolve_backend(asked) == "mujoco":  # C and MJX (JAX) round differently, logs too
        record["simulator"] = "mujoco"
    if not by_path:
        for name, table in (("problem", problem), ("log", record.get("log") or {})):
            digest = (
                robot_file_digest(table["robot"], f"[{name}] robot", ConfigError)
                if "robot" in table
                else None
            )
            if digest is not None:
                table["robot"] = f"sha256:{digest}"
        for key in ("path", "mapping", "friction"):  # their bytes are digested below
            if (record.get("log") or {}).get(key) not in (None, "identify"):
                record["log"][key] = "file"
    h = hashlib.sha256(json.dumps(record, sort_keys=True).encode())
    if cfg.log is not None:  # a run on a log is that log's: an edited log is another run
        for name in (cfg.log.path, cfg.log.mapping, cfg.log.friction):
            if name is not None and name != "identify":
                _digest_into(h, Path(name))
    return h.hexdigest()[:16]


def _digest_into(h, path: Path) -> None:
    """Feed a file's bytes (a folder's files, by relative name) into ``h``."""
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(str(f.relative_to(path) if path.is_dir() else f.name).encode())
        with f.open("rb") as stream:
            for block in iter(functools.partial(stream.read, 1 << 20), b""):
                h.update(block)


def prepare_out(out: Path, cfg) -> None:
    """Check ``--out`` before any compute and create it: new or empty, or holding this
    same tuning run (``tune.json`` with this config's hash: it resumes from its
    checkpoints). Refuses a file, a study folder, any other folder with files in it."""
    from momobs_jax.tuning.config import ConfigError

    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file, not a folder; choose a folder path")
    manifest = out / "tune.json"
    this = {"format": FORMAT, "config_hash": _config_hash(cfg), "config": cfg.as_dict()}
    if manifest.is_file():
        try:
            old = json.loads(manifest.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ConfigError(f"{manifest} is corrupt ({err}); choose another --out") from None
        was = old.get("config_hash") if isinstance(old, dict) else None
        # a run begun before the files' content joined the identity: its hash by path (only
        # computed when needed: it digests the log's files again)
        if was != this["config_hash"] and (was is None or was != _config_hash(cfg, by_path=True)):
            raise ConfigError(
                f"{out} holds another tuning run (config {was}, this one "
                f"{this['config_hash']}); choose another --out folder (nothing was touched)"
            )
        return
    if (out / "manifest.json").is_file():
        raise ConfigError(f"{out} holds a study (manifest.json); choose another --out folder")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(
            f"{out} is not empty and holds no tuning run; choose an empty or new --out folder"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
        _write_json(manifest, this)
    except OSError as err:
        raise ConfigError(
            f"cannot write to --out {out} ({err.strerror or err}); choose a writable folder"
        ) from None


def _write_json(path: Path, data) -> None:
    from momobs_jax import _atomic

    _atomic.write_json(path, data)


def run(args: argparse.Namespace) -> int:
    from momobs_jax.tuning.config import load_config

    cfg = load_config(args.config)
    if getattr(args, "discretization", None) is not None:
        cfg = with_discretization(cfg, args.discretization, str(args.config))
    cfg = _resume_simulator(cfg, args.out)  # fails before any compute
    log = read_config_log(cfg) if cfg.log is not None else None  # the log's errors, too
    prepare_out(args.out, cfg)  # so does a bad --out; nothing is created before
    return tune_from_config(cfg, args.out, progress=not args.quiet, log=log)


def with_discretization(cfg, form: str, where: str):
    """``cfg`` with ``[observer] discretization = form`` (``momobs tune --discretization``),
    checked as the config's own key is."""
    import dataclasses

    from momobs_jax.tuning.config import ConfigError

    if form != "explicit" and cfg.observer.kind == "FO":
        raise ConfigError(f"{where}: --discretization {form} applies to SOSM and SOSML only")
    return dataclasses.replace(cfg, observer=dataclasses.replace(cfg.observer, discretization=form))


def _resume_simulator(cfg, out: Path):
    """Under ``[problem] simulator = "auto"``, a run in ``out`` resumes on the simulator it
    began with (its ``tune.json`` hash says which), whatever this machine's ``auto`` would
    take for a new run; ``cfg`` as it is otherwise (a new or another run's folder)."""
    import dataclasses

    from momobs_jax.sim.native import NativeUnavailable

    if cfg.log is not None or cfg.problem.simulator != "auto":
        return cfg
    try:
        old = json.loads((out / "tune.json").read_text())["config_hash"]
    except (OSError, ValueError, KeyError, TypeError):
        return cfg
    for simulator in ("mjx", "mujoco"):
        pinned = dataclasses.replace(
            cfg, problem=dataclasses.replace(cfg.problem, simulator=simulator)
        )
        try:
            if old in (_config_hash(pinned), _config_hash(pinned, by_path=True)):
                return pinned
        except NativeUnavailable:
            pass  # not on this machine: prepare_out refuses the folder
    return cfg


class ConfigLog:
    """A ``[log]`` read and prepared for tuning: the robot, the log (resampled, joints in the
    robot's order, with velocities, not compensated), its quiet mask ``(T,)``, the friction
    model (None, loaded or identified), the timing report and notes."""

    def __init__(self, robot, log, dt, quiet, ranges, friction, fit, report, notes):
        self.robot, self.log, self.dt, self.quiet, self.ranges = robot, log, dt, quiet, ranges
        self.friction, self.fit, self.report, self.notes = friction, fit, report, notes


def read_config_log(cfg) -> ConfigLog:
    """Read ``cfg.log`` as ``momobs replay`` reads a log (match the joints by name, check
    units against the robot's ranges, resample, derive velocities, friction) and check its
    quiet ranges against the log's length; every error is a :class:`ConfigError` naming the
    ``[log]`` key, and the fixes it suggests are ``[log]`` keys. No JAX compute."""
    import warnings

    import momobs_jax as mo
    from momobs_jax import logs
    from momobs_jax.apps.replay import parse_ranges
    from momobs_jax.tuning.config import ConfigError

    c = cfg.log
    robot = mo.load_robot(c.robot)
    preset = c.format if c.format in ("franka", "kuka_fri") else None
    bag = c.format == "rosbag"  # the config resolved "auto"
    keys = {"mask": "quiet"}  # the library's arguments that [log] names otherwise

    def key(fix) -> str:  # a fix as the [log] key that makes it
        name = keys.get(fix.name, fix.name)
        return f"[log] {name}" if fix.value is None else f"[log] {name} = {fix.value!r}"

    def error(err: Exception, where: str) -> ConfigError:
        text = err.spelled(key) if isinstance(err, logs.LogError) else str(err)
        return ConfigError(f"{where}: {text}")

    path = f"[log] path {c.path}"

    def path_error(err: Exception) -> ConfigError:  # the file is named once, not twice
        return error(err, "[log] path" if str(err).startswith(str(c.path)) else path)

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", logs.LogWarning)
        try:
            if bag:
                log = logs.read_rosbag(c.path, c.topic, stamp=c.stamp, nan=c.nan)
            else:
                log = logs.read_csv(c.path, c.mapping, preset=preset, nan=c.nan)
            # a mapping's (or a bag's) joint names are matched by name; only columns that
            # carry none (a preset's) are taken as the robot's joints in order
            log = logs.match_joints(logs.name_joints(log, robot.joint_names), robot.joint_names)
            logs.check_units(log, robot)
            res = logs.resample(log, c.dt, gaps=c.gaps)
        except (ValueError, OSError) as err:
            raise path_error(err) from None
        log = logs.with_velocities(res.log, c.velocity)
        t = log.t - log.t[0]
        end = float(t[-1])
        ranges = list(c.quiet) if c.quiet is not None else parse_ranges(None, end)
        for i, (a, b) in enumerate(ranges):
            if b > end + 0.5 * res.dt:
                raise ConfigError(
                    f"[log] quiet[{i}] = [{a:g}, {b:g}] s lies outside the log (0 to {end:g} s "
                    "from its start); give ranges within it"
                )
        quiet = logs.time_mask(t, ranges) & ~res.filled
        if (quiet & (t >= c.settle)).sum() < 10:
            raise ConfigError(
                f"[log] quiet {ranges} holds {int((quiet & (t >= c.settle)).sum())} samples after "
                f"settle = {c.settle:g} s; give longer contact-free ranges"
            )
        fit, friction = None, None
        if c.friction == "identify":
            try:
                fit = logs.identify_friction(log, robot, mask=quiet, v_c=c.v_c)
            except ValueError as err:
                raise error(err, "[log] friction = 'identify'") from None
            friction = fit.model
        elif c.friction is not None:
            try:
                friction = logs.load_friction(c.friction, robot.nv)
            except (ValueError, OSError) as err:
                raise error(err, "[log] friction") from None
    notes = [str(w.message) for w in caught]
    return ConfigLog(robot, log, res.dt, quiet, ranges, friction, fit, res.report, notes)


def log_problem(cfg, data: ConfigLog):
    """The tuner's problem from a read log: its quiet stretch with synthetic contacts
    (:func:`momobs_jax.logs.tuning_batch`)."""
    from momobs_jax import logs
    from momobs_jax.tuning.config import ConfigError

    c = cfg.log
    try:
        return logs.tuning_batch(
            data.log, data.robot, quiet=data.quiet, friction=data.friction,
            contacts=c.contacts, bumps=c.bumps, amplitude=c.amplitude, width=c.width,
            settle=c.settle, onset_window=c.onset_window, seed=c.seed,
        )  # fmt: skip
    except ValueError as err:
        raise ConfigError(f"[log] quiet {data.ranges}: {err}") from None


def log_thresholds(cfg, data: ConfigLog, gains, form: str) -> dict:
    """Per-joint thresholds for ``[log] false_alarm_rate`` on the quiet stretch after
    ``settle`` (the log without injected contacts, friction compensated), for gains.json."""
    import momobs_jax as mo
    from momobs_jax import logs

    c = cfg.log
    log = data.log if data.friction is None else logs.compensate(data.log, data.friction)
    est = mo.observe(gains, logs.observer_inputs(log, data.robot), data.dt, discretization=form)
    tau_hat = np.asarray(est.tau_ext)  # its own float type: the margin is in its ulps
    t = log.t - log.t[0]
    calib = data.quiet & (t >= c.settle)
    thr = logs.thresholds_for_rate(tau_hat, calib, c.false_alarm_rate)
    rate = np.mean(np.abs(tau_hat[calib]) > thr, axis=0)
    return {
        "thresholds": thr.tolist(),
        "thresholds_definition": f"per joint, at most a fraction {c.false_alarm_rate:g} of the "
        f"log's quiet samples after settling ({int(calib.sum())} samples, {c.settle:g} s "
        "settle) have |estimate| above it (the tuned gains on the log without injected "
        "contacts" + (", friction compensated)" if data.friction is not None else ")"),
        "false_alarm_rate": c.false_alarm_rate,
        "false_alarm_rate_measured": rate.tolist(),
        "quiet_ranges_s": [list(r) for r in data.ranges],
        "noise_std_Nm": np.std(tau_hat[calib], axis=0).tolist(),
    }


def build_problem(cfg, log: ConfigLog | None = None):
    """The batch a checked config describes: the point mass's random bumps, the robot's
    named scenarios (those of studies) x noise seeds, or a log's quiet stretch with
    synthetic contacts (``[log]``; ``log``: its :func:`read_config_log`, read if None)."""
    from momobs_jax.tuning.problems import point_mass_problem, robot_problem

    if cfg.log is not None:
        return log_problem(cfg, log if log is not None else read_config_log(cfg))
    p = cfg.problem
    if p.robot == "point_mass":
        keys: tuple[str, ...] = ("mass", "duration", "lipschitz", "noise_power", "seeds",
                                 "scenarios", "settle", "bumps", "seed", "simulator")  # fmt: skip
        kwargs = {k: p[k] for k in keys if p[k] is not None}
        return point_mass_problem(**kwargs)
    keys = ("duration", "noise_power", "seeds", "settle", "inertia_error", "seed", "simulator")
    kwargs = {k: p[k] for k in keys if p[k] is not None}
    return robot_problem(p.robot, list(cfg.scenarios), lipschitz=p.lipschitz, **kwargs)


def _finite_or_none(x):
    """Metrics for JSON: non-finite numbers (a missed detection's inf) become null."""
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _check_result(kind: str, result, out: Path) -> None:
    """Refuse to write gains that are not finite and > 0, or a loss that is not finite."""
    from momobs_jax.tuning.config import ConfigError

    gains = _lists(result.gains)
    losses = [result.metrics_after["loss"], result.metrics_before["loss"]]
    bad = [k for k, v in gains.items() if not all(math.isfinite(x) and x > 0 for x in v)]
    if bad or not all(math.isfinite(x) for x in losses):
        raise ConfigError(
            f"tuning {kind} gave non-finite or non-positive results (gains {bad}, losses "
            f"{losses}); nothing written to {out / 'gains.json'}: check the config's values"
        )


def _certificate_record(result, problem) -> dict | None:
    """gains.json's ``"certificate"``: per joint the Lyapunov matrix, the S-procedure
    multipliers, the rate and the settling-time bound from the observer's worst start in
    the problem (``p~ = 0``, ``sigma - tau_e`` = the largest ``|tau_e|`` of the batch)."""
    cert = result.certificate
    if cert is None:
        return None
    worst = np.max(np.abs(np.asarray(problem.batch.tau_ext, float)), axis=(0, 1))
    settle = cert.settling_time(np.zeros_like(worst), worst)
    return {
        "ok": np.asarray(cert.ok).tolist(),
        "P": np.asarray(cert.P).tolist(),
        "tau": np.asarray(cert.tau).tolist(),
        "rate": np.asarray(cert.rate).tolist(),
        "settling_time_s": np.asarray(settle).tolist(),
        "settling_from_Nm": worst.tolist(),
        "definition": "V = z^T P z with z = (|p~|^1/2 sgn p~, p~, sigma - tau_e) in the "
        "joint's units; V' <= -rate V^1/2 for every perturbation within delta (momobs_jax."
        "certify, re-checked by momobs_jax.verify_certificate with tau); settling_time_s "
        "bounds the time to converge from p~ = 0, sigma - tau_e = settling_from_Nm (the "
        "largest |tau_e| of the tuning problem)",
    }


def _stability_record(gains, dt, form) -> dict:
    from momobs_jax.observers.stability import discrete_stability

    if form != "explicit":
        return {"euler_stable": None}
    s = discrete_stability(gains, dt)
    ok = np.broadcast_to(np.asarray(s.ok), np.shape(gains[0])).tolist()
    return {"euler_stable": ok, "euler_spectral_radius": _finite_or_none(
        np.atleast_1d(np.asarray(s.radius, float)).tolist())}  # fmt: skip


def _price_record(points) -> dict:
    return {
        "d2_fraction": [p.fraction for p in points],
        "d2": [None if p.d2 is None else p.d2.tolist() for p in points],
        "loss": [p.loss for p in points],
        "gains": [_lists(p.gains) for p in points],
        "definition": "the best exact loss certified (momobs_jax.certify) at each fraction of "
        "the problem's d2 (1: this run), then (fraction null) the best unconstrained loss "
        "(explicit Euler's stability only); each level warm-started from the one above",
    }


def tune_from_config(cfg, out: Path, progress: bool = True, log: ConfigLog | None = None) -> int:
    import jax.numpy as jnp

    import momobs_jax as mo
    from momobs_jax.apps.plots import plot_loss_history, plot_price_of_guarantee
    from momobs_jax.tuning.config import ConfigError
    from momobs_jax.tuning.loss import UNSTABLE_LOSS, LossWeights, evaluate
    from momobs_jax.tuning.optimize import tune
    from momobs_jax.tuning.price import price_of_guarantee
    from momobs_jax.tuning.starts import choose_starts

    if cfg.log is not None and log is None:
        log = read_config_log(cfg)
    problem = build_problem(cfg, log)
    print(f"problem: {problem.description}")
    if log is not None:
        print(f"log: {log.report.summary()}; quiet {log.ranges} s")
        for note in log.notes:
            print(f"  note: {note}")
    d = cfg["delta"]
    n = problem.n
    joint = lambda x: jnp.broadcast_to(jnp.asarray(x, float), (n,))  # noqa: E731
    delta = mo.Delta(joint(d["d1"]), joint(problem.delta.d2), joint(d["d3"]), joint(d["d4"]))
    weights = LossWeights(
        cfg["loss"]["noise_weight"], cfg["loss"]["delay_weight"], cfg["loss"]["threshold"]
    )
    o = cfg["observer"]
    kind, form, constraint = o["kind"], o["discretization"], o["constraint"]
    from momobs_jax.tuning.starts import reference_gains

    paper_name, paper = reference_gains(kind, n, problem.dt)
    opt = cfg["optimizer"]
    kw = dict(
        weights=weights,
        steps=opt["steps"],
        learning_rate=opt["learning_rate"],
        patience=opt["patience"],
        smoothing=opt["smoothing"],
        progress=progress,
    )
    try:
        starts = choose_starts(kind, delta, problem.dt, n, constraint, form, o["safety"],
                               problem.batch, weights)  # fmt: skip
    except ValueError as err:
        raise ConfigError(f"[observer] constraint = {constraint!r}: {err}") from None
    for name, why in starts.skipped:
        print(f"{kind}: start '{name}' left out: {why}")
    gains0, names = list(starts.gains), list(starts.names)
    explicit_result = None
    if form == "implicit" and kind != "FO":
        # the implicit observer slides on p~ = 0 most of the time, where its estimate does
        # not depend on the gains: its gradient is weak, so the explicit observer's tuned
        # gains (smoothed surrogate, informative gradient) join its starts
        own = choose_starts(kind, delta, problem.dt, n, constraint, "explicit", o["safety"],
                            problem.batch, weights)  # fmt: skip
        explicit_result = tune(own.gains, problem.batch, problem.dt, delta,
                               constraint=constraint, start_names=own.names,
                               discretization="explicit",
                               checkpoint=out / f"checkpoint_{kind}_explicit.npz",
                               **kw)  # fmt: skip
        assert explicit_result is not None  # None only when stopped early (stop_after)
        import jax

        from momobs_jax.tuning.feasible import check

        one = jax.tree.map(lambda x: jnp.asarray(x)[None], explicit_result.gains)
        ok, _ = check(one, delta, problem.dt, constraint, form)
        if ok.all():
            gains0.append(explicit_result.gains)
            names.append("explicit observer's tuned gains")
    checkpoint = out / f"checkpoint_{kind}.npz"
    result = tune(gains0, problem.batch, problem.dt, delta, constraint=constraint,
                  checkpoint=checkpoint, discretization=form, start_names=names, **kw)  # fmt: skip
    assert result is not None  # tune() returns None only when stopped early (stop_after)
    _check_result(kind, result, out)
    paper_metrics = evaluate(paper, problem.batch, problem.dt, weights, form)
    paper_ok, paper_certified = None, None
    if result.margins is not None:
        paper_ok = bool(jnp.all(mo.theorem1(paper, delta).ok))
        paper_certified = bool(np.all(mo.certify(paper, delta).ok))
    price = None
    if kind != "FO" and constraint == "certificate" and o["price_levels"]:
        steps = o["price_steps"] or max(opt["steps"] // 3, 10)
        points = price_of_guarantee(
            kind, problem.batch, problem.dt, delta, result, o["price_levels"], steps=steps,
            safety=o["safety"], checkpoint=lambda name: out / f"checkpoint_{kind}_{name}.npz",
            discretization=form, **{k: v for k, v in kw.items() if k != "steps"},
        )  # fmt: skip
        price = _price_record(points)
    summary = {
        "format": "momobs-gains/2",
        "observer": kind,
        "discretization": form,
        "constraint": constraint,
        "theorem1_form": "consistent",
        "problem": problem.description,
        "joints": n,
        **_lists(result.gains),
        "delta": _lists(result.delta),
        "loss_before": paper_metrics["loss"],
        "loss_after": result.metrics_after["loss"],
        "loss_definition": "exact observer (no smoothing): tracking MSE after settling + "
        "noise_weight * mean square in contact-free windows + delay_weight * detection term, "
        f"summed over joints; 'before' = the {paper_name} as published",
        "before": paper_name,
        "start_names": names,
        "start_losses": result.start_losses,
        "start_losses_definition": "exact loss of each start (start_names) the tuner began "
        "from, each inside the constraint"
        + (" (projected onto Theorem 1's set)" if constraint == "theorem1" else ""),
        "skipped_starts": [{"name": m, "reason": w} for m, w in starts.skipped],
        "surrogate_loss_before": result.loss_before,
        "surrogate_loss_after": result.loss_after,
        "margins": None if result.margins is None else _lists(result.margins),
        "theorem1_ok": None if result.margins is None else bool(jnp.all(result.margins.ok)),
        # whether the 'before' gains (the paper's set 1 as published) are in Theorem 1's set
        # and certified for this problem's delta
        "paper_set1_theorem1_ok": paper_ok,
        "paper_set1_certified": paper_certified,
        "certificate": _certificate_record(result, problem),
        **_stability_record(result.gains, problem.dt, form),
        "price_of_guarantee": price,
        "metrics_before": paper_metrics,
        "metrics_after": result.metrics_after,
        "steps": result.steps,
        "best_start": result.best_start,
        "best_start_name": names[result.best_start],
        "wall_time_s": result.wall_time,
        "config": cfg.as_dict(),
    }
    if explicit_result is not None:
        summary["explicit_counterpart"] = {
            **_lists(explicit_result.gains),
            "loss_explicit": explicit_result.metrics_after["loss"],
            "loss_implicit": evaluate(
                explicit_result.gains, problem.batch, problem.dt, weights, "implicit"
            )["loss"],  # fmt: skip
            "definition": "the explicit observer tuned from the same starts (a start of this "
            "run): its loss as explicit and as implicit observer",
        }
    if log is not None:
        summary.update(robot=log.robot.name, joint_names=list(log.robot.joint_names),
                       dt=problem.dt, log=cfg.log.path)  # fmt: skip
        summary.update(log_thresholds(cfg, log, result.gains, form))
        if log.fit is not None:
            from momobs_jax import logs

            meta = {"stderr": log.fit.stderr.as_dict(), "log": cfg.log.path}
            logs.save_friction(log.fit.model, out / "friction.json", log.robot.joint_names, meta)
            summary["friction"] = "friction.json (identified on the quiet stretch)"
        elif log.friction is not None:
            summary["friction"] = cfg.log.friction
    curves = {kind: result.loss_history}
    if o["compare_fo"] and kind != "FO":
        fo = tune([mo.PAPER_GAINS[1]["FO"]], problem.batch, problem.dt, delta,
                  constraint=constraint, checkpoint=out / "checkpoint_FO.npz",
                  start_names=["K_O = 25"], **kw)  # fmt: skip
        assert fo is not None  # None only when stopped early (stop_after)
        _check_result("FO", fo, out)
        summary["first_order"] = {
            "K_before": 25.0,
            "K_after": _lists(fo.gains)["K"],
            "loss_before": fo.metrics_before["loss"],
            "loss_after": fo.metrics_after["loss"],
            "metrics_after": fo.metrics_after,
        }
        if log is not None:  # the first-order gain's own thresholds (export reads the top's)
            fo_thr = log_thresholds(cfg, log, fo.gains, "explicit")
            summary["first_order"]["thresholds"] = fo_thr["thresholds"]
            summary["first_order"]["false_alarm_rate_measured"] = fo_thr[
                "false_alarm_rate_measured"
            ]
        curves["FO"] = fo.loss_history
    _write_json(out / "gains.json", _finite_or_none(summary))
    plot_loss_history(curves, out / "loss.png")
    written = [out / "gains.json", out / "loss.png"]
    if price is not None:
        refs = {"paper set 1": summary["loss_before"]}
        if "first_order" in summary:
            refs["FO, tuned"] = summary["first_order"]["loss_after"]
        written.append(plot_price_of_guarantee(price, kind, out / "price_of_guarantee.png", refs))
    _print_summary(summary, result, kind, UNSTABLE_LOSS, cfg)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _print_summary(summary, result, kind, unstable, cfg) -> None:
    before, after = summary["loss_before"], summary["loss_after"]
    constraint = summary["constraint"]
    if summary["paper_set1_certified"] is False and constraint == "certificate":
        where = ", not certified for this problem's delta"
    elif summary["paper_set1_theorem1_ok"] is False and constraint == "theorem1":
        where = ", outside Theorem 1's set for this problem's delta"
    else:
        where = ""
    improved = after < min(result.start_losses)
    label = "tuned" if improved else "no step improved on the best start"
    guarantee = {
        "certificate": "certified on every joint",
        "theorem1": f"Theorem 1 ok: {summary['theorem1_ok']}",
        "none": "no convergence guarantee",
    }[constraint]
    if summary["euler_stable"] is not None:
        guarantee += ", Euler-stable" if all(summary["euler_stable"]) else ", NOT Euler-stable"
    print(
        f"{kind}: loss (exact) {before:.4g} ({summary['before']}{where}) -> {after:.4g} ({label}, "
        f"{guarantee}) in {result.steps} steps, {result.wall_time:.1f} s"
    )
    starts_text = ", ".join(
        f"{name} {x:.4g}" + (" (diverged: the estimate is not finite)" if x >= unstable else "")
        for name, x in zip(summary["start_names"], result.start_losses, strict=True)
    )
    print(f"{kind}: exact loss of the starts: {starts_text}")
    if "explicit_counterpart" in summary:
        e = summary["explicit_counterpart"]
        print(f"{kind}: the explicit observer tuned from the same starts: {e['loss_explicit']:.4g}"
              f" (as implicit observer: {e['loss_implicit']:.4g})")  # fmt: skip
    price = summary["price_of_guarantee"]
    if price is not None:
        d2max = max(price["d2"][0])
        parts = [f"d2 = {f * d2max:.3g}: {loss:.4g}" for f, loss in
                 zip(price["d2_fraction"][:-1], price["loss"][:-1], strict=True)]  # fmt: skip
        free = price["loss"][-1]
        print(f"{kind}: price of the guarantee (best certified loss at each bound on "
              f"|tau_e'|, N·m/s): {', '.join(parts)}; unconstrained: {free:.4g}")  # fmt: skip
        if after > 2 * free:
            levels = zip(price["d2_fraction"][:-1], price["loss"][:-1], strict=True)
            cheap = [f * d2max for f, loss in levels if loss <= 2 * free and f > 0]
            print(
                f"{kind}: note: the certified result is {after / free:.3g}x the unconstrained "
                f"loss: the guarantee for d2 = {d2max:.3g} costs that much"
                + (f"; a bound of {max(cheap):.3g} costs at most 2x" if cheap else "")
                + " (price_of_guarantee.png)"
            )
    if "first_order" in summary:
        f = summary["first_order"]
        k = ", ".join(f"{x:.3g}" for x in f["K_after"])
        print(f"FO: loss {f['loss_before']:.4g} (K_O = 25) -> {f['loss_after']:.4g} (K_O = {k})")
    if "thresholds" in summary:
        thr = ", ".join(f"{x:.3g}" for x in summary["thresholds"])
        print(f"{kind}: thresholds for a false-alarm rate {cfg.log.false_alarm_rate:g}: {thr} N·m")
