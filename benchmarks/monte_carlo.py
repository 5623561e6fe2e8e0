"""The full Monte Carlo pipeline on arm7: MJX simulation + noise + observers + metrics.

S noise seeds of one scenario (arm7 hit by a padded impact, then pressing on a sphere)
are simulated with MJX (vmapped worlds, the PD controller acting on the noisy
measurements); each seed's observer inputs (M, beta, p) are computed once and shared by
all B SOSML gain sets; :func:`momobs_jax.observe_stats` accumulates tracking, noise,
detection and false-alarm statistics in the time loop (the fused kernel on a GPU); the
metrics are reduced over seeds per gain set. Wall time is measured from the first call,
compilation included, then once more warm. Baseline in the same run: MuJoCo's C library
stepping the same model (``mj_step``, one thread).

    python benchmarks/monte_carlo.py --gains 10000 --seeds 1000 --duration 2.0   # the GPU target
    python benchmarks/monte_carlo.py --gains 100 --seeds 8 --duration 0.5        # make bench

Prints a markdown table (and writes it to --out if given).
"""

from __future__ import annotations

import argparse
import os
import time

# MJX on the CPU with jax 0.10 needs this flag (docs/environment.md); newer jaxlibs reject it, so an
# XLA_FLAGS already set (even empty, as benchmarks/device.sh does) is left alone
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit, header  # noqa: E402

import momobs_jax as mo  # noqa: E402
from momobs_jax.sim import native  # noqa: E402
from momobs_jax.sim import scenarios as _scenarios  # noqa: E402
from momobs_jax.studies.runner import simulate_seed, simulate_seeds  # noqa: E402

THRESHOLD = 3.0  # N·m, the paper's collision threshold
IMPACT_T0, CONTACT_T0 = 0.45, 0.7


def random_gains(B, seed=0):
    """B SOSML gain sets around the paper's set 1 (log-uniform, per joint)."""
    rng = np.random.default_rng(seed)
    u = lambda lo, hi: np.exp(rng.uniform(np.log(lo), np.log(hi), (B, 7)))  # noqa: E731
    S1 = u(20.0, 400.0)
    g = mo.SOSMLGains(S1, 1.8 * np.sqrt(S1) * u(0.5, 2.0), u(50.0, 5000.0), u(5.0, 200.0))
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), g)


def windows(t, scenario):
    """The weights from the built scenario's own event times: quiet once settled and before
    the first event, the impact's 50 ms detection window, and tracking from 0.5 s after the
    press's ramp has ended (after the impact, for the impact alone)."""
    t0, t1 = scenario.impact
    quiet = (t > 0.2) & (t < scenario.event_t0)  # settled, before the impact
    onset = (t >= t0) & (t < t0 + 0.05)  # the impact's detection window
    track = t >= (scenario.press[1] if scenario.press else t1) + 0.5  # the sustained contact
    return [jnp.asarray(w, jnp.float32) for w in (track, quiet, onset)]


