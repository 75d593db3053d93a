"""Window outlines on the prior's surface: T = {P, D_P} from a 2-D shape (paper Sec. IV-A).

A task names a centre near S, an in-plane direction and a 2-D shape (circle, square, obround,
equilateral triangle), all in millimetres. ``window_constraint`` samples N points (the paper's
N = 160) on the outline in the plane tangent to S at the centre, casts each along the centre's
normal onto S, and interpolates the per-vertex normals and thickness D at the hit:

    centre c on S, normal n, in-plane axes (u, v = n x u)
    q_i = c + a_i u + b_i v        (a_i, b_i) on the outline
    p_i = first hit of q_i +/- t n on S,   d_i = D interpolated at p_i

Casting along the one normal n keeps each point's in-plane coordinates (a_i, b_i), so the
shape's dimensions hold exactly in the tangent plane; on S they stretch with the curvature.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from biomill_core.arrays import FloatArray, IntArray
from biomill_core.errors import InputError
from biomill_core.frames import Pri
from biomill_core.geometry import Directions, Points
from biomill_core.values import Anatomy, DepthProfile, MillingPath, TaskConstraint

N_POINTS = 160  # the paper's N: points on the milling contour

# ---------------------------------------------------------------- 2-D outlines


@dataclass(frozen=True)
class Outline:
    """A closed 2-D outline in the tangent plane (mm), counter-clockwise about the centre.

    Pieces run from each vertex to the next: straight, or, where ``arcs`` maps the vertex's
    index to (centre a, centre b, radius), a counter-clockwise circular arc (an obround's
    ends). A circle is one arc from its only vertex back to itself.
    """

    vertices: tuple[tuple[float, float], ...]
    arcs: Mapping[int, tuple[float, float, float]]  # i -> (centre a, centre b, radius)

    def segments(self) -> list[tuple[int, float]]:
        """(start vertex, length in mm) of each piece, in order."""
        out = []
        for i, start in enumerate(self.vertices):
            end = self.vertices[(i + 1) % len(self.vertices)]
            if i in self.arcs:
                ca, cb, r = self.arcs[i]
                out.append((i, r * _sweep(start, end, (ca, cb))))
            else:
                out.append((i, float(np.hypot(end[0] - start[0], end[1] - start[1]))))
        return out

    def point(self, i: int, s: float) -> tuple[float, float]:
        """The point at fraction ``s`` in [0, 1) along piece ``i``."""
        start = self.vertices[i]
        end = self.vertices[(i + 1) % len(self.vertices)]
        if i in self.arcs:
            ca, cb, r = self.arcs[i]
            a0 = np.arctan2(start[1] - cb, start[0] - ca)
            ang = a0 + s * _sweep(start, end, (ca, cb))
            return ca + r * float(np.cos(ang)), cb + r * float(np.sin(ang))
        return start[0] + s * (end[0] - start[0]), start[1] + s * (end[1] - start[1])


def _sweep(start: tuple[float, float], end: tuple[float, float], c: tuple[float, float]) -> float:
    """Counter-clockwise angle from ``start`` to ``end`` about ``c``, in (0, 2 pi]."""
    a0 = np.arctan2(start[1] - c[1], start[0] - c[0])
    a1 = np.arctan2(end[1] - c[1], end[0] - c[0])
    sweep = float((a1 - a0) % (2 * np.pi))
    return sweep if sweep > 1e-12 else 2 * np.pi


def circle(radius_mm: float) -> Outline:
    """A circle of ``radius_mm`` about the centre, starting on +u."""
    return Outline(((radius_mm, 0.0),), {0: (0.0, 0.0, radius_mm)})


def square(side_mm: float) -> Outline:
    """A square of side ``side_mm``, sides along u and v."""
    h = side_mm / 2
    return Outline(((h, -h), (h, h), (-h, h), (-h, -h)), {})


def obround(length_mm: float, width_mm: float) -> Outline:
    """A stadium ``length_mm`` long along u and ``width_mm`` wide along v (semicircular ends)."""
    r = width_mm / 2
    h = length_mm / 2 - r  # half length of the straight sides
    return Outline(((h, -r), (h, r), (-h, r), (-h, -r)), {0: (h, 0.0, r), 2: (-h, 0.0, r)})


def triangle(side_mm: float) -> Outline:
    """An equilateral triangle of side ``side_mm`` about its centroid, one corner on +u."""
    rc = side_mm / np.sqrt(3.0)  # circumradius
    angles = np.radians([0.0, 120.0, 240.0])
    return Outline(tuple((rc * float(np.cos(t)), rc * float(np.sin(t))) for t in angles), {})


def sample(outline: Outline, n: int = N_POINTS) -> tuple[FloatArray, tuple[int, ...]]:
    """N points (N, 2) along the outline, evenly by arc length, and the indices of its corners.

    Every corner is a sample (each piece gets a whole number of points, in proportion to its
    length), so a polygon's sides and corners are kept exactly.
    """
    pieces = outline.segments()
    lengths = np.array([length for _, length in pieces])
    if n < 3 * len(pieces) or np.any(lengths <= 0):
        raise InputError(f"outline: {n} points cannot sample {len(pieces)} pieces of {lengths} mm")
    counts = np.floor(n * lengths / lengths.sum()).astype(int)
    for k in np.argsort(-(n * lengths / lengths.sum() - counts))[: n - counts.sum()]:
        counts[k] += 1  # largest remainders first, so the counts add up to n
    uv: list[tuple[float, float]] = []
    starts = []
    for (i, _), m in zip(pieces, counts, strict=True):
        starts.append(len(uv))
        uv += [outline.point(i, s) for s in np.arange(m) / m]
    # A polygon's pieces start at its corners; an obround's joints are tangent, not corners.
    corners = () if outline.arcs else tuple(starts)
    return np.asarray(uv, dtype=np.float64), corners


# ---------------------------------------------------------------- the surface


@dataclass(frozen=True)
class Hit:
    """Points on S with their interpolated normals and thickness, and their class: that of
    the hit triangle's vertex with the largest barycentric weight."""

    points: FloatArray
    normals: FloatArray
    thickness_mm: FloatArray
    labels: IntArray
    thickness_max_mm: FloatArray | None = None


