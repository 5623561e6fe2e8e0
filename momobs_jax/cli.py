"""The ``momobs`` command line."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from importlib.metadata import entry_points
from pathlib import Path

# MJX on the CPU runs 20-100x faster with this flag (NOTES.md); it must be set before JAX
# starts its backend, so the entry point sets it (unless the user already chose flags).
_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _set_xla_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {_CPU_FLAG}".strip()


def _finite_or_none(x: float):
    return x if math.isfinite(x) else None


def demo(out: Path) -> int:
    """Reproduce the paper's Fig. 5 and write ``step_response.png`` and ``.json`` to ``out``."""
    from momobs_jax._step_response import step_response
    from momobs_jax.plots import plot_step_response

    out.mkdir(parents=True, exist_ok=True)
    result = step_response()
    png = plot_step_response(result, out / "step_response.png")
    summary = {
        "figure": "paper Fig. 5: step response, single joint",
        "mass_kg": result.mass,
        "step_N": result.amplitude,
        "t_step_s": result.t_step,
        "dt_s": float(result.t[1] - result.t[0]),
        "definitions": {
            "rise_time_90_s": "time from the step until the estimate first reaches 90 % of it",
            "convergence_time_1pct_s": "time from the step after which the estimate stays "
            "within 1 % of it (null: never)",
            "chattering_peak_to_peak_N": "max - min of the estimate after convergence, "
            "over the last 0.5 s (null: never converged)",
        },
        "observers": {
            f"set{s}/{kind}": {
                "rise_time_90_s": _finite_or_none(m.rise_time_90),
                "convergence_time_1pct_s": _finite_or_none(m.convergence_time_1pct),
                "chattering_peak_to_peak_N": _finite_or_none(m.chattering_peak_to_peak),
            }
            for (s, kind), m in result.metrics.items()
        },
    }
    js = out / "step_response.json"
    js.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"{'observer':<12} {'rise 90%':>10} {'within 1%':>10} {'chatter p-p':>12}")
    for name, m in summary["observers"].items():
        row = [m["rise_time_90_s"], m["convergence_time_1pct_s"], m["chattering_peak_to_peak_N"]]
        cells = ["never" if v is None else f"{v:.4g}" for v in row]
        print(f"{name:<12} {cells[0]:>10} {cells[1]:>10} {cells[2]:>12}")
    print(f"wrote {png} and {js}")
    return 0


def _plugins(sub) -> None:
    """Commands contributed by other packages through the ``momobs.commands`` entry point
    group (``tuning`` adds ``tune``): each entry is ``register(subparsers)``. The library
    never imports those packages by name."""
    for entry in entry_points(group="momobs.commands"):
        entry.load()(sub)


def main(argv: list[str] | None = None) -> int:
    _set_xla_flags()
    parser = argparse.ArgumentParser(prog="momobs", description="momentum observers (momobs-jax)")
    sub = parser.add_subparsers(dest="command", required=True)
    p_demo = sub.add_parser("demo", help="the paper's step response (Fig. 5) on the point mass")
    p_demo.add_argument("--out", type=Path, default=Path("out"), help="output folder (./out)")
    p_demo.set_defaults(handler=lambda args: demo(args.out))
    _plugins(sub)
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"momobs {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
