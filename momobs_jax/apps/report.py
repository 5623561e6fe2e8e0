"""The main job's report: the demo study turned into plots, markdown and JSON."""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from momobs_jax import metrics
from momobs_jax.apps import plots
from momobs_jax.studies.config import StudyConfig
from momobs_jax.studies.metrics import MetricKey
from momobs_jax.studies.results import StudyResult
from momobs_jax.studies.runner import simulate_run


def finite_or_none(x):
    """A float for JSON, ``None`` where it is infinite or NaN (never reached, undefined)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _sel(result: StudyResult, gain_set: str, scenario: str, metric) -> np.ndarray:
    """``(seeds, joints)`` of one metric, nominal observer model."""
    return result.sel(gain_set=gain_set, scenario=scenario, perturbation=0.0, metric=metric)


def build_report(cfg: StudyConfig, result: StudyResult, out: Path, margin: float = 1.5) -> dict:
    """Figures and numbers of the demo study (scenarios ``free``, ``impact``,
    ``impact_contact``); writes ``report.md``, ``report.json`` and PNGs to ``out``."""
    c = result.coords
    th = cfg.study.thresholds[0]
    gains = c["gain_set"]
    joints = c["joint"]
    thr = np.linspace(0.05, 6.0, 120)
    report: dict = {
        "robot": Path(cfg.study.robot).stem,
        "seeds": len(c["seed"]),
        "threshold_Nm": th,
        "noise_power": cfg.study.noise_power,
        "observers": {},
    }
    noise, delays, roc_curves = {}, {}, {}
    for g in gains:

        def imp(m, g=g):
            return _sel(result, g, "impact", m)

        def contact(m, g=g):
            return _sel(result, g, "impact_contact", m)

        free_qmax = _sel(result, g, "free", "quiet_max")  # (runs, joints)
        calibrated = margin * free_qmax.max(axis=0)  # per joint: noise floor x margin
        delay = imp(MetricKey("delay", th)).min(axis=1)  # first joint to detect
        detected_cal = (imp("event_max") > calibrated).any(axis=1)
        alarms = (free_qmax > th).any(axis=1)
        fpr, tpr = metrics.roc(
            jnp.asarray(free_qmax.max(axis=1)), jnp.asarray(imp("event_max").max(axis=1)), thr
        )
        roc_curves[g] = (np.asarray(fpr), np.asarray(tpr))
        noise_std = _sel(result, g, "free", "noise_std")
        noise[g] = noise_std.max(axis=1)
        delays[g] = 1e3 * delay
        first = imp(MetricKey("first", th))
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
    }
    png, report["contact"] = _plot_one_seed(cfg, out / "estimates.png")
    figs["estimates"] = png
    report["figures"] = {k: v.name for k, v in figs.items()}
    report["conclusion"] = conclusion(report)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(_markdown(report, joints))
    return report


def contact_timeline(run, level: float = 0.1) -> dict:
    """When the impact and the contact happen in one run, from its ground truth: the
    impact's window (from the scenario), the first sample where a contact torque
    (``tau_contact``) exceeds ``level`` N·m, and, from there to the end, the samples where
    the contact lets go (every joint below ``level``) and the sign flips of the most
    loaded joint's contact torque (a bouncing contact has many of both)."""
    t = np.asarray(run.trajectory.t)
    contact = np.asarray(run.trajectory.tau_contact)
    mag = np.abs(contact).max(axis=1)
    press = run.scenario.press
    after = t >= (press[0] if press is not None else 0.0)
    touching = np.flatnonzero(after & (mag > level))
    out = {
        "impact_s": None if run.scenario.impact is None else float(run.scenario.impact[0]),
        "press_start_s": None if press is None else float(press[0]),
        "press_ramp_end_s": None if press is None else float(press[1]),
        "contact_start_s": None if touching.size == 0 else float(t[touching[0]]),
        "contact_gaps": 0,
        "contact_sign_flips": 0,
        "contact_peak_Nm": float(mag.max()),
    }
    if touching.size:
        held = slice(int(touching[0]), None)
        j = int(np.argmax(np.abs(contact[held]).max(axis=0)))
        x = contact[held, j]
        out["contact_gaps"] = int((mag[held] <= level).sum())
        out["contact_sign_flips"] = int((np.sign(x[1:]) * np.sign(x[:-1]) < 0).sum())
        out["contact_joint"] = j
    return out


def _plot_one_seed(cfg: StudyConfig, path: Path):
    """Seed 0 of the impact + contact scenario, every observer, the three most loaded
    joints; the title's times are read from the run (:func:`contact_timeline`)."""
    run = simulate_run(cfg, "impact_contact", seed=0)
    truth = np.asarray(run.trajectory.tau_ext)
    t = np.asarray(run.trajectory.t)
    timeline = contact_timeline(run)
    joints = sorted(np.argsort(np.abs(truth[t > 0.2]).max(axis=0))[-3:].tolist())
    parts = []
    if timeline["impact_s"] is not None:
        parts.append(f"impact at {timeline['impact_s']:.2f} s")
    if timeline["contact_start_s"] is not None:
        parts.append(
            f"press from {timeline['press_start_s']:.2f} s, in contact from "
            f"{timeline['contact_start_s']:.3f} s"
        )
    title = f"{run.robot.name}: " + ", ".join(parts) + " (seed 0)"
    png = plots.plot_estimates(t, truth, run.estimates, joints, path, title)
    return png, timeline


