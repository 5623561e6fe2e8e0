"""Figures (matplotlib's object API: no global pyplot state, no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

_COLORS = {"FO": "tab:blue", "SOSM": "tab:green", "SOSML": "tab:red"}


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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path
