"""Signed distances between the arm and the rig's obstacles, with coal (FCL's successor).

coal (formerly hpp-fcl) rather than python-fcl: it returns *signed* distances (a penetration
depth when two shapes overlap, where python-fcl 0.7 reports only "colliding"), which the
optimiser needs to linearise a violated constraint back to feasibility; it is maintained; and
it already ships with the ``pin`` wheel, so it adds no dependency.

The arm's collision shapes are the primitive geoms of ``arm.xml`` (capsules, cylinders,
boxes, spheres), each on its body, read from MuJoCo's compiled model of the same file; the
obstacles are ``biomill_plugins.trajectory.obstacles`` plus the specimen's reconstructed surface as
a triangle mesh. The burr's cutting ball is never checked against the specimen surface: it
is meant to be in its groove. Distances are in mm.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import coal
import mujoco
import numpy as np
import pinocchio as pin
from scipy.spatial import Delaunay

from biomill_core.arrays import FloatArray
from biomill_plugins.trajectory.kinematics import ARM_XML
from biomill_plugins.trajectory.obstacles import Obstacle

CUTTING_BALL = "c_burr"
"""The burr's cutting sphere: excused from the specimen surface (it cuts there)."""

SURFACE = "specimen_surface"

# Geoms of a link next to the link0 base may rest on the stand's column; the base never
# moves, so it is left out of the checks.
_FIXED_GEOMS = frozenset({"c_link0"})


@dataclass(frozen=True)
class ArmShape:
    """One collision geom of the arm: its body (a Pinocchio frame) and its pose on it (m)."""

    name: str
    body: str
    geometry: coal.CollisionGeometry
    local_rotation: FloatArray
    local_translation_m: FloatArray


def _bound_radius(geom: coal.CollisionGeometry) -> float:
    """Radius (m) of a sphere about the geometry's origin that holds all of it."""
    if isinstance(geom, coal.Capsule):
        return float(geom.radius + geom.halfLength)
    if isinstance(geom, coal.Cylinder):
        return float(np.hypot(geom.radius, geom.halfLength))
    if isinstance(geom, coal.Box):
        return float(np.linalg.norm(geom.halfSide))
    if isinstance(geom, coal.Sphere):
        return float(geom.radius)
    raise NotImplementedError(type(geom).__name__)


@dataclass(frozen=True)
class Clearance:
    """The signed distance (mm, negative: overlap) of one arm geom to one obstacle, and the
    witness points (mm, {R}): ``on_arm`` on the geom, ``on_obstacle`` on the obstacle;
    ``normal`` the unit direction from the arm's point towards the obstacle's."""

    arm: str
    obstacle: str
    distance_mm: float
    on_arm_mm: FloatArray
    on_obstacle_mm: FloatArray
    normal: FloatArray


def _arm_shapes() -> tuple[ArmShape, ...]:
    model = mujoco.MjModel.from_xml_path(str(ARM_XML))
    out = []
    for g in range(model.ngeom):
        name = model.geom(g).name
        if not name.startswith("c_") or name in _FIXED_GEOMS:
            continue
        size = model.geom_size[g]
        kind = int(model.geom_type[g])
        geom: coal.CollisionGeometry
        if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            geom = coal.Capsule(float(size[0]), 2.0 * float(size[1]))
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            geom = coal.Cylinder(float(size[0]), 2.0 * float(size[1]))
        elif kind == mujoco.mjtGeom.mjGEOM_BOX:
            geom = coal.Box(*(2.0 * float(s) for s in size))
        elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            geom = coal.Sphere(float(size[0]))
        else:
            raise NotImplementedError(f"arm geom {name!r}: type {kind} is not supported")
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[g])
        body = model.body(int(model.geom_bodyid[g])).name
        out.append(
            ArmShape(name, body, geom, rot.reshape(3, 3), np.array(model.geom_pos[g], float))
        )
    return tuple(out)


def _obstacle_geometry(ob: Obstacle) -> tuple[coal.CollisionGeometry, coal.Transform3s]:
    tf = coal.Transform3s(np.asarray(ob.rotation, float), ob.centre_mm / 1000.0)
    if ob.shape == "box":
        return coal.Box(*(2.0 * s / 1000.0 for s in ob.size)), tf
    return coal.Cylinder(ob.size[0] / 1000.0, 2.0 * ob.size[1] / 1000.0), tf


def surface_mesh(points_r_mm: FloatArray) -> coal.BVHModelOBBRSS:
    """A triangle mesh of surface points (mm, {R}): Delaunay in their best-fit plane."""
    pts = np.asarray(points_r_mm, dtype=np.float64)
    centred = pts - pts.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    tri = Delaunay(centred @ vt[:2].T).simplices
    mesh = coal.BVHModelOBBRSS()
    mesh.beginModel(len(tri), len(pts))
    mesh.addVertices(pts / 1000.0)
    mesh.addTriangles(np.asarray(tri, dtype=np.int64))
    mesh.endModel()
    return mesh


