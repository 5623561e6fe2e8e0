"""Time a 1-second arm7 simulation at 1 kHz with N noise seeds (vmapped MJX worlds).

Compile and run are timed separately (``block_until_ready``); the baseline in the same run
is MuJoCo's C library stepping the same model (single thread, one world at a time).

    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python benchmarks/sim_cpu.py --seeds 64
"""

from __future__ import annotations

import argparse
import os
import platform
import time

# MJX on the CPU with jax 0.10 needs this flag (docs/environment.md); newer jaxlibs reject it, so an
# XLA_FLAGS already set (even empty, as benchmarks/device.sh does) is left alone
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import momobs_jax as mo  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=64)
    parser.add_argument("--seconds", type=float, default=1.0)
    parser.add_argument("--x64", action="store_true")
    args = parser.parse_args()
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    robot = mo.load_robot("arm7")
    n = int(round(args.seconds / robot.dt))
    q0 = robot.mj_model.key_qpos[0]
    ref = mo.sinusoid_reference(q0, np.array([0.3, 0.2, 0, 0.2, 0, 0, 0]), 0.5, n, robot.dt)
    dist = mo.no_disturbance(n, 7)
    keys = jax.random.split(jax.random.PRNGKey(0), args.seeds)
    controller = mo.default_controller(robot)

    @jax.jit
    def run(keys):
        sim = jax.vmap(
            lambda k: mo.simulate(robot, ref, dist, k, controller=controller, noise=mo.PAPER_NOISE)
        )
        return sim(keys)

    t0 = time.perf_counter()
    compiled = run.lower(keys).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(keys))
    t_run = time.perf_counter() - t0

    # baseline: MuJoCo C, same model, same number of steps per world, no controller
    m = robot.mj_model
    d = mujoco.MjData(m)
    t0 = time.perf_counter()
    for _ in range(min(args.seeds, 8)):
        mujoco.mj_resetDataKeyframe(m, d, 0)
        for _ in range(n):
            mujoco.mj_step(m, d)
    t_c = (time.perf_counter() - t0) / min(args.seeds, 8) * args.seeds

    steps = args.seeds * n
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} on {jax.devices()[0].platform}, "
        f"{'float64' if args.x64 else 'float32'}"
    )
    print(
        f"arm7, {args.seconds:g} s at 1 kHz, {args.seeds} seeds: compile {t_compile:.1f} s, "
        f"run {t_run:.2f} s ({steps / t_run:.3g} steps/s, "
        f"{args.seeds * args.seconds / t_run:.3g} simulated s per wall s)"
    )
    print(
        f"MuJoCo C baseline (mj_step, 1 thread): {t_c:.2f} s ({steps / t_c:.3g} steps/s); "
        f"MJX/C time ratio {t_run / t_c:.2f}"
    )


if __name__ == "__main__":
    main()
