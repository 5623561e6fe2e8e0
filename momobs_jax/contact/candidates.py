"""Candidate contact points: points on each link's collision geometry, with outward normals,
in the link's frame (numpy, once per robot).

Primitives are sampled on their surfaces with a spacing of about ``spacing`` m: spheres and
ellipsoids on a Fibonacci lattice, capsules and cylinders on rings along the axis (and
hemispheres or caps), boxes on a grid per face; a mesh gives its vertices, the normal the
mean of its faces' there. Planes, height fields and geoms of the world body are left out (a
contact there is not on the robot). Geoms that never collide (``contype = conaffinity = 0``,
visual meshes) are left out unless a link has no other geometry.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from momobs_jax.robots.robot import Robot

_G = mujoco.mjtGeom
SPHERE, CAPSULE, ELLIPSOID = int(_G.mjGEOM_SPHERE), int(_G.mjGEOM_CAPSULE), int(_G.mjGEOM_ELLIPSOID)
CYLINDER, BOX, MESH = int(_G.mjGEOM_CYLINDER), int(_G.mjGEOM_BOX), int(_G.mjGEOM_MESH)
_PRIMITIVES = {SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH}


class Candidates(NamedTuple):
    """``C`` candidate points: ``body`` ``(C,)`` ids, ``point`` and ``normal`` ``(C, 3)`` in
    the body's frame (m; the normal outward, unit)."""

    body: np.ndarray
    point: np.ndarray
    normal: np.ndarray


def _fibonacci(k: int) -> np.ndarray:
    """``k`` nearly uniform unit vectors."""
    i = np.arange(k) + 0.5
    z = 1.0 - 2.0 * i / k
    phi = np.pi * (1.0 + 5**0.5) * i
    r = np.sqrt(1.0 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _ring(k: int) -> np.ndarray:
    a = 2 * np.pi * np.arange(k) / k
    return np.stack([np.cos(a), np.sin(a), np.zeros(k)], axis=1)


def _surface(kind: int, size, spacing: float, mesh=None):
    """Points and outward normals of one geom, in the geom's frame."""
    if kind == SPHERE or kind == ELLIPSOID:
        radii = np.full(3, size[0]) if kind == SPHERE else size[:3]
        k = max(12, int(4 * np.pi * np.mean(radii) ** 2 / spacing**2))
        u = _fibonacci(k)
        n = u / radii**2  # the ellipsoid's normal at radii * u
        return radii * u, n / np.linalg.norm(n, axis=1, keepdims=True)
    if kind in (CAPSULE, CYLINDER):
        r, h = size[0], size[1]  # radius, half-length along z
        k = max(8, int(2 * np.pi * r / spacing))
        rings = np.linspace(-h, h, max(2, int(2 * h / spacing) + 1))
        ring = _ring(k)
        pts = [ring * r + [0, 0, z] for z in rings]
        nrm = [ring for _ in rings]
        if kind == CAPSULE:
            cap = _fibonacci(max(8, int(2 * np.pi * r**2 / spacing**2) * 2))
            for sign in (1.0, -1.0):
                half = cap[sign * cap[:, 2] > 0]
                pts.append(half * r + [0, 0, sign * h])
                nrm.append(half)
        else:
            grid = np.arange(-r, r + 1e-12, spacing)
            disc = [(x, y) for x in grid for y in grid if x * x + y * y <= r * r]
            for sign in (1.0, -1.0):
                pts.append(np.array([[x, y, sign * h] for x, y in disc]))
                nrm.append(np.tile([0.0, 0.0, sign], (len(disc), 1)))
        return np.concatenate(pts), np.concatenate(nrm)
    if kind == BOX:
        pts, nrm = [], []
        for axis in range(3):
            a, b = [i for i in range(3) if i != axis]
            ga = np.linspace(-size[a], size[a], max(2, int(2 * size[a] / spacing) + 1))
            gb = np.linspace(-size[b], size[b], max(2, int(2 * size[b] / spacing) + 1))
            for sign in (1.0, -1.0):
                p = np.zeros((ga.size * gb.size, 3))
                p[:, a], p[:, b] = np.repeat(ga, gb.size), np.tile(gb, ga.size)
                p[:, axis] = sign * size[axis]
                n = np.zeros(3)
                n[axis] = sign
                pts.append(p)
                nrm.append(np.tile(n, (len(p), 1)))
        return np.concatenate(pts), np.concatenate(nrm)
    verts, faces = mesh
    n = np.zeros_like(verts)
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    for j in range(3):
        np.add.at(n, faces[:, j], fn)
    norm = np.linalg.norm(n, axis=1)
    keep = norm > 0
    return verts[keep], n[keep] / norm[keep, None]


def _quat_mat(q) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, float))
    return m.reshape(3, 3)


def contact_candidates(robot: Robot, spacing: float = 0.01, bodies=None) -> Candidates:
    """Points on the robot's collision geometry, about ``spacing`` m apart, with outward
    normals, in each body's frame.

    Args:
      robot: the robot.
      spacing: the points' spacing (m), > 0.
      bodies: body names to keep (default: every body that moves, i.e. below a joint).

    Raises:
      ValueError: a spacing that is not > 0, an unknown body, or no geometry at all.
    """
    if not (isinstance(spacing, (int, float)) and np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a number of metres > 0, got {spacing!r}")
    m = robot.mj_model
    moving = set(int(b) for b in m.dof_bodyid)
    # a body moves if it or an ancestor carries a dof
    keep = set()
    for b in range(1, m.nbody):
        a = b
        while a > 0 and a not in moving:
            a = int(m.body_parentid[a])
        if a > 0:
            keep.add(b)
    if bodies is not None:
        keep = {robot.body_id(str(name)) for name in bodies}
    body_out, pts_out, nrm_out = [], [], []
    for b in sorted(keep):
        geoms = [
            g
            for g in range(m.ngeom)
            if m.geom_bodyid[g] == b and int(m.geom_type[g]) in _PRIMITIVES
        ]
        colliding = [g for g in geoms if m.geom_contype[g] or m.geom_conaffinity[g]]
        for g in colliding or geoms:
            mesh = None
            if int(m.geom_type[g]) == MESH:
                i = int(m.geom_dataid[g])
                v0, nv = int(m.mesh_vertadr[i]), int(m.mesh_vertnum[i])
                f0, nf = int(m.mesh_faceadr[i]), int(m.mesh_facenum[i])
                mesh = (np.asarray(m.mesh_vert[v0 : v0 + nv], float),
                        np.asarray(m.mesh_face[f0 : f0 + nf], int))  # fmt: skip
            p, n = _surface(int(m.geom_type[g]), np.asarray(m.geom_size[g], float), spacing, mesh)
            R = _quat_mat(m.geom_quat[g])
            pts_out.append(p @ R.T + m.geom_pos[g])
            nrm_out.append(n @ R.T)
            body_out.append(np.full(len(p), b))
    if not pts_out:
        raise ValueError(f"{robot.name} has no geometry on its moving bodies to place contacts on")
    return Candidates(np.concatenate(body_out), np.concatenate(pts_out), np.concatenate(nrm_out))
