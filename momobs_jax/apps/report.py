"""The main job's report: the demo study turned into plots, markdown and JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from momobs_jax import _atomic, metrics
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


def _events(cfg: StudyConfig) -> list[str]:
    """The scenarios detection is measured on: the study's impacts (``type = "impact"``), in
    config order (the demo lists the hard one, a light touch, last)."""
    return [sc.name for sc in cfg.scenarios if sc.type == "impact"]


def build_report(cfg: StudyConfig, result: StudyResult, out: Path) -> dict:
    """Figures and numbers of the demo study (scenarios ``free``, the impacts, and
    ``impact_contact``); writes ``report.md``, ``report.json`` and PNGs to ``out``.

    The observers are compared at *equal false-alarm rates*: per observer and joint, the
    threshold is calibrated on the contact-free runs (:func:`momobs_jax.metrics.
    operating_characteristic`, from the study's grid of thresholds), and each impact's
    detection delay and rate are read at those thresholds; the paper's fixed threshold
    (the first of ``[study] thresholds``) is reported beside."""
    c = result.coords
    th = cfg.study.thresholds[0]
    grid = np.asarray(sorted(cfg.study.thresholds), float)
    gains = c["gain_set"]
    joints = c["joint"]
    events = _events(cfg)
    runs = len(c["seed"])
    levels = np.concatenate([[0.0], np.geomspace(1.0 / runs, 0.1, 8)])
    report: dict = {
        "robot": Path(cfg.study.robot).stem,
        "seeds": runs,
        "threshold_Nm": th,
        "threshold_grid_Nm": grid.tolist(),
        "noise_power": cfg.study.noise_power,
        "events": {
            sc.name: {"peak_N": sc.peak, "duration_s": sc.duration}
            for sc in cfg.scenarios
            if sc.name in events
        },  # fmt: skip
        "observers": {},
    }
    noise: dict = {}
    curves: dict = {e: {} for e in events}
    ms = lambda x: [finite_or_none(1e3 * v) for v in x]  # noqa: E731
    for g in gains:

        def contact(m, g=g):
            return _sel(result, g, "impact_contact", m)

        free_qmax = _sel(result, g, "free", "quiet_max")  # (runs, joints)
        noise_std = _sel(result, g, "free", "noise_std")
        noise[g] = noise_std.max(axis=1)
        per_event = {}
        for e in events:
            delays = np.stack([_sel(result, g, e, MetricKey("delay", float(x))) for x in grid],
                              axis=-1)  # fmt: skip
            op = metrics.operating_characteristic(free_qmax, delays, grid, levels)
            curves[e][g] = op
            delay = _sel(result, g, e, MetricKey("delay", th)).min(axis=1)  # first joint
            first = _sel(result, g, e, MetricKey("first", th))
            isolated = first.argmax(axis=1)[first.max(axis=1) > 0]
            per_event[e] = {
                "calibrated": {
                    "threshold_Nm_per_joint": op.thresholds[0].tolist(),
                    "false_alarm_rate": float(op.false_alarm_rate[0]),
                    "detection_rate": float(op.detection_rate[0]),
                    "delay_ms_median": finite_or_none(1e3 * op.delay_median[0]),
                    "delay_ms_p90": finite_or_none(1e3 * op.delay_p90[0]),
                },
                "operating_characteristic": {
                    "level": op.level.tolist(),
                    "false_alarm_rate": op.false_alarm_rate.tolist(),
                    "detection_rate": op.detection_rate.tolist(),
                    "delay_ms_median": ms(op.delay_median),
                    "delay_ms_p90": ms(op.delay_p90),
                },
                "at_threshold": {
                    "detected": finite_or_none(np.isfinite(delay).mean()),
                    "delay_ms_median": finite_or_none(np.median(1e3 * delay))
                    if np.isfinite(delay).any()
                    else None,
                    "first_joint_to_detect_counts": {
                        joints[j]: int((isolated == j).sum()) for j in set(isolated.tolist())
                    },
                },
            }
        report["observers"][g] = {
            "noise_std_Nm_mean_per_joint": [finite_or_none(x) for x in noise_std.mean(axis=0)],
            "calibrated_threshold_Nm_per_joint": per_event[events[0]]["calibrated"][
                "threshold_Nm_per_joint"
            ]
            if events
            else None,  # fmt: skip
            "false_positive_runs_at_threshold": finite_or_none((free_qmax > th).any(1).mean()),
            "events": per_event,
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
        "operating": plots.plot_operating_characteristic(
            curves, runs, out / "operating.png", report["events"]
        ),
    }
    png, report["contact"] = _plot_one_seed(cfg, out / "estimates.png")
    figs["estimates"] = png
    report["figures"] = {k: v.name for k, v in figs.items()}
    report["conclusion"] = conclusion(report)
    _atomic.write(out / "report.json", json.dumps(report, indent=2) + "\n")
    _atomic.write(out / "report.md", _markdown(report, joints))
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


def _row(o: dict, event: str | None) -> dict:
    """The numbers of one observer's table row for ``event`` (the conclusion quotes the same
    ones)."""
    noise = [x for x in o["noise_std_Nm_mean_per_joint"] if x is not None]
    rmse = [x for x in o["contact_rmse_Nm_mean_per_joint"] if x is not None]
    row = {"noise": float(np.mean(noise)) if noise else None,
           "rmse": float(np.mean(rmse)) if rmse else None}  # fmt: skip
    if event is not None:
        e = o["events"][event]
        cal, fixed = e["calibrated"], e["at_threshold"]
        row.update(delay=cal["delay_ms_median"], delay_p90=cal["delay_ms_p90"],
                   detected=cal["detection_rate"], false_alarms=cal["false_alarm_rate"],
                   delay_fixed=fixed["delay_ms_median"], detected_fixed=fixed["detected"],
                   false_alarms_fixed=o["false_positive_runs_at_threshold"])  # fmt: skip
    return row


def _f(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _and(names) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + f" and {names[-1]}"


def _label(report: dict, event: str) -> str:
    e = report["events"][event]
    return f"{event} ({e['peak_N']:g} N over {1e3 * e['duration_s']:g} ms)"


def _fastest_over_rates(report: dict, event: str) -> list[tuple[float, list[str]]]:
    """Along ``event``'s operating characteristic: at each calibration level, the observers
    that detect the most impacts with the shortest median delay (delays are whole samples,
    so ties are real), as ``(the largest false-alarm rate measured among them, names)``."""
    obs = {n: o["events"][event]["operating_characteristic"] for n, o in
           report["observers"].items()}  # fmt: skip
    out = []
    for i in range(len(next(iter(obs.values()))["level"])):

        def key(name, i=i):
            d = obs[name]["delay_ms_median"][i]
            return (-obs[name]["detection_rate"][i], d if d is not None else np.inf)

        best = min(key(n) for n in obs)
        names = [n for n in obs if key(n) == best]
        out.append((max(obs[n]["false_alarm_rate"][i] for n in names), names))
    return out


def _detection(report: dict, event: str) -> tuple[str, list[str], dict]:
    """One sentence on ``event`` at the calibrated thresholds and along its characteristic,
    the observers first to detect it, and its rows."""
    rows = {name: _row(o, event) for name, o in report["observers"].items()}

    def speed(name):  # detected in more runs first, then the shorter median delay
        r = rows[name]
        return (-(r["detected"] or 0.0), r["delay"] if r["delay"] is not None else np.inf)

    fastest = _fastest_over_rates(report, event)
    # among the observers tied at the calibrated point, the one fastest at most rates leads
    lead = sorted(rows, key=lambda n: (speed(n), -sum(n in f for _, f in fastest)))
    r1 = rows[lead[0]]
    tied = [n for n in lead if speed(n) == speed(lead[0])]
    label = _label(report, event)
    if r1["delay"] is None:
        return f"No observer detects the {label}.", [], rows
    text = (
        f"The {label}: {_and(tied)} detect{'s' if len(tied) == 1 else ''} it first, median "
        f"delay {_f(r1['delay'], '.1f')} ms, {_f(r1['detected'], '.0%')} of the runs"
    )
    for name in lead[len(tied) :]:
        r = rows[name]
        text += (
            f"; {name} detects none" if r["delay"] is None else
            f"; {name} {r['delay'] - r1['delay']:+.1f} ms ({_f(r['detected'], '.0%')} detected)"
        )  # fmt: skip
    always = [n for n in rows if all(n in f for _, f in fastest)]
    top = max(r for r, _ in fastest)
    if always:
        text += (
            f". {_and(always)} {'is' if len(always) == 1 else 'are'} among the fastest at every "
            f"false-alarm rate of its characteristic (up to {top:.0%} of the runs with an alarm)"
        )
    else:
        changes = [f"{_and(f)} up to {r:.1%}" for i, (r, f) in enumerate(fastest)
                   if i + 1 == len(fastest) or f != fastest[i + 1][1]]  # fmt: skip
        text += ". Along its characteristic the fastest change: " + "; ".join(changes)
    return text + ".", tied, rows


def conclusion(report: dict) -> dict:
    """Which observer to pick for what, with the numbers: who detects each impact first at
    equal false-alarm rates (thresholds calibrated on the contact-free runs), at what noise,
    who tracks the sustained contact closest, and what the paper's fixed threshold gives.
    The pick for detection is the first on the hardest impact (the longest best delay)."""
    th = report["threshold_Nm"]
    runs = report["seeds"]
    events = list(report["events"])
    rows = {name: _row(o, None) for name, o in report["observers"].items()}
    sentences = [
        f"At equal false-alarm rates (per joint, the smallest threshold that none of the {runs} "
        "contact-free runs exceeds):"
    ]
    firsts, delays = {}, {}
    for e in events:
        text, tied, erows = _detection(report, e)
        sentences.append(text)
        firsts[e] = tied
        delays[e] = erows[tied[0]]["delay"] if tied else -1.0
    quietest = min(rows, key=lambda n: rows[n]["noise"] if rows[n]["noise"] is not None else np.inf)
    q = rows[quietest]["noise"]
    noise_text = (
        f"Noise (estimate-noise std, mean of joints, contact-free runs): {quietest} is the "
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
    if events:
        e0 = events[0]
        fixed = {n: _row(o, e0) for n, o in report["observers"].items()}
        seen = [n for n, r in fixed.items() if r["delay_fixed"] is not None]
        sentences.append(
            f"At the paper's fixed {th:g} N·m threshold, the {_label(report, e0)}: "
            + (
                ", ".join(
                    f"{n} detects {_f(fixed[n]['detected_fixed'], '.0%')} (median "
                    f"{_f(fixed[n]['delay_fixed'], '.1f')} ms)"
                    for n in seen
                )
                if seen
                else "no observer detects it"
            )  # fmt: skip
            + "".join(f"; {n} never reaches it" for n in fixed if n not in seen and seen)
            + " (a fixed threshold mixes noise and speed; the calibrated comparison does not)."
        )
    hardest = max(events, key=lambda e: delays[e]) if events else None
    first = firsts[hardest][0] if hardest is not None and firsts[hardest] else None
    if first is not None:
        sentences.append(
            f"Pick {first} to detect collisions (first on the {hardest})"
            + (
                "; it also tracks the contact closest."
                if closest == first
                else f"; {closest} to estimate a sustained contact torque."
            )  # fmt: skip
        )
    return {
        "first_to_detect": first,
        "first_per_event": firsts,
        "hardest_event": hardest,
        "quietest": quietest,
        "closest_contact_tracking": closest,
        "numbers": {e: {n: _row(o, e) for n, o in report["observers"].items()} for e in events},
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
    runs = report["seeds"]
    events = list(report["events"])
    lines = [
        f"# momobs demo: {report['robot']}, impacts and sustained contact",
        "",
        f"{runs} noise seeds per scenario, velocity-noise power "
        f"{report['noise_power']:g} per sample. Figures: "
        + ", ".join(f"[{k}]({v})" for k, v in report["figures"].items())
        + ".",
        "",
        "**Conclusion.** " + report["conclusion"]["text"],
        "",
        _contact_text(report["contact"]),
        "",
        f"At equal false-alarm rates: per observer and joint, the smallest threshold of the grid "
        f"that none of the {runs} contact-free runs exceeds (`operating.png`: the whole "
        "characteristic, delay against false-alarm rate).",
        "",
        "| observer | false alarms (runs) | "
        + " | ".join(
            f"{e}: detected | {e}: median delay [ms] | {e}: 90 % delay [ms]" for e in events
        )  # fmt: skip
        + " | noise std (mean of joints) [N·m] | contact RMSE (mean of joints) [N·m] |",
        "|---|---|" + "---|---|---|" * len(events) + "---|---|",
    ]
    for name, o in report["observers"].items():
        r0 = _row(o, events[0]) if events else _row(o, None)
        cells = [f"{_f(r0.get('false_alarms'), '.3f')}"]
        for e in events:
            r = _row(o, e)
            cells += [f"{r['detected']:.3f}", _f(r["delay"], ".1f"), _f(r["delay_p90"], ".1f")]
        cells += [_f(r0["noise"], ".4f"), _f(r0["rmse"], ".3f")]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"At the paper's fixed threshold of {th:g} N·m on every joint:",
        "",
        "| observer | false-positive runs | "
        + " | ".join(f"{e}: detected | {e}: median delay [ms]" for e in events)
        + " |",
        "|---|---|" + "---|---|" * len(events),
    ]
    for name, o in report["observers"].items():
        cells = [_f(o["false_positive_runs_at_threshold"], ".3f")]
        for e in events:
            r = _row(o, e)
            cells += [_f(r["detected_fixed"], ".3f"), _f(r["delay_fixed"], ".1f")]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "Calibrated thresholds, per joint [N·m]:", ""]
    lines.append("| observer | " + " | ".join(joints) + " |")
    lines.append("|---|" + "---|" * len(joints))
    for name, o in report["observers"].items():
        thr = o["calibrated_threshold_Nm_per_joint"] or []
        lines.append(f"| {name} | " + " | ".join(f"{x:.3g}" for x in thr) + " |")
    lines += [
        "",
        "Full numbers: `report.json`; every run's metrics: `study/results.npz` "
        "(dimensions in `study/manifest.json`).",
        "",
    ]
    return "\n".join(lines)