class CollisionWorld:
    """The arm's geoms against fixed obstacles (and optionally a surface mesh)."""

    def __init__(
        self,
        obstacles: Sequence[Obstacle],
        surface_r_mm: FloatArray | None = None,
        surface_exempt: frozenset[str] = frozenset({CUTTING_BALL}),
    ) -> None:
        self.model = pin.buildModelFromMJCF(str(ARM_XML))
        self.data = self.model.createData()
        self.shapes = _arm_shapes()
        self._frame = {s.name: int(self.model.getFrameId(s.body)) for s in self.shapes}
        self.obstacles: list[tuple[str, coal.CollisionGeometry, coal.Transform3s]] = [
            (ob.name, *_obstacle_geometry(ob)) for ob in obstacles
        ]
        self.surface_exempt = surface_exempt
        if surface_r_mm is not None and len(surface_r_mm) >= 3:
            ident = coal.Transform3s(np.eye(3), np.zeros(3))
            self.obstacles.append((SURFACE, surface_mesh(surface_r_mm), ident))
        # bounding spheres (centre in the obstacle's frame, radius, m) for a cheap first test
        self._bounds: list[tuple[FloatArray, float]] = []
        for name, geom, otf in self.obstacles:
            if name == SURFACE:
                v = np.asarray(surface_r_mm, dtype=np.float64) / 1000.0
                centre = v.mean(axis=0)
                self._bounds.append((centre, float(np.max(np.linalg.norm(v - centre, axis=1)))))
            else:
                self._bounds.append((np.asarray(otf.getTranslation()), _bound_radius(geom)))
        self._shape_radius = {s.name: _bound_radius(s.geometry) for s in self.shapes}
        self._request = coal.DistanceRequest()
        self._request.enable_signed_distance = True

    def shape_pose(self, shape: ArmShape) -> tuple[FloatArray, FloatArray]:
        """World rotation and translation (m) of ``shape`` after ``place(q)``."""
        placement = self.data.oMf[self._frame[shape.name]]
        rot = np.asarray(placement.rotation) @ shape.local_rotation
        trans = np.asarray(placement.translation) + np.asarray(placement.rotation) @ (
            shape.local_translation_m
        )
        return rot, trans

    def place(self, q: FloatArray) -> None:
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=np.float64))

    def clearances(
        self,
        q: FloatArray,
        within_mm: float = np.inf,
        pairs: frozenset[tuple[str, str]] | None = None,
    ) -> list[Clearance]:
        """Every (arm geom, obstacle) pair closer than ``within_mm`` at joint positions ``q``
        (only ``pairs``, if given)."""
        self.place(q)
        out = []
        for shape in self.shapes:
            if pairs is not None and not any(a == shape.name for a, _ in pairs):
                continue
            rot, trans = self.shape_pose(shape)
            tf = coal.Transform3s(rot, trans)
            r_shape = self._shape_radius[shape.name]
            for (name, geom, otf), (centre, r_ob) in zip(self.obstacles, self._bounds, strict=True):
                if name == SURFACE and shape.name in self.surface_exempt:
                    continue
                if pairs is not None and (shape.name, name) not in pairs:
                    continue
                gap = 1000.0 * (float(np.linalg.norm(trans - centre)) - r_shape - r_ob)
                if gap >= within_mm:
                    continue  # the bounding spheres alone are that far apart
                res = coal.DistanceResult()
                d = 1000.0 * float(coal.distance(shape.geometry, tf, geom, otf, self._request, res))
                if d >= within_mm:
                    continue
                p1 = 1000.0 * np.asarray(res.getNearestPoint1(), dtype=np.float64)
                p2 = 1000.0 * np.asarray(res.getNearestPoint2(), dtype=np.float64)
                n = np.asarray(res.normal, dtype=np.float64)
                out.append(
                    Clearance(shape.name, name, d, p1, p2, n / max(float(np.linalg.norm(n)), 1e-12))
                )
        return out

    def first_collision(
        self, qs: FloatArray, margin_mm: float = 0.0
    ) -> tuple[int, Clearance] | None:
        """The first sample of ``qs`` (S, nq) where some pair is closer than ``margin_mm``,
        with the closest such pair; ``None`` if the whole trajectory is clear."""
        for k, q in enumerate(qs):
            hits = self.clearances(q, within_mm=margin_mm)
            if hits:
                return k, min(hits, key=lambda c: c.distance_mm)
        return None
