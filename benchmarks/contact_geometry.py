"""MJX simulation speed by contact geometry: mesh collision geoms against the options of
``momobs_jax.robots.edit.with_contact_geometry`` (fitted primitives, coarse hulls, only the
bodies a scenario needs), on the same arm pressing on the same sphere.

The mesh model is arm7 with each collision capsule replaced by a mesh of that capsule's
surface (``--vertices`` points, a convex hull MuJoCo computes at compile) and the links
colliding with each other (mesh-mesh pairs, as in a published model whose geoms keep MuJoCo's
default contype/conaffinity): the geometry of a published arm with convex collision meshes,
at arm7's dynamics. Compile and run are timed
separately (``block_until_ready``); the baseline in the same run is the mesh model.

    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python benchmarks/contact_geometry.py
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import momobs_jax as mo  # noqa: E402
from momobs_jax.robots import edit  # noqa: E402


def capsule_vertices(radius: float, half: float, ring: int, rows: int) -> np.ndarray:
    """Points on a capsule's surface along z: ``ring`` per circle, ``rows`` circles per cap."""
    pts = []
    for cap in (1.0, -1.0):
        for i in range(rows + 1):
            lat = 0.5 * np.pi * i / rows
            for j in range(ring if i < rows else 1):
                a = 2 * np.pi * j / ring
                r = radius * np.cos(lat)
                pts.append([r * np.cos(a), r * np.sin(a), cap * (half + radius * np.sin(lat))])
    return np.asarray(pts)


def mesh_arm(vertices: int) -> mo.Robot:
    """arm7 with its collision capsules as meshes of about ``vertices`` points each, every
    link colliding with the non-adjacent ones (MuJoCo's default contype = conaffinity = 1)."""
    arm = mo.load_robot("arm7")
    spec = edit.spec_of(arm)
    m = arm.mj_model
    ring = max(6, int(np.sqrt(vertices)))
    rows = max(2, vertices // (2 * ring))
    for gid, g in enumerate(spec.geoms):
        if g.type != mujoco.mjtGeom.mjGEOM_CAPSULE:
            continue
        radius, half = m.geom_size[gid, :2]
        pts = capsule_vertices(radius, half, ring, rows)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, m.geom_quat[gid])
        pts = pts @ rot.reshape(3, 3).T + m.geom_pos[gid]
        name = f"hull{gid}"
        spec.add_mesh(name=name, uservert=pts.ravel().tolist())
        g.type, g.meshname = mujoco.mjtGeom.mjGEOM_MESH, name
        g.pos, g.quat, g.fromto = [0, 0, 0], [1, 0, 0, 0], [np.nan] * 6
        g.contype, g.conaffinity = 1, 1  # links collide with each other, as published models do
    return mo.Robot.from_mj_model(spec.compile(), "arm7 (mesh collisions)", arm.source, spec)


def press(robot: mo.Robot, n: int):
    """The demo's contact: the arm moves link 7 down onto a sphere in its path."""
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    q0 = m.key_qpos[0]
    d.qpos[:] = q0
    mujoco.mj_forward(m, d)
    ee = d.site_xpos[robot.site_id("ee")]
    plant = mo.with_obstacle(robot, ee + np.array([0.03, 0, -0.09]), 0.04)
    # start already on the way down, so that every timed step is in contact
    q1 = q0 + np.array([0, 0.12, 0, 0, 0, 0, 0])
    ref = mo.smooth_move_reference(q0 + 0.8 * (q1 - q0), q1, n * robot.dt, n, robot.dt)
    return plant, ref


def time_one(robot: mo.Robot, n: int) -> dict:
    plant, ref = press(robot, n)
    dist = mo.no_disturbance(n, robot.nv)
    ctrl = mo.default_controller(plant)
    key = jax.random.PRNGKey(0)
    run = jax.jit(lambda k: mo.simulate(plant, ref, dist, k, controller=ctrl))
    t0 = time.perf_counter()
    compiled = run.lower(key).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj = jax.block_until_ready(compiled(key))
    t_run = time.perf_counter() - t0
    contact = np.abs(np.asarray(traj.truth.contact)).max(axis=1) > 1e-9
    return dict(
        compile_s=t_compile,
        step_ms=1e3 * t_run / n,
        contact_share=float(contact.mean()),
        peak_contact=float(np.abs(np.asarray(traj.truth.contact)).max()),
        ngeom=int(plant.mj_model.ngeom),
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--vertices", type=int, default=200)
    parser.add_argument("--x64", action="store_true")
    args = parser.parse_args()
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    mesh = mesh_arm(args.vertices)
    variants = {
        "mesh (as published)": mesh,
        "hull, 16 vertices": edit.with_contact_geometry(mesh, "hull", maxhullvert=16),
        "primitives (fitted capsules)": edit.with_contact_geometry(mesh, "primitives"),
        "none but link7 (+ sphere)": edit.with_contact_geometry(mesh, "none", keep=["link7"]),
    }
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, jax "
        f"{jax.__version__}, mujoco {mujoco.__version__}, {'float64' if args.x64 else 'float32'}; "
        f"{args.steps} steps in contact, meshes of ~{args.vertices} vertices"
    )
    base = None
    for name, robot in variants.items():
        r = time_one(robot, args.steps)
        base = base or r["step_ms"]
        print(
            f"{name:30s} compile {r['compile_s']:7.1f} s  step {r['step_ms']:9.3f} ms  "
            f"(x{base / r['step_ms']:7.1f})  in contact {100 * r['contact_share']:3.0f} %  "
            f"peak {r['peak_contact']:6.2f} N·m"
        )


if __name__ == "__main__":
    main()