def _row(o: dict) -> dict:
    """The numbers of one observer's table row (the conclusion quotes the same ones)."""
    noise = [x for x in o["noise_std_Nm_mean_per_joint"] if x is not None]
    rmse = [x for x in o["contact_rmse_Nm_mean_per_joint"] if x is not None]
    return {
        "noise": float(np.mean(noise)) if noise else None,
        "rmse": float(np.mean(rmse)) if rmse else None,
        "delay": o["impact_detection_delay_ms_median"],
        "detected": o["impact_detected_at_threshold"],
        "detected_cal": o["impact_detected_at_calibrated_thresholds"],
    }


def _f(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def conclusion(report: dict) -> dict:
    """What the run found about the first-order observer against the sliding-mode ones:
    who detects the impact first at the threshold and by how many ms, at what noise cost,
    and who tracks the sustained contact closest; sentences and the numbers they quote."""
    th = report["threshold_Nm"]
    rows = {name: _row(o) for name, o in report["observers"].items()}

    def speed(name):  # detected in more runs first, then the shorter median delay
        r = rows[name]
        return (-(r["detected"] or 0.0), r["delay"] if r["delay"] is not None else np.inf)

    order = sorted(rows, key=speed)
    first, rest = order[0], order[1:]
    sentences = []
    r1 = rows[first]
    if r1["delay"] is None:
        sentences.append(
            f"No observer crosses {th:g} N·m after the impact; at the calibrated thresholds "
            + ", ".join(f"{n} detects {_f(r['detected_cal'], '.0%')}" for n, r in rows.items())
            + " of the impacts."
        )
    else:
        text = (
            f"{first} detects the impact first at {th:g} N·m: median delay "
            f"{_f(r1['delay'], '.1f')} ms, in {_f(r1['detected'], '.0%')} of the runs"
        )
        for name in rest:
            r = rows[name]
            if r["delay"] is None or not r["detected"]:
                text += f"; {name} never reaches {th:g} N·m"
            else:
                text += (
                    f"; {name} {r['delay'] - r1['delay']:.1f} ms later (median "
                    f"{_f(r['delay'], '.1f')} ms, {_f(r['detected'], '.0%')} of the runs)"
                )
        sentences.append(text + ".")
    quietest = min(rows, key=lambda n: rows[n]["noise"] if rows[n]["noise"] is not None else np.inf)
    q = rows[quietest]["noise"]
    noise_text = (
        f"Noise cost (estimate-noise std, mean of joints, contact-free runs): {quietest} is the "
        f"quietest ({_f(q, '.4f')} N·m)"
    )
    for name in rows:
        if name != quietest and rows[name]["noise"] is not None and q:
            noise_text += (
                f", {name} {_f(rows[name]['noise'], '.4f')} N·m ({rows[name]['noise'] / q:.1f}x)"
            )
    sentences.append(noise_text + ".")
    closest = min(rows, key=lambda n: rows[n]["rmse"] if rows[n]["rmse"] is not None else np.inf)
    sentences.append(
        f"In the sustained contact {closest} tracks closest (RMSE "
        f"{_f(rows[closest]['rmse'], '.3f')} N·m, mean of joints)"
        + "".join(f", {n} {_f(r['rmse'], '.3f')} N·m" for n, r in rows.items() if n != closest)
        + "."
    )
    return {
        "first_to_detect": first if r1["delay"] is not None else None,
        "quietest": quietest,
        "closest_contact_tracking": closest,
        "numbers": rows,
        "text": " ".join(sentences),
    }


def _contact_text(c: dict) -> str:
    if c["contact_start_s"] is None:
        return "Seed 0 of the impact + contact scenario never touched the sphere."
    return (
        f"Seed 0 of the impact + contact scenario: impact at {c['impact_s']:.2f} s; the press "
        f"starts at {c['press_start_s']:.2f} s (force ramp until {c['press_ramp_end_s']:.2f} "
        f"s) and the contact from {c['contact_start_s']:.3f} s on, peak "
        f"{c['contact_peak_Nm']:.1f} N·m, with {c['contact_gaps']} samples out of contact "
        f"and {c['contact_sign_flips']} sign flips of the most loaded joint's contact torque "
        "after it began."
    )


def _markdown(report: dict, joints) -> str:
    th = report["threshold_Nm"]
    lines = [
        f"# momobs demo: {report['robot']}, impact and sustained contact",
        "",
        f"{report['seeds']} noise seeds per scenario, velocity-noise power "
        f"{report['noise_power']:g} per sample. Figures: "
        + ", ".join(f"[{k}]({v})" for k, v in report["figures"].items())
        + ".",
        "",
        "**Conclusion.** " + report["conclusion"]["text"],
        "",
        _contact_text(report["contact"]),
        "",
        f"| observer | noise std (mean of joints) [N·m] | false-positive runs at {th:g} N·m "
        f"| impacts detected at {th:g} N·m | median delay [ms] "
        "| detected at calibrated thresholds | contact RMSE (mean of joints) [N·m] |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, o in report["observers"].items():
        r = _row(o)
        lines.append(
            f"| {name} | {_f(r['noise'], '.4f')} | {o['false_positive_runs_at_threshold']:.3f} | "
            f"{o['impact_detected_at_threshold']:.3f} | {_f(r['delay'], '.1f')} | "
            f"{o['impact_detected_at_calibrated_thresholds']:.3f} | {_f(r['rmse'], '.3f')} |"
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
