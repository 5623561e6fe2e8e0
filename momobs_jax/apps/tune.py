"""``momobs tune CONFIG.toml --out DIR``: gains tuned under the certificate (the tuning run
itself: :mod:`momobs_jax.tuning.run`); this command checks the config, the log and ``--out``
before any compute, then prints what the run did and draws ``loss.png`` and
``price_of_guarantee.png``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from momobs_jax.logs import PreparedLog
    from momobs_jax.tuning.config import TuningConfig


def register(subparsers) -> None:
    p = subparsers.add_parser("tune", help="tune observer gains under Theorem 1 (optax)")
    p.add_argument("config", type=Path, help="a TOML config (see tuning/configs/)")
    p.add_argument("--out", type=Path, required=True, help="output folder for gains.json")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--discretization", choices=("explicit", "implicit"), default=None,
                   help="override [observer] discretization (e.g. tune the implicit SOSML on a "
                   "config written for the explicit one)")  # fmt: skip
    p.add_argument("--observer", default=None, metavar="KIND",
                   help="override [observer] kind: the same problem for another observer (FO, "
                   "SOSM, SOSML, FFO, MO2, ESO, DOB, KF, KFSS or a registered one)")  # fmt: skip
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    # imported here: the command line sets XLA's flags before anything imports JAX
    from momobs_jax.tuning.config import load_config, with_discretization, with_observer
    from momobs_jax.tuning.log_problem import read_config_log
    from momobs_jax.tuning.storage import prepare_out, resume_simulator

    cfg = load_config(args.config)
    if args.observer is not None:
        cfg = with_observer(cfg, args.observer, str(args.config))
    if args.discretization is not None:
        cfg = with_discretization(cfg, args.discretization, str(args.config))
    cfg = resume_simulator(cfg, args.out)  # fails before any compute
    log = read_config_log(cfg) if cfg.log is not None else None  # the log's errors, too
    prepare_out(args.out, cfg)  # so does a bad --out; nothing is created before
    return tune_from_config(cfg, args.out, progress=not args.quiet, log=log)


def tune_from_config(
    cfg: TuningConfig, out: Path, progress: bool = True, log: PreparedLog | None = None
) -> int:
    """Run the tuning ``cfg`` describes into ``out`` (``log``: its read ``[log]``, read here
    if None), printing the problem, the starts and the summary, and drawing the figures."""
    from momobs_jax.apps.plots import plot_loss_history, plot_price_of_guarantee
    from momobs_jax.tuning.loss import UNSTABLE_LOSS
    from momobs_jax.tuning.run import plan_tuning, run_tuning

    plan = plan_tuning(cfg, log)
    kind = cfg.observer.kind
    print(f"problem: {plan.problem.description}")
    if plan.log is not None:
        print(f"log: {plan.log.report.summary()}; quiet {plan.log.ranges} s")
        for note in plan.log.notes:
            print(f"  note: {note}")
    for name, why in plan.starts.skipped:
        print(f"{kind}: start '{name}' left out: {why}")
    done = run_tuning(plan, out, progress)
    summary = done.record
    plot_loss_history(done.curves, out / "loss.png")
    written = [out / "gains.json", out / "loss.png"]
    price = summary["price_of_guarantee"]
    if price is not None:
        refs = {"paper set 1": summary["loss_before"]}
        if "first_order" in summary:
            refs["FO, tuned"] = summary["first_order"]["loss_after"]
        written.append(plot_price_of_guarantee(price, kind, out / "price_of_guarantee.png", refs))
    _print_summary(summary, done.result, kind, UNSTABLE_LOSS, cfg)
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
    if constraint == "certificate" and summary["certificate"] is None:
        guarantee = "no certificate applies to it"  # (a linear observer: Euler decides)
    if summary["euler_stable"] is not None:
        guarantee += ", Euler-stable" if all(summary["euler_stable"]) else ", NOT Euler-stable"
    region = summary.get("pole_region")
    if region is not None:
        guarantee += ", poles in the region" if region["inside"] else ", poles OUTSIDE the region"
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
