"""Open-loop milling path generation exactly as the paper's Sec. IV-E describes.

1. P^{Mi} = T_{Pri->Mi} P.
2. P_surf^{Mi}: project P^{Mi} onto X_surf along the microscope's longitudinal (optical, z)
   axis, keeping each point's lateral (x, y) position; the surface height there comes from
   a weighted plane through the reconstructed points nearest in (x, y), and so does the
   normal.
3. P_surf^{R} = T_{Mi->R} P_surf^{Mi}, n^{R} = Rot(T_{Mi->R}) n^{Mi}      (eq. PsurfR)
4. p_start,i  = p_surf,i + (r_d + Delta d_s) n_i
5. p_target,i = p_start,i - (d_i - Delta d_p^0) n_i                          (eq. ptarget)
6. M layers: the depth interval from P_start to P_target divided uniformly.
7. tau_open = Interp(P_start, P^(1), ..., P_target)                          (eq. tauopen)

The layers are joined in milling order (each a closed loop, then a plunge to the next) and
interpolated with a shape-preserving cubic (scipy's PCHIP, the Fritsch-Carlson weighted form
of Kruger's 2003 constrained cubic spline: both set slopes from harmonic means of the
neighbouring secants and so never overshoot between samples, unlike a natural spline).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from annotated_types import Ge, Gt, Le
from scipy.interpolate import PchipInterpolator
from scipy.spatial import cKDTree

from biomill_core.arrays import FloatArray
from biomill_core.component import ComponentSpec
from biomill_core.errors import InputError
from biomill_core.frames import Mi, Pri, R
from biomill_core.geometry import Directions, Points, Transform
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import TrajectoryOptimiser
from biomill_core.values import MillingPath, MillingPlan, SurfaceMap, TaskConstraint


@dataclass(frozen=True)
class OpenLoopConfig:
    """r_d, Delta d_s, Delta d_p^0 and M of Sec. IV-E, and the output sample spacing."""

    # Ranges (biomill_core.checks); a margin below 0 would plan past the prior's boundary
    burr_radius_mm: Annotated[float, Gt(0.0), Le(5.0)] = 0.5  # the paper's microdrill radius
    # Delta d_s: residual registration/calibration error (Table II, IV-D)
    safety_mm: Annotated[float, Ge(0.0), Le(2.0)] = 0.05
    # Delta d_p^0: material left above the predicted boundary
    initial_margin_mm: Annotated[float, Ge(0.0), Le(1.0)] = 0.05
    layers: Annotated[int, Ge(1), Le(100)] = 4  # M
    spacing_mm: Annotated[float, Ge(0.001), Le(1.0)] = 0.02  # tau_open sample spacing
    # Surface points for each local quadric (~1 mm radius at 0.04 mm spacing). Over 0.3 mm
    # (64 points) the reconstruction's noise tilted a local plane by up to ~20 deg and left
    # ~10 um of height noise along the path (egg 3000); a tilted normal moves the burr's depth
    # by (r_d - d)(1 - cos) and its bottom laterally by (r_d - d) sin.
    neighbours: int = 640
    max_lateral_gap_mm: float = 1.0  # no reconstructed point this close: refuse to guess

    def __post_init__(self) -> None:
        if self.layers < 1:
            raise ValueError(f"layers must be >= 1, got {self.layers}")
        if self.neighbours < 6:
            raise ValueError(f"neighbours must be >= 6 (a quadric), got {self.neighbours}")
        if min(self.burr_radius_mm, self.spacing_mm, self.max_lateral_gap_mm) <= 0:
            raise ValueError("burr_radius_mm, spacing_mm and max_lateral_gap_mm must be > 0")
        if self.safety_mm < 0 or self.initial_margin_mm < 0:
            raise ValueError("safety_mm and initial_margin_mm must be >= 0")


def project_longitudinal(
    path: Points[Mi], surface: SurfaceMap[Mi], k: int, max_gap_mm: float
) -> tuple[Points[Mi], Directions[Mi]]:
    """Move each point along the optical axis onto X_surf, keeping its (x, y): a weighted
    local quadric z = a + b dx + c dy + d dx^2 + e dx dy + f dy^2 through its ``k`` nearest
    surface points (by x, y), evaluated at the point; its normal (b, c, -1) faces the camera."""
    tree = cKDTree(surface.points.xyz[:, :2])
    k = min(k, len(surface))
    dist_raw, idx_raw = tree.query(path.xyz[:, :2], k=[*range(1, k + 1)])
    dist = np.asarray(dist_raw, dtype=np.float64).reshape(len(path), k)
    idx = np.asarray(idx_raw, dtype=np.int64).reshape(len(path), k)
    far = dist[:, 0] > max_gap_mm
    if np.any(far):
        i = int(np.argmax(far))
        raise InputError(
            f"path point {i} has no reconstructed surface within {max_gap_mm} mm laterally "
            f"(nearest {dist[i, 0]:.3f} mm): the contour leaves the reconstructed area"
        )
    w = 1.0 / np.maximum(dist, 1e-6)
    w /= w.sum(axis=1, keepdims=True)
    nb = surface.points.xyz[idx]
    dx = nb[:, :, 0] - path.xyz[:, None, 0]
    dy = nb[:, :, 1] - path.xyz[:, None, 1]
    a = np.stack([np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy], axis=2)
    ata = np.einsum("nk,nki,nkj->nij", w, a, a) + 1e-12 * np.eye(6)
    atz = np.einsum("nk,nki,nk->ni", w, a, nb[:, :, 2])
    coef = np.linalg.solve(ata, atz[..., None])[..., 0]
    n = np.column_stack([coef[:, 1], coef[:, 2], -np.ones(len(coef))])
    flip = np.einsum("ij,ij->i", n, surface.normals.uvw[idx].mean(axis=1)) < 0
    n[flip] *= -1.0
    return Points(Mi, np.c_[path.xyz[:, :2], coef[:, 0]]), Directions(Mi, n)


def interpolate(waypoints: FloatArray, spacing_mm: float) -> tuple[FloatArray, FloatArray]:
    """Shape-preserving cubic through ``waypoints`` (W, 3) by arc length; returns the samples
    and, for each, its fractional waypoint index."""
    seg = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-9]  # PCHIP needs strictly increasing arc length
    pts = waypoints[keep]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    n = max(int(np.ceil(s[-1] / spacing_mm)) + 1, 2)
    s_new = np.linspace(0.0, s[-1], n)
    samples = PchipInterpolator(s, pts, axis=0)(s_new)
    where = np.interp(s_new, s, np.flatnonzero(keep).astype(np.float64))
    return samples, where


class OpenLoopSpline(TrajectoryOptimiser):
    """The paper's prior-guided open-loop trajectory tau_open."""

    def __init__(self, config: OpenLoopConfig) -> None:
        self.config = config

    def plan(
        self,
        constraint: TaskConstraint,
        prior_to_mi: Transform[Pri, Mi],
        surface: SurfaceMap[Mi],
        mi_to_r: Transform[Mi, R],
    ) -> MillingPlan:
        c = self.config
        if len(surface) < 3:
            raise InputError(f"surface map has {len(surface)} points; need at least 3")
        p_mi = prior_to_mi.apply(constraint.contour.points)
        q_mi, n_mi = project_longitudinal(p_mi, surface, c.neighbours, c.max_lateral_gap_mm)
        surf_r = MillingPath(mi_to_r.apply(q_mi), mi_to_r.rotate(n_mi), constraint.contour.closed)
        p, n = surf_r.points.xyz, surf_r.normals.uvw
        d = constraint.thickness.depths_mm
        start = p + (c.burr_radius_mm + c.safety_mm) * n
        target = start - (d - c.initial_margin_mm)[:, None] * n
        layers = [start + (j / c.layers) * (target - start) for j in range(c.layers + 1)]
        loop = np.r_[np.arange(len(p)), 0] if surf_r.closed else np.arange(len(p))
        waypoints = np.concatenate([layer[loop] for layer in layers])
        path_index = np.tile(loop, len(layers))
        samples, where = interpolate(waypoints, c.spacing_mm)
        nearest = np.clip(np.rint(where).astype(int), 0, len(path_index) - 1)
        tau_index = path_index[nearest]
        tau_layer = np.minimum(np.floor(where / len(loop)).astype(np.int64), c.layers)
        # Depth of the burr's lowest point below the surface: -Delta d_s at P_start.
        final = d - c.initial_margin_mm - c.safety_mm
        layer_depths = np.array(
            [-c.safety_mm + (j / c.layers) * (final + c.safety_mm) for j in range(c.layers + 1)]
        )
        start_path = MillingPath(Points(R, start), surf_r.normals, surf_r.closed)
        return MillingPlan(
            surface_path=surf_r,
            start_path=start_path,
            thickness=constraint.thickness,
            tau_open=Points(R, samples),
            tau_index=tau_index,
            burr_radius_mm=c.burr_radius_mm,
            safety_mm=c.safety_mm,
            tau_layer=tau_layer,
            layer_depths_mm=layer_depths,
            initial_margin_mm=c.initial_margin_mm,
            regions=constraint.regions,
            thickness_max=constraint.thickness_max,
        )


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            TrajectoryOptimiser,
            "open_loop_spline",
            OpenLoopSpline,
            OpenLoopConfig,
            "The paper's open-loop path: surface-adapted, M layers, constrained spline.",
        )
    ]
