"""Where ``momobs tune``'s time goes, from a new process: XLA compile time by function, and
the functions of the run by cumulative time (cProfile), for one config.

    python benchmarks/profile_tune.py tuning/configs/arm7_contact_impact.toml --out out/prof.md
"""

from __future__ import annotations

import argparse
import collections
import cProfile
import io
import logging
import os
import pstats
import re
import tempfile
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
from _common import emit, header  # noqa: E402

from momobs_jax.apps.tune import tune_from_config  # noqa: E402
from momobs_jax.tuning.config import load_config, with_discretization  # noqa: E402


class _Compiles(logging.Handler):
    """Sums the seconds of every 'Finished XLA compilation of NAME in S sec' by NAME."""

    pattern = re.compile(r"Finished XLA compilation of (.+) in ([0-9.eE+-]+) sec")

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.seconds: collections.Counter = collections.Counter()
        self.count: collections.Counter = collections.Counter()

    def emit(self, record):
        m = self.pattern.search(record.getMessage())
        if m:
            self.seconds[m.group(1)] += float(m.group(2))
            self.count[m.group(1)] += 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--out", default=None)
    ap.add_argument("--discretization", choices=("explicit", "implicit"), default=None)
    ap.add_argument("--top", type=int, default=40)
    args = ap.parse_args()
    cfg = load_config(args.config)
    if args.discretization is not None:
        cfg = with_discretization(cfg, args.discretization, args.config)
    compiles = _Compiles()
    jax.config.update("jax_log_compiles", True)
    for name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.compiler"):
        logging.getLogger(name).addHandler(compiles)
    logging.getLogger("jax").propagate = False
    profile = cProfile.Profile()
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        profile.enable()
        tune_from_config(cfg, Path(out), progress=False)
        profile.disable()
        wall = time.perf_counter() - t0
    text = io.StringIO()
    stats = pstats.Stats(profile, stream=text)
    stats.sort_stats("cumulative").print_stats(r"momobs_jax", args.top)
    rows = [f"| {k} | {compiles.count[k]} | {s:.2f} |" for k, s in compiles.seconds.most_common(15)]
    lines = [
        header("float32", f"python benchmarks/profile_tune.py {args.config}"),
        "",
        f"wall {wall:.1f} s (tune_from_config); XLA compilation "
        f"{sum(compiles.seconds.values()):.1f} s in {sum(compiles.count.values())} compiles",
        "",
        "| compiled function | compiles | seconds |",
        "|---|---|---|",
        *rows,
        "",
        "```",
        *[line for line in text.getvalue().splitlines() if line.strip()][: args.top + 12],
        "```",
    ]
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
