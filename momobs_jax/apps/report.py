"""The main job's report: the demo study turned into plots, markdown and JSON."""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from momobs_jax import metrics
from momobs_jax.apps import plots
from momobs_jax.observers.rollout import observe
from momobs_jax.sim.simulate import default_controller
from momobs_jax.studies.runner import (
    StudyResult,
    _plan,
    discretization_of,
    seed_keys,
    simulate_seed,
)


def finite_or_none(x):
    """A float for JSON, ``None`` where it is infinite or NaN (never reached, undefined)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _sel(result: StudyResult, gain_set: str, scenario: str, metric: str) -> np.ndarray:
    """``(seeds, joints)`` of one metric, nominal observer model."""
    return result.sel(gain_set=gain_set, scenario=scenario, perturbation=0.0, metric=metric)


def build_report(cfg: dict, result: StudyResult, out: Path, margin: float = 1.5) -> dict:
    """Figures and numbers of the demo study (scenarios ``free``, ``impact``,
    ``impact_contact``); writes ``report.md``, ``report.json`` and PNGs to ``out``."""
    c = result.coords
    th = cfg["study"]["thresholds"][0]
    gains = c["gain_set"]
    joints = c["joint"]
    thr = np.linspace(0.05, 6.0, 120)
    report: dict = {"seeds": len(c["seed"]), "threshold_Nm": th, "observers": {}}
    noise, delays, roc_curves = {}, {}, {}
    for g in gains:

        def imp(m, g=g):
            return _sel(result, g, "impact", m)

        def contact(m, g=g):
            return _sel(result, g, "impact_contact", m)

        free_qmax = _sel(result, g, "free", "quiet_max")  # (runs, joints)
        calibrated = margin * free_qmax.max(axis=0)  # per joint: noise floor x margin
        delay = imp(f"delay@{th:g}").min(axis=1)  # first joint to detect
        detected_cal = (imp("event_max") > calibrated).any(axis=1)
        alarms = (free_qmax > th).any(axis=1)
        fpr, tpr = metrics.roc(
            jnp.asarray(free_qmax.max(axis=1)), jnp.asarray(imp("event_max").max(axis=1)), thr
        )
        roc_curves[g] = (np.asarray(fpr), np.asarray(tpr))
        noise_std = _sel(result, g, "free", "noise_std")
        noise[g] = noise_std.max(axis=1)
        delays[g] = 1e3 * delay
        first = imp(f"first@{th:g}")
        isolated = first.argmax(axis=1)[first.max(axis=1) > 0]
        report["observers"][g] = {
            "noise_std_Nm_mean_per_joint": [finite_or_none(x) for x in noise_std.mean(axis=0)],
            "calibrated_threshold_Nm_per_joint": [finite_or_none(x) for x in calibrated],
            "false_positive_runs_at_threshold": finite_or_none(alarms.mean()),
            "impact_detected_at_threshold": finite_or_none(np.isfinite(delay).mean()),
            "impact_detection_delay_ms_median": finite_or_none(np.median(1e3 * delay))
            if np.isfinite(delay).any()
            else None,
            "impact_detected_at_calibrated_thresholds": finite_or_none(detected_cal.mean()),
            "first_joint_to_detect_counts": {
                joints[j]: int((isolated == j).sum()) for j in set(isolated.tolist())
            },
            "contact_rmse_Nm_mean_per_joint": [
                finite_or_none(x) for x in contact("rmse").mean(axis=0)
            ],
            "contact_peak_error_Nm_mean_per_joint": [
                finite_or_none(x) for x in contact("peak_error").mean(axis=0)
            ],
            "lag_ms_mean_per_joint": [finite_or_none(1e3 * x) for x in contact("lag").mean(axis=0)],
        }
    figs = {
        "noise": plots.plot_distributions(
            noise, out / "noise.png", "estimate-noise std, worst joint [N·m]", "contact-free runs"
        ),
        "delay": plots.plot_distributions(
            delays, out / "delay.png", f"impact detection delay at {th:g} N·m [ms]", "impact runs"
        ),
        "roc": plots.plot_roc(roc_curves, out / "roc.png", "impact detection, any joint"),
        "estimates": _plot_one_seed(cfg, out / "estimates.png"),
    }
    report["figures"] = {k: v.name for k, v in figs.items()}
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(_markdown(report, joints))
    return report


def _plot_one_seed(cfg: dict, path: Path) -> Path:
    """Seed 0 of the impact + contact scenario, every observer, the three most loaded joints."""
    plan = _plan(cfg)
    names = [s.name for s in plan.scenarios]
    scenario = plan.scenarios[names.index("impact_contact")]
    key = seed_keys(cfg["study"], 0, 1)[0]
    controller = default_controller(scenario.plant)
    traj, inputs = simulate_seed(scenario, plan.observers[0], controller, key)
    estimates = {
        name: np.asarray(
            observe(
                cfg["gains"][name], inputs, plan.robot.dt,
                discretization=discretization_of(cfg, name),
            ).tau_ext
        )
        for name in cfg["gains"]
    }  # fmt: skip
    truth = np.asarray(traj.tau_ext)
    t = np.asarray(traj.t)
    impact = (t > 0.4) & (t < 0.6)
    joints = sorted(np.argsort(np.abs(truth[impact]).max(axis=0))[-3:].tolist())  # hit hardest
    return plots.plot_estimates(
        np.asarray(traj.t),
        truth,
        estimates,
        joints,
        path,
        "arm7: impact at 0.45 s, contact from 0.7 s (seed 0)",
    )


def _markdown(report: dict, joints) -> str:
    th = report["threshold_Nm"]
    lines = [
        "# momobs demo: arm7, impact and sustained contact",
        "",
        f"{report['seeds']} noise seeds per scenario, velocity noise 50 nW at 1 kHz. Figures: "
        + ", ".join(f"[{k}]({v})" for k, v in report["figures"].items())
        + ".",
        "",
        f"| observer | noise std (mean of joints) [N·m] | false-positive runs at {th:g} N·m "
        f"| impacts detected at {th:g} N·m | median delay [ms] "
        "| detected at calibrated thresholds | contact RMSE (mean of joints) [N·m] |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, o in report["observers"].items():
        noise = np.mean([x for x in o["noise_std_Nm_mean_per_joint"] if x is not None])
        rmse = np.mean([x for x in o["contact_rmse_Nm_mean_per_joint"] if x is not None])
        delay = o["impact_detection_delay_ms_median"]
        lines.append(
            f"| {name} | {noise:.4f} | {o['false_positive_runs_at_threshold']:.3f} | "
            f"{o['impact_detected_at_threshold']:.3f} | "
            f"{'-' if delay is None else f'{delay:.1f}'} | "
            f"{o['impact_detected_at_calibrated_thresholds']:.3f} | {rmse:.3f} |"
        )
    lines += [
        "",
        "Calibrated thresholds (1.5 x the largest |estimate| of any contact-free run), "
        "per joint [N·m]:",
        "",
    ]
    lines.append("| observer | " + " | ".join(joints) + " |")
    lines.append("|---|" + "---|" * len(joints))
    for name, o in report["observers"].items():
        lines.append(
            f"| {name} | "
            + " | ".join(f"{x:.3f}" for x in o["calibrated_threshold_Nm_per_joint"])
            + " |"
        )
    lines += [
        "",
        "Full numbers: `report.json`; every run's metrics: `study/results.npz` "
        "(dimensions in `study/manifest.json`).",
        "",
    ]
    return "\n".join(lines)
