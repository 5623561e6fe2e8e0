"""A tuning run from a checked config (what ``momobs tune`` runs): the problem and the starts
(:func:`plan_tuning`), then the tuning itself (:func:`run_tuning`): the explicit observer's
tuned gains as a start of the implicit one, the main tune, the price of the guarantee, the
tuned first-order observer for comparison, and the summary record, written to
``gains.json`` (:func:`momobs_jax.gains_file.write_gains`). Nothing is printed or plotted
here: the command (:mod:`momobs_jax.apps.tune`) does that from the result.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax.gains_file import FORMAT, write_gains
from momobs_jax.logs import PreparedLog, save_friction
from momobs_jax.observers.gains import PAPER_GAINS
from momobs_jax.observers.poles import continuous_poles, discrete_poles, in_region, pole_margins
from momobs_jax.observers.registry import spec_named
from momobs_jax.observers.stability import discrete_stability
from momobs_jax.theory.certify import certify
from momobs_jax.theory.theorem1 import Delta, theorem1
from momobs_jax.tuning.config import ConfigError, TuningConfig
from momobs_jax.tuning.feasible import check
from momobs_jax.tuning.log_problem import log_problem, log_thresholds, read_config_log
from momobs_jax.tuning.loss import LossWeights, evaluate
from momobs_jax.tuning.optimize import TuneResult, tune
from momobs_jax.tuning.price import price_of_guarantee
from momobs_jax.tuning.problems import point_mass_problem, robot_problem
from momobs_jax.tuning.starts import Starts, choose_starts, reference_gains


def _lists(tree) -> dict:
    return {
        k: np.atleast_1d(np.asarray(v, dtype=float)).tolist() for k, v in tree._asdict().items()
    }


def build_problem(cfg: TuningConfig, log: PreparedLog | None = None):
    """The batch a checked config describes: the point mass's random bumps, the robot's
    named scenarios (those of studies) x noise seeds, or a log's quiet stretch with
    synthetic contacts (``[log]``; ``log``: its :func:`read_config_log`, read if None)."""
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


def _check_result(kind: str, result, out: Path) -> None:
    """Refuse to write gains that are not finite and > 0, or a loss that is not finite."""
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
    if form != "explicit":
        return {"euler_stable": None}
    s = discrete_stability(gains, dt)
    ok = np.broadcast_to(np.asarray(s.ok), np.shape(gains[0])).tolist()
    radius = np.atleast_1d(np.asarray(s.radius, float)).tolist()
    return {"euler_stable": ok, "euler_spectral_radius": radius}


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


class TuningPlan(NamedTuple):
    """What a run tunes, before any tuning (:func:`plan_tuning`).

    Attributes:
      cfg: the checked config.
      problem: the batch (:func:`build_problem`): ``.batch``, ``.dt``, ``.n``,
        ``.description``.
      log: the read ``[log]`` (:func:`~momobs_jax.tuning.log_problem.read_config_log`), or
        None.
      delta: Theorem 1's bounds, per joint (``[delta]`` with the problem's ``d2``).
      weights: the loss's weights (``[loss]``).
      starts: the starts inside the constraint, and those left out with why.
    """

    cfg: TuningConfig
    problem: Any
    log: PreparedLog | None
    delta: Delta
    weights: LossWeights
    starts: Starts


class TuningRun(NamedTuple):
    """A finished run (:func:`run_tuning`).

    Attributes:
      record: ``gains.json``'s record, as written (before non-finite numbers became null).
      result: the main tune's :class:`~momobs_jax.tuning.optimize.TuneResult`.
      curves: the exact-loss history of each observer tuned, by name (the main one, and
        ``"FO"`` with ``compare_fo``).
    """

    record: dict
    result: TuneResult
    curves: dict[str, Any]


def plan_tuning(cfg: TuningConfig, log: PreparedLog | None = None) -> TuningPlan:
    """The problem a checked config describes (``log``: its read ``[log]``, read here if
    None) and the starts the tuner begins from (:func:`~momobs_jax.tuning.starts.
    choose_starts`)."""
    if cfg.log is not None and log is None:
        log = read_config_log(cfg)
    problem = build_problem(cfg, log)
    d = cfg["delta"]
    n = problem.n
    joint = lambda x: jnp.broadcast_to(jnp.asarray(x, float), (n,))  # noqa: E731
    delta = Delta(joint(d["d1"]), joint(problem.delta.d2), joint(d["d3"]), joint(d["d4"]))
    weights = LossWeights(
        cfg["loss"]["noise_weight"], cfg["loss"]["delay_weight"], cfg["loss"]["threshold"]
    )
    o = cfg["observer"]
    constraint = o["constraint"]
    try:
        starts = choose_starts(o["kind"], delta, problem.dt, n, constraint, o["discretization"],
                               o["safety"], problem.batch, weights,
                               region=cfg.observer.pole_region)  # fmt: skip
    except ValueError as err:
        raise ConfigError(f"[observer] constraint = {constraint!r}: {err}") from None
    return TuningPlan(cfg, problem, log, delta, weights, starts)


def _pole_record(gains, dt: float, region) -> dict:
    """The region and where the tuned gains' poles are in it (per joint, continuous)."""
    poles = discrete_poles(gains, dt)
    margins = pole_margins(poles, dt, region)
    s = continuous_poles(poles, dt)
    return {
        "decay_min_per_s": region.decay,
        "damping_min": region.damping,
        "bandwidth_max_rad_s": None if np.isinf(region.bandwidth) else region.bandwidth,
        "inside": bool(np.all(in_region(gains, dt, region))),
        "poles_s": [[[float(x.real), float(x.imag)] for x in row] for row in np.atleast_2d(s)],
        "margins": {
            k: [float(x) if np.isfinite(x) else None for x in np.atleast_1d(v)]
            for k, v in margins.items()
        },  # fmt: skip
        "definition": "poles_s: per joint, the continuous poles s = ln(z)/dt [re, im] of the "
        "error map's eigenvalues z; margins >= 0 inside (decay 1/s, damping, bandwidth rad/s; "
        "null: no limit)",
    }


