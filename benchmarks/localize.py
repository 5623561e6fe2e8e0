"""Localisation of one contact over C candidate points (issue 32's target: one 7-joint
sample over >= 1,000 candidates in <= 1 ms on the CPU, jitted and batched), against a
baseline in the same run: the same least squares per candidate in a Python loop with MuJoCo
C's ``mj_jac`` (what a single-trajectory implementation does); and the library's two
Jacobian forms: the static ancestor mask (one cross product per candidate and dof, the
default) against ``vmap(mjx.jac)`` per candidate.

    python benchmarks/localize.py [--spacing 0.022] [--samples 64] [--repeat 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from _common import emit, header, rounds

import momobs_jax as mo
from momobs_jax.contact.localize import samples_program


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spacing", type=float, default=0.022)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    arm = mo.load_robot("arm7")
    cand = mo.contact_candidates(arm, args.spacing)
    rng = np.random.default_rng(0)
    q = arm.mj_model.key_qpos[0] + rng.normal(0, 0.3, (args.samples, 7))
    tau = rng.normal(0, 2.0, (args.samples, 7))
    progs = {jac: samples_program(arm, cand, jac) for jac in ("mask", "mjx")}

    def batched(k, jac="mask"):
        out = progs[jac](jnp.asarray(q[:k]), jnp.asarray(tau[:k]), 0.5, 1e-6)
        jax.block_until_ready(out)

    m, d = arm.mj_model, mujoco.MjData(arm.mj_model)
    jacp = np.zeros((3, 7))

    def loop():  # one sample, candidate by candidate
        d.qpos[:] = q[0]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        best = np.inf
        for b, p in zip(cand.body, cand.point, strict=True):
            x = d.xpos[b] + d.xmat[b].reshape(3, 3) @ p
            mujoco.mj_jac(m, d, jacp, None, x, int(b))
            f = np.linalg.lstsq(jacp.T, tau[0], rcond=None)[0]
            best = min(best, float(np.linalg.norm(jacp.T @ f - tau[0])))
        return best

    for jac in progs:
        batched(1, jac)
        batched(args.samples, jac)  # compile both shapes
    fns = {"one sample, jitted (ancestor mask)": (lambda: batched(1), 1),
           f"{args.samples} samples in one call, jitted (ancestor mask)": (
               lambda: batched(args.samples), args.samples),
           "one sample, jitted (vmap(mjx.jac) per candidate)": (lambda: batched(1, "mjx"), 1),
           f"{args.samples} samples in one call, jitted (vmap(mjx.jac))": (
               lambda: batched(args.samples, "mjx"), args.samples),
           "one sample, Python loop over candidates (mj_jac + lstsq)": (loop, 1)}  # fmt: skip
    times = rounds({k: fn for k, (fn, _) in fns.items()}, args.repeat)
    best = {k: times[k] / count for k, (_, count) in fns.items()}
    base = best["one sample, Python loop over candidates (mj_jac + lstsq)"]
    cmd = "python benchmarks/localize.py " + " ".join(sys.argv[1:])
    lines = [header("float32", cmd.strip()), "",
             f"arm7, {len(cand.body)} candidates (spacing {args.spacing:g} m)", "",
             "| path | ms per sample | candidates x samples per s | x the loop |",
             "|---|---|---|---|"]  # fmt: skip
    for name, t in best.items():
        lines.append(f"| {name} | {1e3 * t:.3f} | {len(cand.body) / t:.3g} | {base / t:.0f} |")
    emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
