"""``momobs tune CONFIG --out DIR`` end to end, timed, in one process (what the CLI runs:
``momobs_jax.apps.tune.tune_from_config``), with an optional override of the loss's delay
weight: at 0 the tuner takes the kernel's forward sensitivities on a GPU
(``tuning/optimize.py``), so this runs that path on a real problem.

    python benchmarks/tune_end_to_end.py tuning/configs/arm7_contact_impact.toml \
        --delay-weight 0 --out out/tune_forward
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
from _common import emit, header  # noqa: E402

from momobs_jax.apps.tune import tune_from_config  # noqa: E402
from momobs_jax.tuning.config import load_config, with_discretization  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--out", required=True)
    ap.add_argument("--delay-weight", type=float, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--discretization", choices=("explicit", "implicit"), default=None)
    args = ap.parse_args()
    cfg = load_config(args.config)
    if args.discretization is not None:
        cfg = with_discretization(cfg, args.discretization, args.config)
    if args.delay_weight is not None:
        cfg = dataclasses.replace(
            cfg, loss=dataclasses.replace(cfg.loss, delay_weight=args.delay_weight)
        )
    if args.steps is not None:
        cfg = dataclasses.replace(
            cfg, optimizer=dataclasses.replace(cfg.optimizer, steps=args.steps)
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    gpu = jax.default_backend() == "gpu"
    forward = gpu and cfg.loss.delay_weight == 0
    t0 = time.perf_counter()
    rc = tune_from_config(cfg, out, progress=False)
    wall = time.perf_counter() - t0
    print(f"tune_from_config: {wall:.1f} s in this process", flush=True)
    found = sorted(p.name for p in out.iterdir())
    summary = {}
    for name in found:
        if name.startswith("gains") and name.endswith(".json"):
            summary = json.loads((out / name).read_text())
            break
    lines = [
        header(
            "float32",
            f"python benchmarks/tune_end_to_end.py {args.config} "
            f"--delay-weight {args.delay_weight} --out {args.out}",
        ),  # fmt: skip
        "",
        f"exit {rc}; gradients: {'forward sensitivities (kernel)' if forward else 'reverse mode'}; "
        f"wall {wall:.1f} s (problem simulated, tuned, checked, written); files: {found}",
        f"loss before {summary.get('loss_before')}, after {summary.get('loss_after')}",
        "",
    ]
    emit("\n".join(lines), str(out / "tune_end_to_end.md"))


if __name__ == "__main__":
    main()
