"""The certificate's barrier search (:func:`momobs_jax.theory.lmi.search`) on the host's CPU
and on the default device: the full search and the tuner's re-centring, at the batch sizes
``momobs tune`` uses (a start's joints, the starts x joints, the swept family), compile and
run apart.

    python benchmarks/certify_speed.py --sizes 7,35,140,1344 --out out/certify_speed.md
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit, header  # noqa: E402

from momobs_jax.theory import lmi  # noqa: E402


def rows(N: int, seed: int = 0):
    """``N`` certified-looking SOSML rows around set 1 at d2 = 50 (normalised)."""
    rng = np.random.default_rng(seed)
    k = np.stack([80 * rng.uniform(1, 2, N), 17.9 * rng.uniform(0.7, 1.4, N),
                  1600 * rng.uniform(0.5, 2, N), 80 * rng.uniform(0.5, 2, N)], 1)  # fmt: skip
    d = np.tile([0.0, 50.0, 0.0, 0.0], (N, 1))
    kn, dn, _, _ = lmi.normalise(k, d, False)
    return kn, dn


def time_it(fn):
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return first, min(runs), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="7,35,140,1344")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    devices = {"cpu": jax.devices("cpu")[0]}
    if jax.devices()[0].platform != "cpu":
        devices[jax.devices()[0].platform] = jax.devices()[0]
    lines = [header("float64", "python benchmarks/certify_speed.py --sizes " + args.sizes), "",
             "| rows | device | full: first call [s] | full: run [ms] | re-centre: first "
             "call [s] | re-centre: run [ms] | same verdicts as the CPU |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for N in (int(x) for x in args.sizes.split(",")):
        kn, dn = rows(N)
        ref = None
        for name, dev in devices.items():
            f1, r1, (P, tau) = time_it(lambda dev=dev, kn=kn, dn=dn: lmi.search(
                kn, dn, False, device=dev))  # fmt: skip
            f2, r2, _ = time_it(lambda dev=dev, kn=kn, dn=dn, P=P, tau=tau: lmi.search(
                kn, dn, False, start=(P, tau), device=dev))  # fmt: skip
            eps, lam, _ = lmi.verify(kn, dn, P, tau, False)
            ok = (eps > 0) & (lam > 0)
            ref = ok if ref is None else ref
            lines.append(f"| {N} | {name} | {f1:.2f} | {r1 * 1e3:.1f} | {f2:.2f} | "
                         f"{r2 * 1e3:.1f} | {bool(np.all(ok == ref))} ({ok.sum()}/{N}) |")  # fmt: skip
            print(lines[-1], flush=True)
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
