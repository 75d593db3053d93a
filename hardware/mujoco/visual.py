"""The MuJoCo scene as a recording draws it: bodies as triangle meshes, posed over time.

Only primitive geoms (box, sphere, capsule, cylinder, ellipsoid) of the arm and the stand are
drawn; the microscope's specimen surface and cameras are the recording's own entities. Poses
come from joint angles the encoders reported (forward kinematics of the scene's own model),
so a recording shows the arm where its controller believed it was, as on a real rig.
"""

from __future__ import annotations

import mujoco
import numpy as np

from biomill_core.arrays import FloatArray, IntArray
from biomill_core.frames import Link, R
from biomill_core.geometry import Directions, Points, Transform
from biomill_core.values import BodyGeometry, TriangleMesh

SEGMENTS = 16  # around a round primitive: smooth enough at the arm's scale, few vertices
_G = mujoco.mjtGeom
_DRAWN = {
    int(_G.mjGEOM_BOX),
    int(_G.mjGEOM_SPHERE),
    int(_G.mjGEOM_CAPSULE),
    int(_G.mjGEOM_CYLINDER),
    int(_G.mjGEOM_ELLIPSOID),
}


def _sphere(radii: FloatArray, z_half: float = 0.0) -> tuple[FloatArray, IntArray]:
    """A UV sphere (ellipsoid with ``radii``); its hemispheres pushed apart by ``z_half``
    along z (a capsule)."""
    rings, n = SEGMENTS // 2, SEGMENTS
    theta = np.linspace(0.0, np.pi, rings + 1)
    phi = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    xyz = (
        np.stack(
            [st * np.cos(phi), st * np.sin(phi), np.broadcast_to(ct, (rings + 1, n))], axis=-1
        ).reshape(-1, 3)
        * radii
    )
    xyz[:, 2] += np.where(xyz[:, 2] >= 0.0, z_half, -z_half)
    faces = []
    for i in range(rings):
        for j in range(n):
            a, b = i * n + j, i * n + (j + 1) % n
            c, d = a + n, b + n
            faces += [[a, c, b], [b, c, d]]
    return xyz, np.array(faces, dtype=np.int64)


def _cylinder(radius: float, half: float) -> tuple[FloatArray, IntArray]:
    n = SEGMENTS
    phi = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    ring = np.column_stack([radius * np.cos(phi), radius * np.sin(phi)])
    xyz = np.vstack(
        [
            np.c_[ring, np.full(n, -half)],
            np.c_[ring, np.full(n, half)],
            [[0, 0, -half]],
            [[0, 0, half]],
        ]
    )
    faces = []
    for j in range(n):
        a, b = j, (j + 1) % n
        faces += [[a, b, a + n], [b, b + n, a + n], [2 * n, b, a], [2 * n + 1, a + n, b + n]]
    return xyz, np.array(faces, dtype=np.int64)


def _box(half: FloatArray) -> tuple[FloatArray, IntArray]:
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    faces = [
        [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
        [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
    ]  # fmt: skip
    return corners * half, np.array(faces, dtype=np.int64)


def primitive(kind: int, size: FloatArray) -> tuple[FloatArray, IntArray]:
    """Vertices (m) and faces of a MuJoCo primitive geom in its own frame."""
    if kind == _G.mjGEOM_BOX:
        return _box(size[:3])
    if kind == _G.mjGEOM_SPHERE:
        return _sphere(np.full(3, size[0]))
    if kind == _G.mjGEOM_ELLIPSOID:
        return _sphere(size[:3])
    if kind == _G.mjGEOM_CAPSULE:
        return _sphere(np.full(3, size[0]), z_half=float(size[1]))
    if kind == _G.mjGEOM_CYLINDER:
        return _cylinder(float(size[0]), float(size[1]))
    raise ValueError(f"geom type {kind} is not drawn")


def _normals(xyz: FloatArray, faces: IntArray) -> FloatArray:
    """Area-weighted vertex normals (a vertex no face uses points up)."""
    tri = xyz[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(xyz)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    length = np.linalg.norm(vn, axis=1)
    vn[length < 1e-15] = [0.0, 0.0, 1.0]
    out: FloatArray = vn / np.linalg.norm(vn, axis=1)[:, None]
    return out


def _pose_mm(pos_m: FloatArray, xmat: FloatArray) -> FloatArray:
    m = np.eye(4)
    m[:3, :3] = np.asarray(xmat).reshape(3, 3)
    m[:3, 3] = np.asarray(pos_m) * 1000.0
    return m


def moving_bodies(model: mujoco.MjModel) -> list[int]:
    """Bodies below a joint: those the recording poses over time."""
    out = []
    for b in range(1, model.nbody):
        a = b
        while a > 0 and model.body_jntnum[a] == 0:
            a = int(model.body_parentid[a])
        if a > 0:
            out.append(b)
    return out


def geometry(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[BodyGeometry, ...]:
    """Every body with drawn geoms, as one mesh in its body frame (mm), posed as in ``data``."""
    moving = set(moving_bodies(model))
    out = []
    for b in range(1, model.nbody):
        parts: list[tuple[FloatArray, IntArray]] = []
        rgba = None
        count = 0
        for g in range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b]):
            if int(model.geom_type[g]) not in _DRAWN or int(model.geom_group[g]) > 2:
                continue
            xyz, faces = primitive(int(model.geom_type[g]), np.asarray(model.geom_size[g]))
            rot = np.empty(9)
            mujoco.mju_quat2Mat(rot, model.geom_quat[g])
            xyz = xyz @ rot.reshape(3, 3).T + model.geom_pos[g]
            parts.append((xyz * 1000.0, faces + count))
            count += len(xyz)
            rgba = rgba if rgba is not None else tuple(float(c) for c in model.geom_rgba[g])
        if not parts or rgba is None:
            continue
        xyz = np.vstack([p[0] for p in parts])
        faces = np.vstack([p[1] for p in parts])
        mesh = TriangleMesh(Points(Link, xyz), faces, Directions(Link, _normals(xyz, faces)))
        pose = Transform(Link, R, _pose_mm(data.xpos[b], data.xmat[b]))
        name = model.body(b).name or f"body{b}"
        out.append(
            BodyGeometry(name, mesh, (rgba[0], rgba[1], rgba[2], rgba[3]), b in moving, pose)
        )
    return tuple(out)


def pose_samples(
    model: mujoco.MjModel,
    qadr: np.ndarray,
    q: FloatArray,
    bodies: list[int],
    site: int,
) -> tuple[FloatArray, FloatArray]:
    """Poses (mm) at joint angles ``q`` (n, nq): of ``bodies`` (n, B, 4, 4) and of ``site``
    (n, 4, 4), by the scene's forward kinematics on a scratch state (the run's is untouched)."""
    d = mujoco.MjData(model)
    n = len(q)
    body_out = np.tile(np.eye(4), (n, len(bodies), 1, 1))
    site_out = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        d.qpos[qadr] = q[k]
        mujoco.mj_kinematics(model, d)
        body_out[k, :, :3, :3] = d.xmat[bodies].reshape(-1, 3, 3)
        body_out[k, :, :3, 3] = d.xpos[bodies] * 1000.0
        site_out[k, :3, :3] = d.site_xmat[site].reshape(3, 3)
        site_out[k, :3, 3] = d.site_xpos[site] * 1000.0
    return body_out, site_out
