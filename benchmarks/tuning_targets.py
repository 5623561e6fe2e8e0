"""The tuning targets of issue 36, measured: ``momobs tune`` on both shipped configs, explicit
and implicit SOSML, each from a new process (``momobs tune ... --discretization``), then on a
simulated 500 Hz robot log.

Per run: the paper's set 1 and the tuned exact loss (the same problem, the same observer
form), their ratio (target <= 0.8), every joint certified and Euler-stable, the wall time
from the new process's start (target: arm7 within 5 min on this 2-core CPU, 30 s on a GPU), the price of the guarantee
(the best certified loss at each fraction of the Lipschitz bound, then unconstrained) and the
tuned first-order observer's loss. The log: arm7 swinging every joint with unmodelled friction
(viscous + Coulomb with a smooth sign of width 0.2 rad/s), the paper's velocity noise,
resampled to 500 Hz and written as a CSV; tuned with its first 3 s as the quiet stretch,
friction identified, and injected bumps of 2-10 N·m over 0.05-0.3 s (d2 = pi 10 / 0.05 =
628 N·m/s), as the issue's held-out rosbag.

    python benchmarks/tuning_targets.py --out out/bench/tuning_targets.md [--skip-log]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import numpy as np  # noqa: E402
from _common import emit, header  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ("point_mass", "arm7_contact_impact")


def momobs_tune(config, out, cwd, *extra) -> tuple[float, str]:
    """``momobs tune CONFIG --out OUT`` in a new process, through ``tune_end_to_end.py`` (the
    command's own ``tune_from_config``; it runs where the package is not installed, as on
    the GPU machine): (wall s from the process's start, its output)."""
    script = Path(__file__).with_name("tune_end_to_end.py")
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, str(script), str(config), "--out", str(out), *extra],
                          cwd=cwd, capture_output=True, text=True)  # fmt: skip
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"tuning {config} failed:\n{done.stdout}\n{done.stderr}")
    return wall, done.stdout


def row(name: str, form: str, wall: float, data: dict) -> dict:
    price = data.get("price_of_guarantee") or {}
    return {
        "run": name,
        "form": form,
        "set1": data["loss_before"],
        "tuned": data["loss_after"],
        "ratio": data["loss_after"] / data["loss_before"],
        "certified": all((data.get("certificate") or {}).get("ok") or [False]),
        "euler": None if data["euler_stable"] is None else all(data["euler_stable"]),
        "wall": wall,
        "price": list(zip(price.get("d2_fraction", []), price.get("loss", []), strict=True)),
        "d2": max(data["delta"]["d2"]),
        "fo": (data.get("first_order") or {}).get("loss_after"),
        "best_start": data.get("best_start_name"),
    }


def simulated_log(folder: Path) -> Path:
    """The 500 Hz CSV log (module docstring) and its mapping; returns the config's path."""
    import jax
    import jax.numpy as jnp

    import momobs_jax as mo

    arm = mo.load_robot("arm7")
    n_samples = 6000
    q0 = jnp.asarray(arm.mj_model.key_qpos[0])
    ref = mo.sinusoid_reference(q0, 0.3, jnp.linspace(0.3, 0.8, 7), n_samples, arm.dt)
    friction = mo.Friction(viscous=jnp.asarray([0.8, 0.8, 0.5, 0.5, 0.3, 0.3, 0.2]),
                           coulomb=jnp.asarray([1.5, 1.5, 1.0, 1.0, 0.5, 0.5, 0.3]),
                           v_c=0.2)  # fmt: skip
    run = mo.simulate(arm, ref, mo.no_disturbance(n_samples, 7), jax.random.PRNGKey(5),
                      noise=mo.PAPER_NOISE, friction=friction)  # fmt: skip
    keep = slice(None, None, 2)  # 1 kHz -> 500 Hz
    t, q, qd, tau = (np.asarray(x)[keep] for x in (run.t, run.q_mes, run.qd_mes, run.tau_mes))
    cols = ["stamp"] + [f"{s}{i}" for s in ("pos", "vel", "eff") for i in range(1, 8)]
    body = np.concatenate([t[:, None], q, qd, tau], axis=1)
    lines = [",".join(cols)] + [",".join(f"{x:.17g}" for x in r) for r in body]
    (folder / "arm.csv").write_text("\n".join(lines) + "\n")
    (folder / "columns.toml").write_text(
        '[csv]\ntime = "stamp"\nq = "pos{i}"\nqd = "vel{i}"\ntau = "eff{i}"\nindex_base = 1\n'
        f"joints = {list(arm.joint_names)}\n".replace("'", '"')
    )
    cfg = folder / "log.toml"
    cfg.write_text(
        '[log]\npath = "arm.csv"\nformat = "csv"\nmapping = "columns.toml"\nrobot = "arm7"\n'
        'quiet = [[0.0, 3.0]]\nfriction = "identify"\ncontacts = 8\nbumps = 2\n'
        '[observer]\nkind = "SOSML"\nsafety = [1.05, 1.5]\nprice_levels = [0.1, 0.03, 0.01, 0.0]\n'
        "[optimizer]\nsteps = 100\npatience = 30\n"
    )
    return cfg


