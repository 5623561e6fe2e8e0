"""``momobs compare STUDY_DIR``: a finished study's observers compared
(:mod:`momobs_jax.studies.compare`): ``compare.md`` (the table and its conclusions),
``compare.json`` and ``pareto.png`` in ``--out`` (default: the study's folder)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "compare", help="compare a study's observers: noise, delay at equal false-alarm "
        "rate, tracking, noise levels, model error, Pareto front"
    )  # fmt: skip
    p.add_argument("study", type=Path, help="a finished study's folder (momobs study ... --out)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: the study's)")
    p.add_argument("--false-alarm", type=float, default=0.0,
                   help="the false-alarm rate thresholds are calibrated to (fraction of "
                   "contact-free runs with an alarm; default 0: none)")  # fmt: skip
    p.set_defaults(handler=run)


def _finite(x):
    return x if isinstance(x, str) or (isinstance(x, float) and math.isfinite(x)) else None


def as_json(c) -> dict:
    """The comparison as JSON (non-finite numbers as null: never detected, undefined)."""
    f = lambda x: _finite(float(x))  # noqa: E731
    return {
        "runs": c.runs, "false_alarm": c.false_alarm, "nominal_noise_power": c.nominal_noise,
        "event": c.event,
        "rows": [{
            "name": r.name, "observer": r.observer, "noise_std_Nm": f(r.noise_std),
            "delay_ms": f(r.delay_ms), "detected": f(r.detected), "rmse_Nm": f(r.rmse),
            "pareto": r.pareto,
            "by_noise": [{"noise_power": n, "noise_std_Nm": f(v[0]), "delay_ms": f(v[1]),
                          "detected": f(v[2])} for n, v in sorted(r.by_noise.items())],
            "model_error": [{"inertia_error": p, "rmse_Nm": f(v[0]), "delay_ms": f(v[1]),
                             "false_alarm_at_nominal_thresholds": f(v[2])}
                            for p, v in sorted(r.model_error.items())],
        } for r in c.rows],
        "conclusions": c.conclusions,
    }  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from momobs_jax import _atomic
    from momobs_jax.apps.plots import plot_pareto
    from momobs_jax.studies.compare import compare, markdown
    from momobs_jax.studies.results import load_study

    if not 0 <= args.false_alarm < 1 or not math.isfinite(args.false_alarm):
        raise ValueError(f"--false-alarm must be in [0, 1), got {args.false_alarm!r}")
    out = args.out or args.study
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; give a folder")
    result = load_study(args.study)  # checked: its manifest, signature, values
    c = compare(result, args.false_alarm)
    out.mkdir(parents=True, exist_ok=True)
    _atomic.write(out / "compare.md", markdown(c))
    _atomic.write(out / "compare.json", json.dumps(as_json(c), indent=2) + "\n")
    plot_pareto(c.rows, out / "pareto.png", c.runs, c.false_alarm, c.event)
    print(markdown(c))
    print(f"wrote {out / 'compare.md'}, compare.json, pareto.png")
    return 0