class Surface:
    """Ray casting and closest points on an anatomy's S (Open3D's RaycastingScene)."""

    def __init__(self, anatomy: Anatomy) -> None:
        self.anatomy = anatomy
        mesh = anatomy.surface
        self._v = np.asarray(mesh.vertices.xyz)
        self._f = np.asarray(mesh.faces)
        self._n = np.asarray(mesh.normals.uvw)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(_tensor(self._v, np.float32), _tensor(self._f, np.uint32))

    def _at(self, tri: IntArray, uv: FloatArray) -> Hit:
        # Open3D's barycentric (u, v) weigh a triangle's second and third vertex.
        uv = np.asarray(uv, dtype=np.float64)
        w = np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
        idx = self._f[tri]
        pts = np.einsum("nk,nkd->nd", w, self._v[idx])
        nrm = np.einsum("nk,nkd->nd", w, self._n[idx])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        thick = np.einsum("nk,nk->n", w, self.anatomy.thickness_mm[idx])
        labels = self.anatomy.labels[idx[np.arange(len(tri)), np.argmax(w, axis=1)]]
        top = self.anatomy.thickness_max_mm
        thick_max = None if top is None else np.einsum("nk,nk->n", w, top[idx])
        return Hit(pts, nrm, thick, labels, thick_max)

    def closest(self, xyz: FloatArray) -> Hit:
        """The closest points on S to ``xyz`` (N, 3)."""
        ans = self._scene.compute_closest_points(_tensor(np.reshape(xyz, (-1, 3)), np.float32))
        return self._at(ans["primitive_ids"].numpy().astype(np.int64), ans["primitive_uvs"].numpy())

    def cast(self, origins: FloatArray, direction: FloatArray, max_gap_mm: float) -> Hit:
        """Cast each origin along +direction and -direction; keep the nearer hit on S.

        Raises ``InputError`` naming the first point whose rays miss S within ``max_gap_mm``
        or reach S from its inner side: that point of the contour falls off the surface.
        """
        n = len(origins)
        d = np.broadcast_to(direction, (n, 3))
        rays = np.concatenate([np.hstack([origins, d]), np.hstack([origins, -d])])
        ans = self._scene.cast_rays(_tensor(rays, np.float32))
        t = ans["t_hit"].numpy().reshape(2, n).astype(np.float64)
        side = np.argmin(t, axis=0)  # 0: hit along +direction, 1: along -direction
        pick = side * n + np.arange(n)
        gap = t[side, np.arange(n)]
        missed = ~np.isfinite(gap) | (gap > max_gap_mm)
        if missed.any():
            i = int(np.argmax(missed))
            raise InputError(
                f"contour point {i} at {np.round(origins[i], 3).tolist()} mm: no surface within "
                f"{max_gap_mm:.1f} mm along the centre normal; the contour falls off the mesh "
                "(move the centre or shrink the shape)"
            )
        prim = ans["primitive_ids"].numpy().astype(np.int64)[pick]
        hit = self._at(prim, ans["primitive_uvs"].numpy()[pick])
        facing = hit.normals @ direction
        if np.any(facing <= 0.0):
            i = int(np.argmax(facing <= 0.0))
            raise InputError(
                f"contour point {i} at {np.round(hit.points[i], 3).tolist()} mm: the ray meets S "
                f"from its inner side (normal . n = {facing[i]:.2f}); the contour falls off the "
                "mesh's edge or over a fold"
            )
        return hit


def _tensor(a: np.ndarray, dtype: type[np.generic]) -> o3d.core.Tensor:
    """A contiguous copy of ``a`` as an Open3D tensor (Open3D's scenes are float32)."""
    return o3d.core.Tensor.from_numpy(np.ascontiguousarray(a, dtype=dtype))


# ---------------------------------------------------------------- placing a window


