"""``momobs tune CONFIG.toml --out DIR``: a plugin of the ``momobs`` command (registered
through the ``momobs.commands`` entry point, so the library never imports this package)."""

from __future__ import annotations

import argparse
import json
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


def run(args: argparse.Namespace) -> int:
    from tuning.config import load_config

    cfg = load_config(args.config)  # fails before any compute
    out = args.out
    if out.exists() and not out.is_dir():
        raise SystemExit(f"--out {out} exists and is not a folder; choose another path")
    out.mkdir(parents=True, exist_ok=True)
    return tune_from_config(cfg, out, progress=not args.quiet)


def build_problem(cfg):
    from tuning.config import ROBOT_KEYS
    from tuning.problems import arm7_problem, point_mass_problem

    robot = cfg["problem"]["robot"]
    kwargs = {k: v for k, v in cfg["problem"].items() if k in ROBOT_KEYS[robot] and v is not None}
    return point_mass_problem(**kwargs) if robot == "point_mass" else arm7_problem(**kwargs)


def tune_from_config(cfg: dict, out: Path, progress: bool = True) -> int:
    import jax.numpy as jnp

    import momobs_jax as mo
    from momobs_jax.plots import plot_loss_history
    from tuning.loss import LossWeights
    from tuning.optimize import tune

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
    result = tune(starts, problem.batch, problem.dt, delta, **kw)
    summary = {
        "observer": kind,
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
        "config": cfg,
    }
    curves = {kind: result.loss_history}
    if cfg["observer"]["compare_fo"] and kind != "FO":
        fo = tune([mo.PAPER_GAINS[1]["FO"]], problem.batch, problem.dt, delta, **kw)
        summary["first_order"] = {
            "K_before": 25.0,
            "K_after": _lists(fo.gains)["K"],
            "loss_before": fo.metrics_before["loss"],
            "loss_after": fo.metrics_after["loss"],
            "metrics_after": fo.metrics_after,
        }
        curves["FO"] = fo.loss_history
    (out / "gains.json").write_text(json.dumps(summary, indent=2) + "\n")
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
