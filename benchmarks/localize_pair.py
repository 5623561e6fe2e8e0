"""Two simultaneous contacts on different links (issue 32's stretch): how often the greedy
pair search (:func:`momobs_jax.contact.pair.localize_pair`) names both links and where it
puts the points, from single samples of exact torques plus noise.

Each sample: a random arm7 pose, two pushes of 10-30 N (inside a 0.3 cone) on two different
links of 3-7, ``tau = J_1^T F_1 + J_2^T F_2`` (``contact.truth``) plus white noise.

    python benchmarks/localize_pair.py [--samples 400] [--noise 0.02] [--spacing 0.01]
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np
from _common import emit, header

import momobs_jax as mo
from momobs_jax.contact.pair import localize_pair
from momobs_jax.contact.scenarios import ARM7_PUSHED, random_contacts
from momobs_jax.contact.truth import contact_truth


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--noise", type=float, default=0.02)
    ap.add_argument("--spacing", type=float, default=0.01)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    arm = mo.load_robot("arm7")
    S = args.samples
    rng = np.random.default_rng(0)
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    c1 = random_contacts(arm, k1, S, bodies=ARM7_PUSHED, onset=(0, 0))
    c2 = random_contacts(arm, k2, S, bodies=ARM7_PUSHED, onset=(0, 0))
    keep = np.asarray(c1.body) != np.asarray(c2.body)  # different links
    c1, c2 = (jax.tree.map(lambda a: np.asarray(a)[keep], c) for c in (c1, c2))
    S = int(keep.sum())
    q = arm.mj_model.key_qpos[0] + rng.normal(0, 0.4, (S, 1, 7))
    t = np.zeros(1)
    t1, t2 = (jax.tree.map(np.asarray, contact_truth(arm, c, q, t)) for c in (c1, c2))
    tau = (t1.tau + t2.tau)[:, 0] + rng.normal(0, args.noise, (S, 7))
    cand = mo.contact_candidates(arm, args.spacing)
    out = localize_pair(arm, q[:, 0], tau, candidates=cand)
    single = mo.localize(arm, q[:, 0], tau, candidates=cand)
    truth = np.stack([c1.body, c2.body], 1)
    tp = np.stack([t1.point[:, 0], t2.point[:, 0]], 1)
    both = np.sort(out.body, 1) == np.sort(truth, 1)
    both = both.all(1)
    # errors matched in the better order
    e_same = np.linalg.norm(out.point - tp, axis=2)
    e_swap = np.linalg.norm(out.point - tp[:, ::-1], axis=2)
    err = np.where((e_same.sum(1) <= e_swap.sum(1))[:, None], e_same, e_swap)
    one_right = np.isin(single.body, truth).mean()
    cmd = "python benchmarks/localize_pair.py " + " ".join(sys.argv[1:])
    lines = [header("float32", cmd.strip()), "",
             f"arm7, {S} samples of two pushes on two different links of 3-7, torque noise "
             f"{args.noise:g} N m, {len(cand.body)} candidates", "",
             "| | value |", "|---|---|",
             f"| a second contact found (residual down by > 20 %) | {np.mean(out.body[:, 1] >= 0):.2f} |",
             f"| both links right | {both.mean():.2f} |",
             f"| the best single contact's link is one of the two | {one_right:.2f} |",
             f"| point error, both links right: median / p90 [cm] | "
             f"{100 * np.median(err[both]):.1f} / {100 * np.percentile(err[both], 90):.1f} |"
             if both.any() else "| point error | - |",
             f"| residual: single / pair, median [N m] | {np.median(single.residual):.3f} / "
             f"{np.median(out.residual):.3f} |"]  # fmt: skip
    emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