def table(rows: list[dict]) -> list[str]:
    lines = [
        "| run | form | set 1 loss | tuned loss | tuned / set 1 | certified | Euler-stable "
        "| best start | tuned FO loss | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['run']} | {r['form']} | {r['set1']:.4g} | {r['tuned']:.4g} | {r['ratio']:.3f} "
            f"| {r['certified']} | {'-' if r['euler'] is None else r['euler']} "
            f"| {r['best_start']} | {'-' if r['fo'] is None else format(r['fo'], '.4g')} "
            f"| {r['wall']:.0f} |"
        )
    lines += ["", "Price of the guarantee (the best exact loss certified at each bound d2 "
              "[N·m/s]; free: unconstrained):", ""]  # fmt: skip
    for r in rows:
        parts = [("free" if f is None else format(f * r["d2"], ".3g")) + f": {x:.4g}"
                 for f, x in r["price"]]  # fmt: skip
        lines.append(f"- {r['run']} ({r['form']}, d2 = {r['d2']:.3g} N·m/s): " + ", ".join(parts))
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="write the table here too")
    ap.add_argument("--skip-log", action="store_true", help="the shipped configs only")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in CONFIGS:
            for form in ("explicit", "implicit"):
                out = Path(tmp) / f"{name}_{form}"
                cfg = ROOT / "tuning" / "configs" / f"{name}.toml"
                wall, _ = momobs_tune(cfg, out, ROOT, "--discretization", form)
                rows.append(row(name, form, wall, json.loads((out / "gains.json").read_text())))
                r = rows[-1]
                print(f"{name} {form}: {r['set1']:.4g} -> {r['tuned']:.4g} in {wall:.0f} s",
                      flush=True)  # fmt: skip
        if not args.skip_log:
            folder = Path(tmp) / "log"
            folder.mkdir()
            cfg = simulated_log(folder)
            wall, printed = momobs_tune(cfg, folder / "out", folder)
            rows.append(row("500 Hz log", "explicit", wall,
                            json.loads((folder / "out" / "gains.json").read_text())))  # fmt: skip
            print(printed)
    checks = []
    for name in CONFIGS:
        ex, im = (next(r for r in rows if r["run"] == name and r["form"] == f)
                  for f in ("explicit", "implicit"))  # fmt: skip
        checks.append(
            f"- {name}: explicit {ex['ratio']:.3f} x set 1, implicit {im['ratio']:.3f} x set 1 "
            f"(target <= 0.8); implicit {im['tuned']:.4g} <= explicit {ex['tuned']:.4g}: "
            f"{im['tuned'] <= ex['tuned']}; against the tuned FO ({ex['fo']:.4g}): explicit "
            f"{ex['tuned'] / ex['fo']:.2f}x, implicit {im['tuned'] / ex['fo']:.2f}x"
        )
    lines = [header("float32", "python benchmarks/tuning_targets.py"), "", *table(rows), "",
             *checks]  # fmt: skip
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
