"""Which observer and thresholds keep false alarms below alpha = 1e-3 when the model is
wrong (issue 31's model-error Monte Carlo): momobs_jax.studies.model_error on arm7, moving
(point-to-point moves with pauses), the paper's velocity noise, for the paper's FO and
SOSML set 1 and the tuned KF; errors: 5 % and 10 % inertia, unmodelled friction, a 1 kg
payload; thresholds calibrated by conformal risk control over the runs (unit='run').

    python benchmarks/model_error.py [--runs 2000] [--held 200] [--out FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from _common import emit, header

import momobs_jax as mo
from momobs_jax.gains_file import load_gains
from momobs_jax.studies.model_error import ModelError, model_error_study

ERRORS = {
    "inertia 5 %": ModelError(inertia=0.05),
    "inertia 10 %": ModelError(inertia=0.10),
    "friction 0.3 N·m·s/rad + 0.3 N·m": ModelError(viscous=0.3, coulomb=0.3),
    "payload 1 kg": ModelError(payload=1.0),
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2000)
    ap.add_argument("--held", type=int, default=200)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    robot = mo.load_robot("arm7")
    tuned = Path(mo.__file__).parent / "studies" / "tuned" / "arm7_KF.json"
    gains = {
        "FO25": mo.FirstOrderGains(K=25.0),
        "SOSML set 1": mo.SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0),
        "KF (tuned)": load_gains(tuned, robot)[0],
    }
    t0 = time.perf_counter()
    res = model_error_study(robot, gains, ERRORS, alpha=1e-3, unit="run",
                            runs=args.runs, held=args.held, duration=1.0)  # fmt: skip
    lines = [header("float32", " ".join(["python", *sys.argv])), "", res.table(), "",
             f"total {time.perf_counter() - t0:.0f} s"]  # fmt: skip
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
