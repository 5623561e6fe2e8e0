"""``momobs tune CONFIG.toml --out DIR``: a plugin of the ``momobs`` command (registered
through the ``momobs.commands`` entry point, so the library never imports this package)."""

from __future__ import annotations

import argparse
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
    p.set_defaults(handler=run)


def _lists(tree) -> dict:
    return {
        k: np.atleast_1d(np.asarray(v, dtype=float)).tolist() for k, v in tree._asdict().items()
    }


FORMAT = "momobs-tune/1"


def _config_hash(cfg) -> str:
    return hashlib.sha256(json.dumps(cfg.as_dict(), sort_keys=True).encode()).hexdigest()[:16]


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
        if not isinstance(old, dict) or old.get("config_hash") != this["config_hash"]:
            raise ConfigError(
                f"{out} holds another tuning run (config {old.get('config_hash')}, this one "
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
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    tmp.replace(path)


def run(args: argparse.Namespace) -> int:
    from momobs_jax.tuning.config import load_config

    cfg = load_config(args.config)  # fails before any compute
    prepare_out(args.out, cfg)  # so does a bad --out; nothing is created before
    return tune_from_config(cfg, args.out, progress=not args.quiet)


def build_problem(cfg):
    """The batch a checked config describes: the point mass's random bumps, or the robot's
    named scenarios (those of studies) x noise seeds."""
    from momobs_jax.tuning.problems import point_mass_problem, robot_problem

    p = cfg.problem
    if p.robot == "point_mass":
        keys = ("mass", "duration", "lipschitz", "noise_power", "seeds", "scenarios", "settle",
                "bumps", "seed")  # fmt: skip
        kwargs = {k: p[k] for k in keys if p[k] is not None}
        return point_mass_problem(**kwargs)
    keys = ("duration", "noise_power", "seeds", "settle", "inertia_error", "seed")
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


def tune_from_config(cfg, out: Path, progress: bool = True) -> int:
    import jax.numpy as jnp

    import momobs_jax as mo
    from momobs_jax.apps.plots import plot_loss_history
    from momobs_jax.theory.stability import warn_unstable
    from momobs_jax.tuning.loss import LossWeights
    from momobs_jax.tuning.optimize import tune

    problem = build_problem(cfg)
    print(f"problem: {problem.description}")
    d = cfg["delta"]
    delta = mo.Delta(d["d1"], problem.delta.d2, d["d3"], d["d4"])
    weights = LossWeights(
        cfg["loss"]["noise_weight"], cfg["loss"]["delay_weight"], cfg["loss"]["threshold"]
    )
    kind = cfg["observer"]["kind"]
    paper = mo.PAPER_GAINS[1][kind]
    starts = [paper]
    if kind != "FO":
        starts += [
            mo.min_feasible_gains(delta, s, sosm=kind == "SOSM") for s in cfg["observer"]["safety"]
        ]
    opt = cfg["optimizer"]
    kw = dict(
        weights=weights,
        steps=opt["steps"],
        learning_rate=opt["learning_rate"],
        patience=opt["patience"],
        smoothing=opt["smoothing"],
        progress=progress,
    )
    form = cfg["observer"]["discretization"]
    if form == "explicit":  # eager checks before anything is traced (backward Euler is stable)
        for g in starts:
            warn_unstable(g, problem.dt)
    checkpoint = out / f"checkpoint_{kind}.npz"
    result = tune(starts, problem.batch, problem.dt, delta, checkpoint=checkpoint,
                  discretization=form, **kw)  # fmt: skip
    _check_result(kind, result, out)
    if form == "explicit":
        warn_unstable(result.gains, problem.dt)
    summary = {
        "observer": kind,
        "discretization": form,
        "theorem1_form": "consistent",
        "problem": problem.description,
        "joints": problem.n,
        **_lists(result.gains),
        "delta": _lists(result.delta),
        "loss_before": result.metrics_before["loss"],
        "loss_after": result.metrics_after["loss"],
        "loss_definition": "exact observer (no smoothing): tracking MSE after settling + "
        "noise_weight * mean square in contact-free windows + delay_weight * detection term, "
        "summed over joints; 'before' = the paper's set 1 as published",
        "start_losses": result.start_losses,
        "start_losses_definition": "exact loss of each start projected onto Theorem 1's "
        "set: [paper set 1 projected, smallest feasible gains x each safety factor]",
        "surrogate_loss_before": result.loss_before,
        "surrogate_loss_after": result.loss_after,
        "margins": None if result.margins is None else _lists(result.margins),
        "theorem1_ok": None if result.margins is None else bool(jnp.all(result.margins.ok)),
        "metrics_before": result.metrics_before,
        "metrics_after": result.metrics_after,
        "steps": result.steps,
        "best_start": result.best_start,
        "wall_time_s": result.wall_time,
        "config": cfg.as_dict(),
    }
    curves = {kind: result.loss_history}
    if cfg["observer"]["compare_fo"] and kind != "FO":
        fo = tune([mo.PAPER_GAINS[1]["FO"]], problem.batch, problem.dt, delta,
                  checkpoint=out / "checkpoint_FO.npz", **kw)  # fmt: skip
        _check_result("FO", fo, out)
        summary["first_order"] = {
            "K_before": 25.0,
            "K_after": _lists(fo.gains)["K"],
            "loss_before": fo.metrics_before["loss"],
            "loss_after": fo.metrics_after["loss"],
            "metrics_after": fo.metrics_after,
        }
        curves["FO"] = fo.loss_history
    _write_json(out / "gains.json", _finite_or_none(summary))
    plot_loss_history(curves, out / "loss.png")
    before, after = summary["loss_before"], summary["loss_after"]
    print(
        f"{kind}: loss (exact) {before:.4g} (paper set 1) -> {after:.4g} (tuned) in "
        f"{result.steps} steps, {result.wall_time:.1f} s; Theorem 1 ok: {summary['theorem1_ok']}"
    )
    starts_text = ", ".join(f"{x:.4g}" for x in result.start_losses)
    print(f"{kind}: exact loss of the feasible (projected) starts: {starts_text}")
    if "first_order" in summary:
        f = summary["first_order"]
        k = ", ".join(f"{x:.3g}" for x in f["K_after"])
        print(f"FO: loss {f['loss_before']:.4g} (K_O = 25) -> {f['loss_after']:.4g} (K_O = {k})")
    print(f"wrote {out / 'gains.json'} and {out / 'loss.png'}")
    return 0