def pipeline(robot, scenario, B, S, fused, simulator="mjx"):
    """Build the two stages (the simulation on MJX, jitted, or on MuJoCo C threads); return
    ``run() -> (summary, timings)``."""
    controller = mo.default_controller(scenario.plant)
    t = np.arange(scenario.reference.q.shape[0]) * robot.dt
    track, quiet, onset = windows(t, scenario)
    k0 = int(round(scenario.impact[0] / robot.dt))

    @jax.jit
    def simulate_mjx(keys):
        def one(key):
            traj, inputs = simulate_seed(scenario, robot, controller, key)
            return inputs, traj.tau_ext.astype(jnp.float32)

        return jax.vmap(one)(keys)

    def simulate_c(keys):  # float64 in C, then float32 on the device, as studies do
        traj, inputs = simulate_seeds(scenario, robot, controller, keys, "mujoco")
        return inputs, jnp.asarray(traj.tau_ext, jnp.float32)

    simulate = simulate_c if simulator == "mujoco" else simulate_mjx

    @jax.jit
    def observe(gains, inputs, truth):
        st = mo.observe_stats(gains, inputs, truth, track, quiet, robot.dt, onset=onset,
                              threshold=THRESHOLD, fused=fused)  # fmt: skip
        m = mo.stats_metrics(st, track, quiet, k0, robot.dt)  # (S, B, n) each
        detected = jnp.any(jnp.isfinite(m["delay"]), axis=-1)  # (S, B): any joint
        delay = jnp.min(m["delay"], axis=-1)
        return {
            "rmse": jnp.mean(m["rmse"], axis=0),  # (B, n), mean over seeds
            "noise_std": jnp.mean(m["noise_std"], axis=0),
            "false_alarm": jnp.mean(m["false_alarm"], axis=0),
            "detection_rate": jnp.mean(detected, axis=0),  # (B,)
            "delay_median": jnp.nanmedian(jnp.where(detected, delay, jnp.nan), axis=0),
        }

    keys = jax.random.split(jax.random.PRNGKey(0), S)
    gains = random_gains(B)

    def run():
        times = {}
        t0 = time.perf_counter()
        inputs, truth = jax.block_until_ready(simulate(keys))
        times["sim"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        summary = jax.block_until_ready(observe(gains, inputs, truth))
        times["observe"] = time.perf_counter() - t1
        times["total"] = time.perf_counter() - t0
        return summary, times

    return run


def mujoco_c_baseline(robot, scenario, n_steps, worlds=4):
    """Seconds per world of ``n_steps`` ``mj_step`` on the same plant model (one thread)."""
    m = scenario.plant.mj_model
    d = mujoco.MjData(m)
    t0 = time.perf_counter()
    for _ in range(worlds):
        mujoco.mj_resetDataKeyframe(m, d, 0)
        for _ in range(n_steps):
            mujoco.mj_step(m, d)
    return (time.perf_counter() - t0) / worlds


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", type=int, default=100)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--duration", type=float, default=0.5)
    ap.add_argument("--fused", choices=["auto", "yes", "no"], default="auto")
    ap.add_argument(
        "--scenario",
        choices=["impact_contact", "impact"],
        default="impact_contact",
        help="impact_contact: impact, then pressing on a sphere (MJX contacts)",
    )
    ap.add_argument("--cache", default=None, help="persistent compilation cache folder")
    ap.add_argument(
        "--simulator",
        choices=["mjx", "mujoco"],
        default="mjx",
        help="the plant on MJX (jitted) or on MuJoCo C threads (sim/native.py)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    fused = {"auto": None, "yes": True, "no": False}[args.fused]
    cached = args.cache and os.path.isdir(args.cache) and bool(os.listdir(args.cache))
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    t_start = time.perf_counter()
    robot = mo.load_robot("arm7")
    spec = {"name": args.scenario, "type": args.scenario, "peak": 30.0, "duration": 0.02,
            "t0": IMPACT_T0}  # fmt: skip
    if args.scenario == "impact_contact":
        spec["contact_t0"] = CONTACT_T0
    scenario = _scenarios.build(robot, spec, args.duration, 50e-9)
    t = np.arange(scenario.reference.q.shape[0]) * robot.dt
    if not np.any(np.asarray(windows(t, scenario)[0])):
        raise SystemExit(f"--duration {args.duration}: the tracking window (0.5 s after the last "
                         "event) is empty; give a longer duration")  # fmt: skip
    run = pipeline(robot, scenario, args.gains, args.seeds, fused, args.simulator)
    summary, cold = run()
    cold["total"] = time.perf_counter() - t_start  # model loading and compilation included
    summary, warm = run()
    T = scenario.reference.q.shape[0]
    c_world = mujoco_c_baseline(robot, scenario, T)
    lane_steps = args.gains * args.seeds * T
    sim_s = args.seeds * args.duration
    used = fused if fused is not None else jax.default_backend() == "gpu"
    sim_name = (
        f"MuJoCo C ({native.default_threads()} threads)" if args.simulator == "mujoco" else "MJX"
    )
    best = int(jnp.argmin(jnp.mean(summary["rmse"], axis=1) + jnp.mean(summary["noise_std"], 1)))
    lines = [
        header(
            f"mujoco {mujoco.__version__}, float32",
            f"python benchmarks/monte_carlo.py --gains {args.gains} --seeds {args.seeds} "
            f"--duration {args.duration} --fused {args.fused} --scenario {args.scenario} "
            f"--simulator {args.simulator}"
            + (
                f" --cache {args.cache} ({'warm' if cached else 'empty'} cache)"
                if args.cache
                else ""
            ),
        ),
        "",
        f"arm7, impact (30 N, 20 ms at {IMPACT_T0} s)"
        + (f" then a sustained contact from {CONTACT_T0} s" if args.scenario != "impact" else "")
        + f", {args.duration:g} s at 1 kHz ({T} samples), velocity noise 50 nW; "
        f"{args.gains} SOSML gain sets x {args.seeds} seeds = {lane_steps:.1e} lane-steps; "
        f"observer path: {'fused kernel' if used else 'vmap(lax.scan)'}.",
        "",
        "| stage | first call (compile incl.) s | warm s | rate (warm) |",
        "|---|---|---|---|",
        f"| {sim_name} simulation + noise + observer inputs ({args.seeds} worlds) "
        f"| {cold['sim']:.2f} "
        f"| {warm['sim']:.2f} | {sim_s / warm['sim']:.3g} simulated s / wall s |",
        f"| observers + metrics ({args.gains} x {args.seeds} lanes) | {cold['observe']:.2f} "
        f"| {warm['observe']:.2f} | {lane_steps / warm['observe']:.3g} lane-steps/s |",
        f"| whole pipeline | {cold['total']:.2f} (from model load) | {warm['total']:.2f} "
        f"| {sim_s / warm['total']:.3g} simulated s / wall s, {args.gains} gain sets each |",
        f"| baseline: MuJoCo C mj_step, 1 thread, same plant ({args.seeds} worlds) | - "
        f"| {c_world * args.seeds:.2f} | {args.duration / c_world:.3g} simulated s / wall s "
        f"(x{os.cpu_count()} cores ideal: {os.cpu_count() * args.duration / c_world:.3g}) |",
        "",
        f"{sim_name} simulation vs MuJoCo C (1 thread, simulation only): "
        f"{c_world * args.seeds / warm['sim']:.2g}x; the C baseline steps the bare plant (no "
        f"controller, noise, observers or metrics).",
        f"Best gain set by mean RMSE + noise std: #{best}: rmse "
        f"{float(jnp.mean(summary['rmse'][best])):.3f} N·m, noise std "
        f"{float(jnp.mean(summary['noise_std'][best])):.3f} N·m, impact detected in "
        f"{100 * float(summary['detection_rate'][best]):.0f} % of seeds; over all gain sets "
        f"{100 * float(jnp.mean(summary['detection_rate'])):.0f} % detected, false-alarm "
        f"rate {float(jnp.mean(summary['false_alarm'])):.2e}.",
        "",
    ]
    table = "\n".join(lines)
    emit(table, args.out)


if __name__ == "__main__":
    main()