@dataclass(frozen=True)
class TangentPlane:
    """The tangent plane at a point on S: ``centre``, unit ``normal``, in-plane ``u``, ``v``."""

    centre: FloatArray
    normal: FloatArray
    u: FloatArray
    v: FloatArray

    def lift(self, ab: FloatArray) -> FloatArray:
        """In-plane coordinates (N, 2) mm to points (N, 3) in {Pri}."""
        return np.asarray(self.centre + ab[:, :1] * self.u + ab[:, 1:2] * self.v)

    def flatten(self, xyz: FloatArray) -> FloatArray:
        """Points (N, 3) in {Pri} to in-plane coordinates (N, 2) mm."""
        rel = np.asarray(xyz) - self.centre
        return np.column_stack([rel @ self.u, rel @ self.v])


def tangent_plane(surface: Surface, near: FloatArray, u_hint: FloatArray) -> TangentPlane:
    """The tangent plane at the point of S closest to ``near``, with u along ``u_hint``
    projected into it (v = n x u completes a right-handed frame)."""
    hit = surface.closest(np.asarray(near, dtype=np.float64).reshape(1, 3))
    c, n = hit.points[0], hit.normals[0]
    u = np.asarray(u_hint, dtype=np.float64) - (np.asarray(u_hint) @ n) * n
    if np.linalg.norm(u) < 1e-6 * max(1.0, float(np.linalg.norm(u_hint))):
        raise InputError("tangent_plane: the in-plane direction is parallel to the surface normal")
    u /= np.linalg.norm(u)
    return TangentPlane(c, n, u, np.cross(n, u))


def cast_outline(
    surface: Surface, plane: TangentPlane, outline: Outline, n: int = N_POINTS
) -> tuple[Hit, tuple[int, ...]]:
    """``outline`` sampled at ``n`` points in ``plane`` and cast onto S; with its corners."""
    ab, corners = sample(outline, n)
    size = float(np.max(np.linalg.norm(ab, axis=1)))
    # A window a few mm wide on a curved shell sits at most about its size off the plane.
    return surface.cast(plane.lift(ab), plane.normal, max_gap_mm=max(2.0, size)), corners


def ball_depths(surface: Surface, hit: Hit, radius_mm: float, rings: int = 6) -> FloatArray:
    """Per contour point: how deep below it a ball of ``radius_mm`` centred on its normal
    goes before it meets the inner surface (S offset by the thickness) anywhere under it.
    Where the thickness varies across the groove this is less than the thickness at the
    point: the ball's flank reaches the thinner side first."""
    n = len(hit.points)
    radii = np.linspace(0.0, 0.95 * radius_mm, rings)
    angles = np.linspace(0.0, 2.0 * np.pi, 4 * rings, endpoint=False)
    ring = np.array([[r * np.cos(a), r * np.sin(a)] for r in radii for a in angles])
    best = np.array(hit.thickness_mm, dtype=np.float64)
    for i in range(n):
        p, nrm = hit.points[i], hit.normals[i]
        u = np.cross(nrm, [1.0, 0.0, 0.0] if abs(nrm[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(nrm, u)
        near = surface.closest(p + ring[:, :1] * u + ring[:, 1:] * v)
        inner = near.points - near.thickness_mm[:, None] * near.normals - p
        down = -(inner @ nrm)  # depth of each inner point below the tangent plane at p
        side = np.linalg.norm(inner + down[:, None] * nrm, axis=1)
        ok = side < radius_mm
        sag = radius_mm - np.sqrt(radius_mm**2 - side[ok] ** 2)
        if ok.any():
            best[i] = min(best[i], float(np.min(down[ok] + sag)))
    return best


def to_constraint(
    hit: Hit,
    regions: Mapping[str, Sequence[int]],
    thickness_mm: FloatArray | None = None,
    thickness_max_mm: FloatArray | None = None,
) -> TaskConstraint:
    """T = {P, D_P} from cast points; ``thickness_mm`` overrides the interpolated D_P and
    ``thickness_max_mm`` the interpolated largest thickness (``Hit.thickness_max_mm``)."""
    d = hit.thickness_mm if thickness_mm is None else thickness_mm
    top = hit.thickness_max_mm if thickness_max_mm is None else thickness_max_mm
    return TaskConstraint(
        contour=MillingPath(Points(Pri, hit.points), Directions(Pri, hit.normals), closed=True),
        thickness=DepthProfile(d),
        regions={k: tuple(int(i) for i in v) for k, v in regions.items()},
        thickness_max=None if top is None else DepthProfile(np.maximum(top, d)),
    )


def window_constraint(
    anatomy: Anatomy, near: FloatArray, u_hint: FloatArray, outline: Outline, n: int = N_POINTS
) -> TaskConstraint:
    """The common case: ``outline`` centred on S near ``near``, u along ``u_hint``.

    ``regions["corners"]`` lists a polygon's corner indices.
    """
    surface = Surface(anatomy)
    hit, corners = cast_outline(surface, tangent_plane(surface, near, u_hint), outline, n)
    return to_constraint(hit, {"corners": corners} if corners else {})
