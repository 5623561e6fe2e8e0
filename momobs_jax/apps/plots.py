"""Figures (matplotlib's object API: no global pyplot state, no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from momobs_jax import _atomic

_COLORS = {"FO": "tab:blue", "SOSM": "tab:green", "SOSML": "tab:red"}
_CYCLE = ("tab:blue", "tab:cyan", "tab:green", "tab:red", "tab:purple", "tab:orange", "tab:brown")


def plot_step_response(result, path: str | Path) -> Path:
    """Fig. 5 of the paper: one panel per parameter set, estimates against the true step."""
    sets = sorted({s for s, _ in result.estimates})
    fig = Figure(figsize=(5.5 * len(sets), 4.0), layout="constrained")
    axes = fig.subplots(1, len(sets), squeeze=False)[0]
    t = np.asarray(result.t)
    for ax, s in zip(axes, sets, strict=True):
        ax.plot(t, np.asarray(result.tau_ext[:, 0]), "k--", lw=1.2, label="true $\\tau_e$")
        for (s_, kind), est in result.estimates.items():
            if s_ != s:
                continue
            m = result.metrics[(s_, kind)]
            ax.plot(
                t,
                np.asarray(est.tau_ext[:, 0]),
                color=_COLORS.get(kind),
                lw=1.2,
                label=f"{kind} (rise {1e3 * m.rise_time_90:.0f} ms)",
            )
        ax.set_title(f"parameter set {s}, m = {result.mass:g} kg")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("external torque estimate [N]")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    return _save(fig, path, dpi=120)


def plot_loss_history(curves: dict, path: str | Path) -> Path:
    """Loss against optimiser step, one line per start, one panel per observer."""
    fig = Figure(figsize=(5.0 * len(curves), 3.6), layout="constrained")
    axes = fig.subplots(1, len(curves), squeeze=False)[0]
    for ax, (name, history) in zip(axes, curves.items(), strict=True):
        h = np.asarray(history)
        for s in range(h.shape[1]):
            ax.semilogy(np.where(h[:, s] < 1e29, h[:, s], np.nan), lw=1.0, label=f"start {s}")
        ax.set_title(f"{name}: smoothed surrogate loss")
        ax.set_xlabel("step")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_estimates(t, truth, estimates: dict, joints, path, title="") -> Path:
    """Estimates against the ground truth, one panel per joint."""
    fig = Figure(figsize=(11, 2.6 * len(joints)), layout="constrained")
    axes = fig.subplots(len(joints), 1, squeeze=False)[:, 0]
    colors = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange"]
    for ax, j in zip(axes, joints, strict=True):
        ax.plot(t, truth[:, j], "k", lw=1.5, label="ground truth")
        for (name, est), c in zip(estimates.items(), colors, strict=False):
            ax.plot(t, est[:, j], color=c, lw=0.9, label=name)
        ax.set_ylabel(f"joint {j + 1} [N·m]")
        ax.grid(alpha=0.3)
        lo = min(float(np.min(e[:, j])) for e in [truth, *estimates.values()])
        hi = max(float(np.max(e[:, j])) for e in [truth, *estimates.values()])
        pad = 0.15 * (hi - lo) + 1e-3
        ax.set_ylim(lo - pad, hi + pad)
    axes[0].set_title(title)
    axes[0].legend(loc="upper left", fontsize=8, ncol=len(estimates) + 1)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def plot_distributions(data: dict, path, xlabel: str, title: str) -> Path:
    """Histograms of one per-run quantity, one per observer (``{name: (R,)}``)."""
    fig = Figure(figsize=(6.5, 3.8), layout="constrained")
    ax = fig.subplots()
    finite = [np.asarray(v)[np.isfinite(v)] for v in data.values()]
    allv = (
        np.concatenate([f for f in finite if f.size])
        if any(f.size for f in finite)
        else np.zeros(1)
    )
    bins = np.linspace(allv.min(), allv.max() + 1e-12, 40)
    for (name, _), f in zip(data.items(), finite, strict=True):
        ax.hist(f, bins=bins.tolist(), alpha=0.55, label=f"{name} (n={f.size})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("runs")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_operating_characteristic(curves: dict, runs: int, path, events: dict) -> Path:
    """Per event (``{event: {observer: momobs_jax.metrics.OperatingPoint}}``): detection
    delay against the false-alarm rate (top) and the detection rate (bottom), one line per
    observer; a rate of 0 (no alarm in any of the ``runs`` contact-free runs) is drawn at
    ``1 / (2 runs)``. ``events``: ``{event: {"peak_N", "duration_s"}}`` for the titles."""
    fig = Figure(figsize=(5.4 * max(len(curves), 1), 6.0), layout="constrained")
    axes = fig.subplots(2, max(len(curves), 1), squeeze=False, height_ratios=(3, 1), sharex="col")
    floor = 0.5 / runs
    for col, (event, by_observer) in enumerate(curves.items()):
        ax_d, ax_r = axes[0, col], axes[1, col]
        for (name, op), color in zip(by_observer.items(), _CYCLE, strict=False):
            x = np.maximum(np.asarray(op.false_alarm_rate, float), floor)
            med, p90 = 1e3 * np.asarray(op.delay_median), 1e3 * np.asarray(op.delay_p90)
            ax_d.plot(x, med, marker="o", ms=3, color=color, label=name)
            ax_d.fill_between(x, med, p90, color=color, alpha=0.12, lw=0)
            ax_r.plot(x, op.detection_rate, marker="o", ms=3, color=color, label=name)
        e = events[event]
        ax_d.set_title(f"{event}: {e['peak_N']:g} N over {1e3 * e['duration_s']:g} ms")
        ax_d.set_ylabel("detection delay [ms] (median; band: to p90)")
        ax_r.set_ylabel("runs detected")
        ax_r.set_ylim(-0.02, 1.02)
        for ax in (ax_d, ax_r):
            ax.set_xscale("log")
            ax.grid(alpha=0.3, which="both")
            ax.axvline(floor, color="0.6", lw=0.8, ls=":")
        ax_r.set_xlabel(f"contact-free runs with a false alarm (dotted: none of {runs})")
    axes[0, 0].legend(fontsize=8)
    return _save(fig, path)


def plot_pareto(rows, path, runs: int, false_alarm: float, event: str = "impact") -> Path:
    """The observers' noise-delay plane (:func:`momobs_jax.studies.compare.compare`'s rows):
    estimate noise against the impact's delay at equal false-alarm rate, the Pareto front
    joined, each observer family in one colour; right, the contact RMSE with the exact and
    the perturbed model."""
    fig = Figure(figsize=(12.0, 4.6), layout="constrained")
    ax, ax_m = fig.subplots(1, 2, width_ratios=(3, 2))
    families = list(dict.fromkeys(r.observer for r in rows))
    color = {k: f"C{i % 10}" for i, k in enumerate(families)}
    for r in rows:
        ax.scatter([r.noise_std], [r.delay_ms], s=60 if r.pareto else 30, color=color[r.observer],
                   edgecolor="k" if r.pareto else "none", zorder=3)  # fmt: skip
        ax.annotate(r.name, (r.noise_std, r.delay_ms), fontsize=7, xytext=(4, 3),
                    textcoords="offset points")  # fmt: skip
    front = sorted((r for r in rows if r.pareto), key=lambda r: r.noise_std)
    if front:
        ax.step([r.noise_std for r in front], [r.delay_ms for r in front], where="post",
                color="0.4", lw=1, ls="--", label="Pareto front")  # fmt: skip
    for k in families:
        ax.scatter([], [], color=color[k], label=k)
    ax.set_xscale("log")
    ax.set_xlabel("estimate-noise std, mean of joints [N·m] (contact-free runs)")
    ax.set_ylabel(f"{event}: mean detection delay [ms]")
    rate = (
        "no contact-free run exceeds" if false_alarm == 0 else f"false-alarm rate {false_alarm:g}"
    )
    ax.set_title(f"thresholds calibrated per observer and joint ({rate}; {runs} runs)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3, which="both")
    perts = sorted({p for r in rows for p in r.model_error})
    y = np.arange(len(rows))
    ax_m.barh(y, [r.rmse for r in rows], height=0.4, color="tab:blue", label="exact model")
    for i, p in enumerate(perts):
        ax_m.barh(y + 0.4 * (i + 1), [r.model_error[p][0] for r in rows], height=0.4,
                  color="tab:orange", alpha=0.8 / (i + 1),
                  label=f"{100 * p:g} % inertia error")  # fmt: skip
    ax_m.set_yticks(y + 0.2 * len(perts), [r.name for r in rows], fontsize=7)
    ax_m.set_xlabel("sustained contact: tracking RMSE, mean of joints [N·m]")
    ax_m.legend(fontsize=7)
    ax_m.grid(alpha=0.3, axis="x")
    return _save(fig, path)


def _save(fig, path, dpi: int = 110) -> Path:
    """The figure as a PNG at ``path``, written atomically (:mod:`momobs_jax._atomic`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return _atomic.write(path, lambda f: fig.savefig(f, format="png", dpi=dpi))


def plot_price_of_guarantee(price: dict, kind: str, path: str | Path, refs=None) -> Path:
    """The best certified exact loss against the bound ``d2`` it is certified for, beside the
    best unconstrained loss (``momobs tune``'s ``price_of_guarantee`` record) and the
    reference losses ``refs`` (``{label: loss}``, dotted lines)."""
    fig = Figure(figsize=(5.6, 3.8), layout="constrained")
    ax = fig.subplots()
    d2max = max(price["d2"][0])
    certified = [(f * d2max, loss) for f, loss in
                 zip(price["d2_fraction"][:-1], price["loss"][:-1], strict=True)]  # fmt: skip
    certified.sort()
    x, y = zip(*certified, strict=True)
    ax.plot(x, y, "o-", color=_COLORS.get(kind, "tab:red"), label=f"{kind}, certified")
    ax.axhline(price["loss"][-1], color="0.4", ls="--", label=f"{kind}, unconstrained")
    for (label, loss), color in zip((refs or {}).items(), ("tab:orange", "tab:blue", "tab:green"),
                                    strict=False):  # fmt: skip
        ax.axhline(loss, color=color, ls=":", label=label)
    ax.set_yscale("log")
    ax.set_xlabel(r"Lipschitz bound $\delta_2$ the gains are certified for [N·m/s]")
    ax.set_ylabel("best exact loss (lower is better)")
    ax.set_title("the price of the guarantee")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return _save(fig, path)
