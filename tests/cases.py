"""Shared test cases: a tiny study and its TOML, the CLI in this process, a point mass
pushed by a step, a robot model folder with an include, the one-line error check."""

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import momobs_jax as mo
from momobs_jax.apps import cli

ROOT = Path(__file__).resolve().parents[1]  # the repository
DATA = ROOT / "tests" / "data"  # robot models the tests load
DT = 1e-3


# --- studies ------------------------------------------------------------------------------
TINY = {
    "study": {"robot": "point_mass", "duration": 0.4, "seeds": 6, "chunk": 2, "settle": 0.1,
              "track_after": 0.1, "thresholds": [0.5]},
    "scenarios": [{"name": "bump", "type": "joint_bump", "amplitude": 3.0, "width": 0.1,
                   "t0": 0.2}],
    "gains": {"FO25": {"K": 25.0}, "set1": {"S1": 80.0, "T1": 17.9, "S2": 1600.0, "T2": 80.0}},
}  # fmt: skip


def tiny(**study):
    raw = json.loads(json.dumps(TINY))
    raw["study"].update(study)
    return raw


def toml_text(raw) -> str:
    """A study config as TOML (the subset these tests use)."""

    def value(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, float) and not np.isfinite(v):
            return "nan" if np.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(v)

    lines = ["[study]"] + [f"{k} = {value(v)}" for k, v in raw["study"].items()]
    for sc in raw["scenarios"]:
        lines += ["[[scenarios]]"] + [f"{k} = {value(v)}" for k, v in sc.items()]
    for name, table in raw["gains"].items():
        lines += [f"[gains.{name}]"] + [f"{k} = {value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def cli_run(args, capsys):
    """``momobs ...`` in this process: exit code and the stderr lines."""
    rc = cli.main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


# 4. a robot file: its content is the study, not its path
PM_MAIN = """<mujoco model="pm">
  <option gravity="0 0 0" timestep="0.001" integrator="Euler"/>
  <worldbody><body name="mass"><joint name="x" type="slide" axis="1 0 0"/>
    <include file="geom.xml"/></body></worldbody>
</mujoco>
"""
PM_GEOM = '<mujoco><geom type="sphere" size="0.05" mass="{mass}"/></mujoco>\n'


def robot_folder(where: Path) -> Path:
    where.mkdir(parents=True)
    (where / "pm.xml").write_text(PM_MAIN)
    (where / "geom.xml").write_text(PM_GEOM.format(mass=1.0))
    return where / "pm.xml"


def one_line(err) -> str:
    text = str(err.value if hasattr(err, "value") else err)
    assert "\n" not in text.strip(), text
    return text


def step_inputs(T=3000, amplitude=20.0, t_step=0.1):
    """A point mass pushed by a step (explicit Euler, the observers' exact plant)."""
    t = np.arange(T) * DT
    tau_e = np.where(t >= t_step, amplitude, 0.0)
    p = np.concatenate([[0.0], np.cumsum(tau_e[:-1]) * DT])[:, None]
    z = jnp.zeros((T, 1), jnp.float32)
    return mo.ObserverInput(z, z, jnp.asarray(p, jnp.float32)), tau_e


def exact_proof(g, d, P, tau) -> bool:
    """The certificate ``(P, tau)`` of one SOSML gain set checked in exact rational arithmetic
    from its float64 inputs, in the caller's units (module docstring of momobs_jax.theory.
    certify): ``P > 0``, every vertex block ``Q1 + moved(Q2) + tau M < 0`` and ``Q2'[1:, 1:]
    < 0``, by Sylvester's criterion (leading principal minors)."""
    from fractions import Fraction as F
    from itertools import product

    def minors_positive(A):  # A symmetric, exact: leading minors > 0
        n = len(A)
        for m in range(1, n + 1):
            B = [row[:m] for row in A[:m]]
            det = F(0)
            if m == 1:
                det = B[0][0]
            elif m == 2:
                det = B[0][0] * B[1][1] - B[0][1] * B[1][0]
            else:
                det = (B[0][0] * (B[1][1] * B[2][2] - B[1][2] * B[2][1])
                       - B[0][1] * (B[1][0] * B[2][2] - B[1][2] * B[2][0])
                       + B[0][2] * (B[1][0] * B[2][1] - B[1][1] * B[2][0]))  # fmt: skip
            if det <= 0:
                return False
        return True

    k = [F(float(x)) for x in (g.T1, g.T2, g.S1, g.S2)]
    dd = [F(float(x)) for x in (d[0], d[2], d[1], d[3])]  # k1..k4 perturbed by d1, d3, d2, d4
    Pm = [[F(float(P[i][j])) for j in range(3)] for i in range(3)]
    Pm = [[(Pm[i][j] + Pm[j][i]) / 2 for j in range(3)] for i in range(3)]
    if not minors_positive(Pm):
        return False
    mul = lambda A, B: [[sum(A[i][m] * B[m][j] for m in range(3)) for j in range(3)]  # noqa: E731
                        for i in range(3)]  # fmt: skip
    tr = lambda A: [[A[j][i] for j in range(3)] for i in range(3)]  # noqa: E731
    for v, signs in enumerate(product((-1, 1), repeat=4)):
        k1, k2, k3, k4 = (ki - si * di for ki, si, di in zip(k, signs, dd, strict=True))
        A1 = [[-k1 / 2, F(0), F(1, 2)], [F(0), -k1, F(0)], [-k3, F(0), F(0)]]
        A2 = [[-k2 / 2, F(0), F(0)], [F(0), -k2, F(1)], [F(0), -k4, F(0)]]
        Q1 = [[a + b for a, b in zip(r1, r2, strict=True)] for r1, r2 in
              zip(mul(tr(A1), Pm), mul(Pm, A1), strict=True)]  # fmt: skip
        Q2 = [[a + b for a, b in zip(r1, r2, strict=True)] for r1, r2 in
              zip(mul(tr(A2), Pm), mul(Pm, A2), strict=True)]  # fmt: skip
        t = F(float(tau[v]))
        moved = [[F(0), Q2[0][0] / 2, F(0)], [Q2[0][0] / 2, 2 * Q2[0][1], Q2[0][2]],
                 [F(0), Q2[0][2], F(0)]]  # fmt: skip
        Q = [[Q1[i][j] + moved[i][j] + (t if {i, j} == {0, 1} else 0) for j in range(3)]
             for i in range(3)]  # fmt: skip
        if t < 0 or not minors_positive([[-x for x in row] for row in Q]):
            return False
        if signs[0] < 0 and signs[2] < 0:
            if not minors_positive([[-Q2[i][j] for j in (1, 2)] for i in (1, 2)]):
                return False
    return True
