"""Observers compared on one study: noise, tracking, detection at equal false-alarm rates,
noise levels and model error, the noise-delay Pareto front, and conclusions computed from the
table (``momobs compare STUDY_DIR``; the study ``momobs_jax/studies/observers.toml``).

The study's scenarios take roles by their type and velocity-noise power (the scenario's
``noise_power``, else the study's):

- ``free``: the contact-free runs at that noise power: the noise floor and, per observer and
  joint, the thresholds calibrated to a false-alarm rate (:func:`momobs_jax.metrics.
  operating_characteristic`, from the study's threshold grid);
- ``impact``: the events at that noise power: the detection delay and rate at those
  thresholds (the first impact of each noise power is the one compared);
- ``impact_contact`` or ``contact``: the sustained contact: tracking RMSE (nominal noise).

The nominal row of each observer is the study's own noise power and the exact model
(perturbation 0); a perturbation ``> 0`` (a relative inertia error of the observer's model,
:func:`momobs_jax.perturb_inertia`) gives the model-error columns, thresholds calibrated on
the free runs of that same model (a robot's thresholds are calibrated on the robot).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from momobs_jax import metrics
from momobs_jax.studies.metrics import MetricKey
from momobs_jax.studies.results import StudyResult


class CompareError(ValueError):
    """A study that lacks what the comparison needs; the message says what to add."""


class ObserverRow(NamedTuple):
    """One gain set's numbers (N·m, ms; NaN where undefined, inf: never detected).

    Attributes:
      name: the gain set; observer: its observer's registered name.
      noise_std: estimate-noise std in the contact-free runs, mean of joints and seeds.
      delay_ms: mean detection delay of the impact (the detected runs) at the calibrated
        thresholds.
      detected: the impact runs detected at those thresholds.
      rmse: tracking RMSE in the sustained contact, mean of joints and seeds.
      by_noise: ``{noise_power: (noise_std, delay_ms, detected)}`` at every noise level.
      model_error: ``{perturbation: (rmse, delay_ms, false_alarm at the nominal
        thresholds)}`` for each perturbation > 0.
      pareto: on the noise-delay Pareto front (nominal noise and model).
    """

    name: str
    observer: str
    noise_std: float
    delay_ms: float
    detected: float
    rmse: float
    by_noise: dict
    model_error: dict
    pareto: bool


class Comparison(NamedTuple):
    """The table (rows in the study's gain-set order), the settings it was read at, and the
    conclusions computed from it."""

    rows: list
    false_alarm: float
    nominal_noise: float
    runs: int
    conclusions: list
    event: str = "impact"

    def row(self, name: str) -> ObserverRow:
        for r in self.rows:
            if r.name == name:
                return r
        raise KeyError(f"no gain set '{name}'; they are {[r.name for r in self.rows]}")


def _roles(result: StudyResult):
    """``(free, impact, tracking, nominal)``: ``{noise: scenario}`` of the first free and
    impact scenario of each noise power, the tracking scenario, the nominal noise power."""
    cfg = result.manifest["config"]
    nominal = float(cfg["study"]["noise_power"])
    free: dict = {}
    impact: dict = {}
    tracking = None
    for sc in cfg["scenarios"]:
        noise = nominal if sc.get("noise_power") is None else float(sc["noise_power"])
        if sc["type"] == "free":
            free.setdefault(noise, sc["name"])
        elif sc["type"] == "impact":
            impact.setdefault(noise, sc["name"])
        elif sc["type"] in ("impact_contact", "contact") and tracking is None:
            tracking = sc["name"]
    if nominal not in free or nominal not in impact:
        raise CompareError(
            "the comparison needs a 'free' and an 'impact' scenario at the study's noise power "
            f"({nominal:g}); the study has free at {sorted(free)} and impacts at {sorted(impact)}"
        )
    if tracking is None:
        raise CompareError(
            "the comparison needs a sustained contact (a scenario of type 'impact_contact' or "
            "'contact') for the tracking RMSE"
        )
    return free, impact, tracking, nominal


def _detection(result, g, free, event, pert, grid, level):
    """``(delay_ms mean, detected, thresholds (n,))`` at thresholds calibrated on ``free``
    runs to the false-alarm ``level`` (model ``pert``): the mean, over the detected event
    runs, of the first crossing over the joints (whole samples, so the mean separates what
    a median of integers ties)."""
    sel = lambda s, m: result.sel(gain_set=g, scenario=s, perturbation=pert, metric=m)  # noqa: E731
    quiet = sel(free, "quiet_max")
    delays = np.stack([sel(event, MetricKey("delay", float(x))) for x in grid], axis=-1)
    op = metrics.operating_characteristic(quiet, delays, grid, np.array([level]))
    k = np.searchsorted(grid, op.thresholds[0])  # (n,): each joint's grid index
    first = np.take_along_axis(delays, k[None, :, None], axis=-1)[..., 0].min(axis=1)
    hit = np.isfinite(first)
    mean = 1e3 * float(first[hit].mean()) if hit.any() else float("inf")
    return mean, float(hit.mean()), op.thresholds[0]


def pareto_front(points) -> np.ndarray:
    """True where no other point is at least as good on both axes and better on one
    (lower is better on both; NaN points are never on the front)."""
    p = np.asarray(points, float)
    ok = np.all(np.isfinite(p), axis=1)
    front = np.zeros(len(p), bool)
    for i in np.nonzero(ok)[0]:
        others = p[ok & (np.arange(len(p)) != i)]
        dominated = np.any(np.all(others <= p[i], axis=1) & np.any(others < p[i], axis=1))
        front[i] = not dominated
    return front


def compare(result: StudyResult, false_alarm: float = 0.0) -> Comparison:
    """The comparison table of a finished study (module docstring).

    Args:
      result: ``momobs_jax.load_study(DIR)`` or :func:`momobs_jax.run_study`'s result.
      false_alarm: the false-alarm rate the thresholds are calibrated to: the fraction of
        contact-free runs allowed an alarm (0: above every run's largest estimate).

    Raises:
      CompareError: the study lacks a role (the message says which), or ``false_alarm`` is
        not in [0, 1).
    """
    if not (isinstance(false_alarm, (int, float)) and 0 <= false_alarm < 1):
        raise CompareError(f"false_alarm must be in [0, 1), got {false_alarm!r}")
    free, impact, tracking, nominal = _roles(result)
    cfg = result.manifest["config"]
    grid = np.asarray(sorted(set(cfg["study"]["thresholds"])), float)
    perts = [float(p) for p in result.coords["perturbation"]]
    if 0.0 not in perts:
        raise CompareError("the comparison needs perturbation 0 (the exact model) in the study")
    kinds = {name: _kind(v["type"]) for name, v in cfg["gains"].items()}
    rows = []
    for g in result.coords["gain_set"]:
        sel = lambda s, m, p=0.0, g=g: result.sel(gain_set=g, scenario=s, perturbation=p,  # noqa: E731
                                                  metric=m)  # fmt: skip
        by_noise = {}
        for noise in sorted(set(free) & set(impact)):
            d, rate, _ = _detection(result, g, free[noise], impact[noise], 0.0, grid, false_alarm)
            by_noise[noise] = (float(np.mean(sel(free[noise], "noise_std"))), d, rate)
        delay, rate, nominal_thr = _detection(result, g, free[nominal], impact[nominal], 0.0,
                                              grid, false_alarm)  # fmt: skip
        model_error = {}
        for p in perts:
            if p == 0:
                continue
            d, _, _ = _detection(result, g, free[nominal], impact[nominal], p, grid, false_alarm)
            alarms = float(np.mean(np.any(sel(free[nominal], "quiet_max", p) > nominal_thr, 1)))
            model_error[p] = (float(np.mean(sel(tracking, "rmse", p))), d, alarms)
        rows.append(ObserverRow(
            name=str(g), observer=kinds.get(str(g), "?"),
            noise_std=float(np.mean(sel(free[nominal], "noise_std"))), delay_ms=delay,
            detected=rate, rmse=float(np.mean(sel(tracking, "rmse"))), by_noise=by_noise,
            model_error=model_error, pareto=False,
        ))  # fmt: skip
    front = pareto_front([(r.noise_std, r.delay_ms) for r in rows])
    rows = [r._replace(pareto=bool(f)) for r, f in zip(rows, front, strict=True)]
    runs = len(result.coords["seed"])
    event = impact[nominal]
    return Comparison(rows, float(false_alarm), nominal, runs,
                      conclusions(rows, false_alarm, nominal, runs, event), event)  # fmt: skip


def _kind(type_name: str) -> str:
    from momobs_jax.observers.registry import OBSERVERS

    for cls, spec in OBSERVERS.items():
        if cls.__name__ == type_name:
            return spec.name
    return type_name


def _names(rows) -> str:
    names = [r.name for r in rows]
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def conclusions(rows, false_alarm: float, nominal: float, runs: int,
                event: str = "impact") -> list[str]:  # fmt: skip
    """Sentences computed from the table: who detects first, who tracks closest, the front,
    the noise levels, the model error, the families side by side."""
    out = []
    level = ("no contact-free run" if false_alarm == 0 else
             f"{100 * false_alarm:g} % of the contact-free runs")  # fmt: skip
    ok = [r for r in rows if np.isfinite(r.delay_ms)]
    if ok:
        best = min(r.delay_ms for r in ok)
        first = [r for r in ok if r.delay_ms == best]
        rate = 100 * min(r.detected for r in first)
        out.append(f"At thresholds that {level} exceeds ({runs} runs), {_names(first)} "
                   f"detect{'s' if len(first) == 1 else ''} the {event} first: mean "
                   f"{best:.1f} ms ({rate:.0f} % detected).")  # fmt: skip
        slow = max(ok, key=lambda r: r.delay_ms)
        if slow.delay_ms > best:
            out.append(f"The slowest is {slow.name} ({slow.observer}), "
                       f"+{slow.delay_ms - best:.1f} ms.")  # fmt: skip
    never = [r for r in rows if not np.isfinite(r.delay_ms)]
    if never:
        out.append(f"{_names(never)} never detect the {event} at that rate.")
    track = min(rows, key=lambda r: r.rmse)
    out.append(f"{track.name} ({track.observer}) tracks the sustained contact closest: RMSE "
               f"{track.rmse:.4f} N·m (mean of joints); the worst, "
               f"{max(rows, key=lambda r: r.rmse).name}, "
               f"{max(r.rmse for r in rows) / track.rmse:.1f}x that.")  # fmt: skip
    front = [r for r in rows if r.pareto]
    if front:
        out.append(f"The noise-delay Pareto front: {_names(front)} (no other set is both "
                   "quieter and faster).")  # fmt: skip
    noises = sorted({k for r in rows for k in r.by_noise})
    if len(noises) > 1:
        lo, hi = noises[0], noises[-1]
        growth = {r.name: r.by_noise[hi][1] - r.by_noise[lo][1] for r in rows
                  if lo in r.by_noise and hi in r.by_noise}  # fmt: skip
        finite = {k: v for k, v in growth.items() if np.isfinite(v)}
        if finite:
            least = min(finite, key=finite.get)  # type: ignore[arg-type]
            most = max(finite, key=finite.get)  # type: ignore[arg-type]
            at_hi = [r for r in rows if hi in r.by_noise and np.isfinite(r.by_noise[hi][1])]
            fastest_hi = min(at_hi, key=lambda r: r.by_noise[hi][1]) if at_hi else None
            out.append(
                f"From noise power {lo:g} to {hi:g}, the delay at equal false-alarm rate grows "
                f"least for {least} ({finite[least]:+.1f} ms) and most for {most} "
                f"({finite[most]:+.1f} ms)"
                + (f"; at {hi:g}, {fastest_hi.name} detects first "
                   f"({fastest_hi.by_noise[hi][1]:.1f} ms)." if fastest_hi else ".")
            )  # fmt: skip
    perts = sorted({p for r in rows for p in r.model_error})
    for p in perts:
        added = {r.name: r.model_error[p][0] - r.rmse for r in rows if p in r.model_error}
        least = min(added, key=added.get)  # type: ignore[arg-type]
        most = max(added, key=added.get)  # type: ignore[arg-type]
        alarms = {r.name: r.model_error[p][2] for r in rows if p in r.model_error}
        common = added[least] > max(r.rmse for r in rows if r.name in added)
        out.append(
            f"A {100 * p:g} % inertia error in the observer's model adds {added[least]:.4f} "
            f"({least}) to {added[most]:.4f} N·m ({most}) to the contact RMSE"
            + (": a model bias every observer passes alike, larger than any observer's own "
               "error, so the model matters more than the observer" if common else "")
            + f"; at the thresholds calibrated on the exact model, "
            f"{sum(v > false_alarm for v in alarms.values())} of {len(alarms)} sets raise "
            "false alarms in the contact-free runs (calibrate on the robot itself)."
        )  # fmt: skip
    fam: dict[str, list] = {}
    for r in rows:
        if np.isfinite(r.delay_ms):
            fam.setdefault(r.observer, []).append(r)
    if len(fam) > 1:
        best_of = {k: min(v, key=lambda r: (r.delay_ms, r.noise_std)) for k, v in fam.items()}
        order = sorted(best_of.values(), key=lambda r: (r.delay_ms, r.rmse))
        cells = [f"{r.observer} {r.delay_ms:.1f} ms, {r.rmse:.4f} N·m" for r in order]
        out.append("Best set of each family, by delay then RMSE: " + "; ".join(cells) + ".")
    return out


def markdown(c: Comparison) -> str:
    """The table and conclusions as markdown."""
    perts = sorted({p for r in c.rows for p in r.model_error})
    noises = sorted({k for r in c.rows for k in r.by_noise} - {c.nominal_noise})
    head = ["gain set", "observer", "noise std [N·m]", f"{c.event}: delay [ms]", "detected",
            "RMSE [N·m]"]  # fmt: skip
    head += [f"delay at noise {n:g} [ms]" for n in noises]
    head += [f"RMSE, {100 * p:g} % inertia error [N·m]" for p in perts]
    head += ["Pareto"]
    lines = [f"# Observers compared ({c.runs} runs per scenario)", "",
             f"Thresholds calibrated per observer and joint to a false-alarm rate of "
             f"{c.false_alarm:g}; nominal velocity-noise power {c.nominal_noise:g}; delays: "
             f"the mean over the detected runs of '{c.event}'.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]  # fmt: skip
    for r in c.rows:
        cells = [r.name, r.observer, f"{r.noise_std:.4f}", f"{r.delay_ms:.1f}",
                 f"{r.detected:.2f}", f"{r.rmse:.4f}"]  # fmt: skip
        cells += [f"{r.by_noise[n][1]:.1f}" if n in r.by_noise else "" for n in noises]
        cells += [f"{r.model_error[p][0]:.4f}" for p in perts]
        cells += ["yes" if r.pareto else ""]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## Conclusions", ""] + [f"- {s}" for s in c.conclusions]
    return "\n".join(lines) + "\n"


__all__ = ["CompareError", "Comparison", "ObserverRow", "compare", "conclusions", "markdown",
           "pareto_front"]  # fmt: skip