def run_tuning(plan: TuningPlan, out: Path, progress: bool = True) -> TuningRun:
    """Tune ``plan`` with its checkpoints in ``out`` (a run stopped part-way resumes from
    them) and write ``out/gains.json`` (and ``friction.json`` for an identified friction).

    Raises:
      ConfigError: a tune that gave non-finite or non-positive gains, or a non-finite loss
        (nothing is written then).
    """
    cfg, problem, log, delta, weights = plan.cfg, plan.problem, plan.log, plan.delta, plan.weights
    o = cfg["observer"]
    kind, form, constraint = o["kind"], o["discretization"], o["constraint"]
    n = problem.n
    paper_name, paper = reference_gains(kind, n, problem.dt)
    opt = cfg["optimizer"]
    region = cfg.observer.pole_region
    kw = dict(
        weights=weights,
        pole_region=region,
        steps=opt["steps"],
        learning_rate=opt["learning_rate"],
        patience=opt["patience"],
        smoothing=opt["smoothing"],
        progress=progress,
    )
    starts = plan.starts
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
        paper_ok = bool(jnp.all(theorem1(paper, delta).ok))
        paper_certified = bool(np.all(certify(paper, delta).ok))
    price = None
    if spec_named(kind).appendix is not None and constraint == "certificate" and o["price_levels"]:
        steps = o["price_steps"] or max(opt["steps"] // 3, 10)
        points = price_of_guarantee(
            kind, problem.batch, problem.dt, delta, result, o["price_levels"], steps=steps,
            safety=o["safety"], checkpoint=lambda name: out / f"checkpoint_{kind}_{name}.npz",
            discretization=form, **{k: v for k, v in kw.items() if k != "steps"},
        )  # fmt: skip
        price = _price_record(points)
    summary = {
        "format": FORMAT,
        "observer": kind,
        "discretization": form,
        "constraint": constraint,
        "pole_region": None if region is None else _pole_record(result.gains, problem.dt, region),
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
    if log is not None and cfg.log is not None:  # (a log is read from [log])
        summary.update(robot=log.robot.name, joint_names=list(log.robot.joint_names),
                       dt=problem.dt, log=cfg.log.path)  # fmt: skip
        summary.update(log_thresholds(cfg, log, result.gains, form))
        if log.fit is not None:
            meta = {"stderr": log.fit.stderr.as_dict(), "log": cfg.log.path}
            save_friction(log.fit.model, out / "friction.json", log.robot.joint_names, meta)
            summary["friction"] = "friction.json (identified on the quiet stretch)"
        elif log.friction is not None:
            summary["friction"] = cfg.log.friction
    curves = {kind: result.loss_history}
    if o["compare_fo"] and kind != "FO":
        fo_starts, fo_names = [PAPER_GAINS[1]["FO"]], ["K_O = 25"]
        if region is not None:  # the same pole region: the FO's starts inside it
            own = choose_starts("FO", delta, problem.dt, n, constraint, "explicit",
                                batch=problem.batch, weights=weights, region=region)  # fmt: skip
            fo_starts, fo_names = own.gains, own.names
        fo = tune(fo_starts, problem.batch, problem.dt, delta, constraint=constraint,
                  checkpoint=out / "checkpoint_FO.npz", start_names=fo_names, **kw)  # fmt: skip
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
    write_gains(out / "gains.json", summary)
    return TuningRun(summary, result, curves)
