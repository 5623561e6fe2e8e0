"""`make wheel-check`'s smoke test, run by the venv the wheel was installed into, from outside
the source tree: the package and its data files come from the wheel, the observers run, the
bundled arm loads, and the `momobs` command has its subcommands."""

import importlib.metadata
import importlib.resources
import os
import sys
from pathlib import Path

import jax.numpy as jnp

import momobs_jax as mo

where = Path(mo.__file__).resolve()
site = Path(sys.prefix).resolve()
assert site in where.parents and "site-packages" in where.parts, f"not the wheel's: {where}"

assert (importlib.resources.files("momobs_jax.robots") / "models" / "arm7.xml").is_file()
studies = importlib.resources.files("momobs_jax.studies")
assert (studies / "demo.toml").is_file()
assert (studies / "tuned" / "arm7_contact_impact.json").is_file()
try:  # the tuning code is part of the package; the repository's top-level tuning/ holds configs
    import tuning  # noqa: F401
except ModuleNotFoundError:
    pass
else:
    raise AssertionError("a top-level 'tuning' module was installed")
from momobs_jax.apps.cli import build_parser  # noqa: E402

scripts = {e.name for e in importlib.metadata.entry_points(group="console_scripts")}
assert "momobs" in scripts, scripts
parser = build_parser()  # every subcommand parses (none runs)
for argv in (["demo"], ["study", "s.toml", "--out", "o"], ["tune", "t.toml", "--out", "o"],
             ["replay", "log.csv", "--robot", "arm7", "--gains", "g.json"],
             ["export", "g.json", "--to", "json"]):  # fmt: skip
    assert callable(parser.parse_args(argv).handler), argv

robot = mo.point_mass(1.0)
n, dt = 1000, 1e-3
tau_ext = jnp.where(jnp.arange(n) * dt >= 0.1, 20.0, 0.0)[:, None]
qd = jnp.cumsum(tau_ext, axis=0) * dt - tau_ext * dt
inputs = robot.observer_input(jnp.zeros_like(qd), qd, jnp.zeros_like(qd))
est = mo.observe(mo.SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0), inputs, dt)
assert abs(float(est.tau_ext[500, 0]) - 20.0) < 0.2, float(est.tau_ext[500, 0])

arm = mo.load_robot("arm7")
assert arm.nv == 7

# the MuJoCo C simulator's source ships in the wheel and builds against the installed mujoco
import jax  # noqa: E402

from momobs_jax.sim import native  # noqa: E402

assert native.SOURCE.is_file(), native.SOURCE
assert native.available(), "the MuJoCo C simulator does not build from the wheel"
ref = mo.hold_reference(jnp.zeros(1), 200)
traj, _ = native.simulate_batch(robot, ref, mo.no_disturbance(200, 1), jax.random.PRNGKey(0)[None])
mjx = mo.simulate(robot, ref, mo.no_disturbance(200, 1), jax.random.PRNGKey(0))
assert float(abs(traj.q[0] - mjx.q).max()) < 1e-6
print(
    f"wheel OK: momobs-jax {importlib.metadata.version('momobs-jax')} from {where.parent}, "
    f"jax {importlib.metadata.version('jax')}, mujoco {importlib.metadata.version('mujoco')}, "
    f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
)
