"""The simulated arm7 log of the log tests, and writers of the vendors' layouts.

One MuJoCo (MJX) simulation of arm7 with known friction, offsets, velocity and torque noise
and a contact (the ``sim`` fixture of tests/conftest.py); each format is written the way its
vendor's tool writes it (libfranka's logToCSV header, named columns, broken rosbag2s), so the
readers are checked against the file layouts, not against their own writers."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

import momobs_jax as mo
from momobs_jax import logs

N_SAMPLES = 3000  # 3 s at 1 kHz
CONTACT = (2.2, 2.6)  # s: a smooth 25 N push on link 7
TRUE_FRICTION = dict(
    viscous=np.array([0.8, 0.8, 0.6, 0.6, 0.3, 0.3, 0.2]),
    coulomb=np.array([1.0, 1.2, 0.8, 0.9, 0.5, 0.4, 0.3]),
    offset=np.array([0.3, -0.2, 0.1, 0.25, -0.15, 0.1, 0.05]),
)


def simulated_log():
    """arm7 swinging every joint (velocities reverse), with friction + offsets, velocity noise
    (the paper's power) and torque noise, pushed on link 7 from 2.2 to 2.6 s; float64."""
    with jax.enable_x64(True):
        arm = mo.load_robot("arm7")
        true = logs.FrictionModel(**TRUE_FRICTION, stribeck=np.zeros(7), v_c=0.02)
        friction, offset = logs.to_simulation(true, N_SAMPLES)
        q0 = jnp.asarray(arm.mj_model.key_qpos[0])
        ref = mo.sinusoid_reference(q0, 0.3, jnp.linspace(0.4, 0.9, 7), N_SAMPLES, arm.dt)
        t = np.arange(N_SAMPLES) * arm.dt
        wrench = np.zeros((N_SAMPLES, 6))
        wrench[:, 0] = -np.asarray(mo.profiles.smooth_bump(t, CONTACT[0], 0.4, 25.0))
        run = mo.simulate(
            arm, ref, mo.Disturbance(offset, jnp.asarray(wrench)), jax.random.PRNGKey(3),
            noise=mo.Noise(velocity_power=50e-9, torque_std=0.01), friction=friction,
            wrench_body="link7",
        )  # fmt: skip
        run = jax.tree_util.tree_map(np.asarray, run)
    return SimpleNamespace(arm=arm, run=run, true=true, t=t, names=arm.joint_names)


def clean_log(sim) -> logs.JointLog:
    r = sim.run
    # the log's own estimate: the true contact torque (what a vendor's observer aims at)
    return logs.make_log(r.t, r.q_mes, r.qd_mes, r.tau_mes, r.tau_wrench, sim.names, "sim")


# --- CSV ------------------------------------------------------------------------------------
def franka_csv(path, log, sep=","):
    """A CSV as libfranka's franka::logToCSV writes it: time in ms, state then command."""

    def names(prefix, k):
        return [f"{prefix}[{i}]" for i in range(k)]

    header = ["time", "success_rate"]
    for f in ("state.q", "state.q_d", "state.dq", "state.dq_d", "state.tau_J",
              "state.tau_ext_hat_filtered", "cmd.q_d", "cmd.dq_d"):  # fmt: skip
        header += names(f, 7)
    header += names("cmd.O_T_EE_d", 16) + names("cmd.O_dP_EE_d", 6) + names("cmd.tau_J_d", 7)
    T = log.samples
    z7 = np.zeros((T, 7))
    body = np.concatenate(
        [np.round(log.t * 1e3)[:, None], np.ones((T, 1)), log.q, log.q, log.qd, z7, log.tau,
         log.tau_ext_ref, z7, z7, np.zeros((T, 16 + 6 + 7))], axis=1,
    )  # fmt: skip
    rows = [sep.join(header)] + [sep.join(f"{x:.17g}" for x in r) for r in body]
    path.write_text("\n".join(rows) + "\n")
    return path


# --- joints by name, broken bags, units against the robot's ranges, replay's outputs --------
ORDER = [3, 0, 6, 1, 5, 2, 4]  # a logger's column order, not the robot's


def named_csv(sim, path, log, order=ORDER):
    """A CSV whose columns hold the joints in ``order``, named in its mapping (TOML)."""
    cols = ["t"] + [f"{k}{i}" for k in ("q", "qd", "tau", "ext") for i in range(7)]
    body = np.concatenate(
        [log.t[:, None], log.q[:, order], log.qd[:, order], log.tau[:, order],
         log.tau_ext_ref[:, order]], axis=1,
    )  # fmt: skip
    np.savetxt(path, body, delimiter=",", header=",".join(cols), comments="", fmt="%.17g")
    mapping = path.with_suffix(".toml")
    joints = ", ".join(f'"{sim.names[i]}"' for i in order)
    mapping.write_text(
        '[csv]\ntime = "t"\nq = "q{i}"\nqd = "qd{i}"\ntau = "tau{i}"\n'
        f'tau_ext_ref = "ext{{i}}"\njoints = [{joints}]\n'
    )
    return path, mapping


def bag_cases(log, root):
    """Broken rosbag2s, each with the file its error must name: truncated, empty, corrupt
    (it opens, then a message fails) and missing storage files of both storages, a
    metadata.yaml that is not rosbag2's."""
    import shutil

    cases = []
    for storage in ("sqlite3", "mcap"):
        good = logs.write_rosbag(log, root / f"good_{storage}", storage=storage)
        store = next(p for p in good.iterdir() if p.suffix in (".db3", ".mcap"))
        data = store.read_bytes()
        trunc = root / f"trunc{store.suffix}"
        trunc.write_bytes(data[: len(data) // 2])
        empty = root / f"empty{store.suffix}"
        empty.write_bytes(b"")
        corrupt = root / f"corrupt{store.suffix}"
        k = int(0.6 * len(data))  # inside the messages: the index still opens
        corrupt.write_bytes(data[:k] + b"\xff" * 64 + data[k + 64 :])
        folder = root / f"truncated_{storage}"  # the storage file cut inside its folder
        shutil.copytree(good, folder)
        (folder / store.name).write_bytes(data[: len(data) // 3])
        missing = root / f"missing_{storage}"
        shutil.copytree(good, missing)
        (missing / store.name).unlink()
        garbage = root / f"garbage_{storage}"
        shutil.copytree(good, garbage)
        (garbage / "metadata.yaml").write_text("rosbag2: [1, 2\n  ::: {")
        cases += [(trunc, trunc), (empty, empty), (corrupt, corrupt),
                  (folder, folder / store.name), (missing, missing / store.name),
                  (garbage, garbage / "metadata.yaml")]  # fmt: skip
    return cases
