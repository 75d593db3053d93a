"""Finite-element reference for a probe on the island of a milled groove (scikit-fem).

The world's reduced support model (``ligament.py``) is fitted to this, not to any result of
the controller. Kirchhoff-Love plate of varying thickness h(x, y) on Morley triangles:

    a(w, v) = int D(h) [(1 - nu) w_,ab v_,ab + nu Lap(w) Lap(v)] + k_f w v dA,
    D(h) = E h^3 / (12 (1 - nu^2)),

a plate of the specimen's thickness H with a ball-burr groove (r = 0.5 mm) along a circle of
radius R_w: at cross-track distance d from the contour h = min(H, t + r - sqrt(r^2 - d^2)),
t the ligament left at the groove's floor (0: milled through, D = 0). The outer edge is
clamped at R_w + ``CLAMP_BEYOND_MM``: past a shell's bending zone (about sqrt(R H), 1.2 mm for
a mouse vault of R ~ 5 mm, 2.7 mm for an egg) its membrane action holds the rim, so a clamp
there stands for the rest of the skull or shell. Under the flap and the groove lies a Winkler
foundation k_f, the membrane (dura, shell membranes) and what is under it: with no ligament
left it alone holds the flap, and it is set so that the through flap keeps the world's
``KT_RATIO`` of the intact stiffness (the world's through end).

Kirchhoff theory ignores transverse shear: the ligament where stiffness is lost is slender
(its length 2 sqrt(2 r t) is 6-20 times t for t = 100-10 um), the island is not (0.7 mm
span, 0.28 mm thick), which makes the absolute plate stiffer than a 3D body; the reduced
model uses ratios to the intact plate, where that error largely cancels. scikit-fem is a dev
dependency: this module imports it only when a solve is asked for.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import Delaunay

from biomill_core.arrays import FloatArray
from biomill_hardware.material.params import Kind

if TYPE_CHECKING:
    from biomill_hardware.material.workpiece import Workpiece

CLAMP_BEYOND_MM = 2.0
"""The clamped outer edge lies this far outside the contour (the bending zone, above)."""

LigamentProfile = Callable[[FloatArray], FloatArray]
"""t (mm) left at the groove's floor as a function of the contour angle (rad); inf: no
groove there."""


@dataclass(frozen=True)
class PlateCase:
    """One probed configuration: plate H, E, nu; circle of radius ``contour_r_mm``; probe at
    ``inset_mm`` inside the contour on the x axis; burr radius ``burr_r_mm``."""

    thickness_mm: float
    youngs_gpa: float
    poisson: float
    contour_r_mm: float
    inset_mm: float = 0.8
    burr_r_mm: float = 0.5
    foundation_n_mm3: float = 0.0


@dataclass(frozen=True)
class FemResult:
    stiffness_n_mm: float
    """Probe load / deflection under it."""
    peak_stress_mpa_per_n: float
    """Largest bending stress 6 |M| / h^2 in the ligament (h < H, where the profile leaves
    one) per newton at the probe; 0 where no ligament is left."""
    stress_by_distance: tuple[tuple[float, float], ...] = ()
    """(distance from the probe mm, largest ligament stress MPa per N) in 10 degree sectors of
    the contour."""
    dofs: int = 0


def _mesh(case: PlateCase, fine_mm: float) -> tuple[FloatArray, NDArray[np.int32]]:
    """Nodes (2, n) of a polar point cloud graded towards the groove's floor, and the
    triangles (3, m) of its Delaunay triangulation (a disk is convex)."""
    rw, r = case.contour_r_mm, case.burr_r_mm
    outer = rw + CLAMP_BEYOND_MM
    # radial stations: fine at the floor, growing geometrically towards both sides
    steps = [0.0]
    h = fine_mm
    while steps[-1] < outer:
        d = steps[-1]
        h = fine_mm if d < 0.12 else min(1.15 * h, 0.06 if d < r + 0.05 else 0.12)
        steps.append(d + h)
    s = np.array(steps)
    radii = np.concatenate([rw - s[::-1][:-1], rw + s])
    radii = radii[(radii > 0.03) & (radii < outer)]
    radii = np.concatenate([radii, [outer]])
    pts = [np.zeros((2, 1))]
    ang_step = min(0.03, fine_mm * 4.0)  # mm along the contour
    for rad in radii:
        n = max(8, int(np.ceil(2 * np.pi * rad / max(ang_step, 0.25 * abs(rad - rw)))))
        a = np.linspace(0.0, 2 * np.pi, n, endpoint=False) + (0.5 * np.pi / n)
        pts.append(np.vstack([rad * np.cos(a), rad * np.sin(a)]))
    p = np.hstack(pts)
    probe = np.array([[rw - case.inset_mm], [0.0]])
    keep = np.hypot(p[0] - probe[0], p[1] - probe[1]) > 0.5 * fine_mm
    p = np.hstack([probe, p[:, keep]])
    tri: NDArray[np.int32] = Delaunay(p.T).simplices.T
    return p, tri


def thickness(
    case: PlateCase, profile: LigamentProfile, x: FloatArray, y: FloatArray
) -> FloatArray:
    """h(x, y) of the grooved plate (mm)."""
    rad = np.hypot(x, y)
    d = rad - case.contour_r_mm
    t = profile(np.arctan2(y, x))
    r = case.burr_r_mm
    inside = np.abs(d) < r
    floor = t + r - np.sqrt(np.clip(r * r - d * d, 0.0, None))
    out: FloatArray = np.where(
        inside & np.isfinite(t), np.minimum(case.thickness_mm, floor), case.thickness_mm
    )
    return np.clip(out, 0.0, None)


@functools.lru_cache(maxsize=4)
def _basis(contour_r_mm: float, burr_r_mm: float, inset_mm: float, fine_mm: float) -> Any:
    """The Morley basis on ``_mesh``, which depends on the geometry only (a bisection over
    k_f or a grid of ligaments solves on one mesh many times)."""
    import skfem

    case = PlateCase(0.0, 0.0, 0.0, contour_r_mm, inset_mm, burr_r_mm)
    p, t = _mesh(case, fine_mm)
    mesh = skfem.MeshTri(np.ascontiguousarray(p), np.ascontiguousarray(t))
    return skfem.Basis(mesh, skfem.ElementTriMorley(), intorder=2)


def _spd_solve(a: Any, b: FloatArray, **_: Any) -> FloatArray:
    """The clamped plate's stiffness is symmetric positive definite: SuperLU in its
    symmetric mode with diagonal pivots (the same COLAMD ordering) factorises it in about
    half the time of its default, partial pivoting; the solutions agree to ~1e-10 relative."""
    from scipy.sparse.linalg import splu

    lu = splu(a.tocsc(), diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    out: FloatArray = lu.solve(np.asarray(b, dtype=np.float64))
    return out


def solve(case: PlateCase, profile: LigamentProfile, *, fine_mm: float = 0.01) -> FemResult:
    """Stiffness and ligament stress of a unit probe load (see the module)."""
    import skfem
    from skfem.helpers import dd, ddot, trace

    basis = _basis(case.contour_r_mm, case.burr_r_mm, case.inset_mm, fine_mm)
    e = case.youngs_gpa * 1e3  # N/mm^2
    nu = case.poisson
    rw = case.contour_r_mm
    kf = case.foundation_n_mm3

    @skfem.BilinearForm
    def plate(u, v, w):  # type: ignore[no-untyped-def]
        h = thickness(case, profile, w.x[0], w.x[1])
        dmod = e * h**3 / (12.0 * (1.0 - nu**2))
        under = np.hypot(w.x[0], w.x[1]) < rw + case.burr_r_mm
        return dmod * ((1.0 - nu) * ddot(dd(u), dd(v)) + nu * trace(dd(u)) * trace(dd(v))) + (
            kf * under * u * v
        )

    k = plate.assemble(basis)
    f = np.zeros(basis.N)
    f[basis.nodal_dofs[0, 0]] = 1.0  # node 0 is the probe point
    clamped = basis.get_dofs().all()
    u = skfem.solve(*skfem.condense(k, f, D=clamped), solver=_spd_solve)
    deflection = float(u[basis.nodal_dofs[0, 0]])
    # bending stress at the quadrature points of the ligament
    field = basis.interpolate(u)
    hess = field.hess  # (2, 2, elements, points)
    x = basis.mapping.F(basis.X)
    h = thickness(case, profile, x[0], x[1])
    dmod = e * h**3 / (12.0 * (1.0 - nu**2))
    kxx, kyy, kxy = hess[0, 0], hess[1, 1], hess[0, 1]
    mxx = dmod * (kxx + nu * kyy)
    myy = dmod * (kyy + nu * kxx)
    mxy = dmod * (1.0 - nu) * kxy
    mc, mr = 0.5 * (mxx + myy), np.sqrt(0.25 * (mxx - myy) ** 2 + mxy**2)
    m_abs = np.maximum(np.abs(mc + mr), np.abs(mc - mr))
    # the ligament: milled but not through, where the profile leaves one (a through arc's
    # walls thin to nothing and their stress there is the mesh's, not the bone's)
    left = profile(np.arctan2(x[1], x[0]))
    lig = (h < case.thickness_mm - 1e-9) & (h > 1e-6) & (left > 0.0)
    stress = np.where(lig, 6.0 * m_abs / np.where(lig, h, 1.0) ** 2, 0.0)
    sector = np.floor(np.degrees(np.arctan2(x[1], x[0])) % 360.0 / 10.0).astype(int)
    probe = np.array([rw - case.inset_mm, 0.0])
    by_distance = []
    for k in range(36):
        sel = (sector == k) & lig
        if sel.any():
            j = np.argmax(np.where(sel, stress, -1.0))
            jj = np.unravel_index(j, stress.shape)
            dist = float(np.hypot(x[0][jj] - probe[0], x[1][jj] - probe[1]))
            by_distance.append((dist, float(stress[jj])))
    return FemResult(
        1.0 / deflection,
        float(stress.max()) if lig.any() else 0.0,
        tuple(by_distance),
        int(basis.N),
    )


def uniform(t_mm: float) -> LigamentProfile:
    """The same ligament all round (inf: no groove)."""
    return lambda a: np.full_like(a, t_mm, dtype=np.float64)


def _arc_offset(a: FloatArray, centre_rad: float) -> FloatArray:
    """|a - centre| wrapped to [0, pi] (rad)."""
    out: FloatArray = np.abs(np.angle(np.exp(1j * (a - centre_rad))))
    return out


def partly_through(
    t_mm: float, through_deg: float, centre_deg: float, past_mm: float = 0.0
) -> LigamentProfile:
    """Ligament ``t_mm`` except over an arc of ``through_deg`` about ``centre_deg`` (0: the
    side of the contour nearest the probe), milled through there (``past_mm`` past)."""
    half, c = np.deg2rad(through_deg) / 2, np.deg2rad(centre_deg)

    def prof(a: FloatArray) -> FloatArray:
        return np.where(_arc_offset(a, c) <= half, -past_mm, t_mm)

    return prof


def bridges(t_mm: float, width_deg: float, centres_deg: tuple[float, ...]) -> LigamentProfile:
    """Ligament ``t_mm`` over arcs of ``width_deg`` about each of ``centres_deg`` (0: nearest
    the probe), milled through (5 um past) everywhere else: a flap held on bridges."""
    half = np.deg2rad(width_deg) / 2
    cs = [np.deg2rad(c) for c in centres_deg]

    def prof(a: FloatArray) -> FloatArray:
        out = np.full_like(a, -0.005, dtype=np.float64)
        for c in cs:
            out = np.where(_arc_offset(a, c) <= half, t_mm, out)
        return out

    return prof


# ---------------------------------------------------------------- the reference grid

T_GRID_MM = (float("inf"), 0.15, 0.08, 0.04, 0.02, 0.01, 0.005, -0.005)
"""The remaining ligaments of the issue's grid: intact (no groove), 150 ... 5 um, and through
(milled 5 um past, so that the world's cells see an open gap, not a line of zero width)."""
PARTIAL = (
    (0.04, 90.0, 0.0),
    (0.04, 90.0, 180.0),
    (0.08, 60.0, 0.0),
    (0.02, 90.0, 90.0),
    (float("inf"), 90.0, 0.0),
)
"""Grooves through along part of the contour: (ligament elsewhere, arc, arc's centre deg)."""
PARTIAL_STRESS = (
    *PARTIAL[:-1],
    (0.02, 180.0, 0.0),
    (0.02, 180.0, 180.0),
    (0.01, 270.0, 0.0),
    (0.01, 270.0, 180.0),
    (0.02, 270.0, 90.0),
)
"""The partly-through grooves (milled 5 um past along the arc) the bridge stress is fitted on."""
BRIDGES: tuple[tuple[float, float, tuple[float, ...]], ...] = (
    *(
        (t, w, (c,))
        for t in (0.04, 0.02, 0.01, 0.005)
        for w in (90.0, 30.0, 10.0)
        for c in (0.0, 90.0, 180.0)
    ),
    *(
        (t, 20.0, cs)
        for t in (0.02, 0.01)
        for cs in ((90.0, 270.0), (0.0, 180.0), (0.0, 120.0, 240.0))
    ),
)
"""Flaps held on bridges (ligament, each bridge's arc deg, the bridges' centres deg)."""
BRIDGE_TABLE = (
    (0.02, 30.0, (0.0,)),
    (0.02, 30.0, (180.0,)),
    (0.01, 10.0, (90.0,)),
    (0.01, 90.0, (180.0,)),
    (0.005, 30.0, (0.0,)),
    (0.02, 20.0, (0.0, 180.0)),
)
"""The bridges ``biomill sim ligament`` prints."""

PLATES: dict[str, PlateCase] = {
    # the kinds' nominal sites: mouse parietal 0.28 mm (data README), 1.5 mm window; egg
    # 0.35 mm (Sun et al. 2012), 3 mm window; E and nu the world's means (params.py)
    "mouse": PlateCase(0.28, 12.0, 0.3, 1.5),
    "egg": PlateCase(0.35, 39.98, 0.345, 3.0),
}
FOUNDATION_N_MM3 = {"mouse": 1.55, "egg": 3.12}
"""``foundation_for`` at the 10 um mesh (docs/sim-world.md), for checks that need no bisection."""
SHELL_RADIUS_MM = {"mouse": 5.0, "egg": 21.5}
"""The sites' radii of curvature for the world's intact k_b (Reissner), nominal."""


def foundation_for(case: PlateCase, through_ratio: float, *, fine_mm: float = 0.01) -> float:
    """k_f (N/mm^3) under which the flap milled through all round keeps ``through_ratio`` of
    the intact plate's stiffness, to 0.5 % (bisection in log k_f)."""
    from dataclasses import replace

    lo, hi = 1e-2, 1e3
    mid = float(np.sqrt(lo * hi))
    for _ in range(14):
        mid = float(np.sqrt(lo * hi))
        c = replace(case, foundation_n_mm3=mid)
        r = solve(c, uniform(0.0), fine_mm=fine_mm).stiffness_n_mm
        r /= solve(c, uniform(np.inf), fine_mm=fine_mm).stiffness_n_mm
        if abs(r / through_ratio - 1.0) < 0.005:
            break
        lo, hi = (mid, hi) if r < through_ratio else (lo, mid)
    return mid


def reduced_ratio(case: PlateCase, profile: LigamentProfile, kind: Kind) -> tuple[float, float]:
    """The world's reduced model on the same plate: (k_t / k_b at the probe, the probe force
    N that breaks its weakest ligament at the kind's mean strength), milled into a flat
    ``Workpiece`` of the world's grid."""
    from biomill_hardware.material.params import KT_RATIO

    wp = _carved(case, profile, kind)
    xy = np.array([case.contour_r_mm - case.inset_mm, 0.0])
    lam = wp.support_loss(xy)
    return 1.0 - lam * (1.0 - KT_RATIO[0]), wp.breaking_load_n(xy)


def _carved(case: PlateCase, profile: LigamentProfile, kind: Kind) -> Workpiece:
    """A flat ``Workpiece`` of the world's grid with ``profile`` milled into it."""
    from dataclasses import replace

    from biomill_hardware.material.params import (
        THROUGH_TOL_MM,
        MaterialParams,
        draw_material,
        mean_strength,
    )
    from biomill_hardware.material.workpiece import Workpiece
    from biomill_hardware.specimens.common import flat_plate

    truth = flat_plate(
        kind,
        case.contour_r_mm + 2.5,
        case.thickness_mm,
        draw_material(kind, np.random.default_rng(0), case.thickness_mm, SHELL_RADIUS_MM[kind]),
    )
    x, y = truth.grid.axes()
    xx, yy = np.meshgrid(x, y)
    tol = THROUGH_TOL_MM[kind]
    h = thickness(case, lambda a: profile(a) + tol, xx, yy)
    assert isinstance(truth.material, MaterialParams)
    wp = Workpiece(
        truth, replace(truth.material, strength_mpa=mean_strength(kind, case.youngs_gpa))
    )
    wp.carve(np.ones(truth.grid.shape, dtype=bool), truth.inner_z_mm + h)
    return wp


@dataclass(frozen=True)
class BridgeTerms:
    """The world's stress terms at the probe of one plate: the peak local ligament stress per
    newton (``ligament.stress_mpa``) over the holding floor cells of at least half the
    ligament (a bridge's tapered ends, near-through cells that break at any load, left
    out), the through share F_t, and each holding ray's ligament distance, ligament and
    plate."""

    local_peak: float
    through_share: float
    distance_mm: FloatArray
    t_mm: FloatArray
    plate_mm: FloatArray


def bridge_terms(case: PlateCase, profile: LigamentProfile, kind: Kind, t_mm: float) -> BridgeTerms:
    """``BridgeTerms`` of ``profile`` milled into the world's grid (``scripts/fit_ligament.py``
    fits ``ligament.BRIDGE_*`` from them)."""
    from biomill_hardware.material.params import THROUGH_TOL_MM
    from biomill_hardware.material.workpiece import _ray_weights

    wp = _carved(case, profile, kind)
    xy = np.array([case.contour_r_mm - case.inset_mm, 0.0])
    iy, ix = wp._cell(xy)
    centre = np.array([wp._x[ix], wp._y[iy]])
    rays = wp._rays(centre)
    w, share = _ray_weights(rays)
    holding = (w > 0) & ~rays.through.any(axis=1) & np.isfinite(rays.lig)
    cells, unit = wp._stressed(centre, rays, bridges=False)
    left = wp.top_z_mm[cells] - wp.truth.inner_z_mm[cells] - THROUGH_TOL_MM[kind]
    unit = unit[left >= 0.5 * t_mm]
    return BridgeTerms(
        float(unit.max()) if unit.size else 0.0,
        share,
        rays.lig_at[holding],
        rays.lig[holding],
        rays.full[holding],
    )


def reduced_peak_stress(terms: BridgeTerms) -> float:
    """The world's peak ligament stress per newton (MPa/N) from ``BridgeTerms``."""
    from biomill_hardware.material import ligament

    if terms.through_share <= 0.0 or terms.distance_mm.size == 0:
        return terms.local_peak
    bridge = ligament.bridge_stress_mpa(
        1.0, terms.through_share, terms.distance_mm, terms.t_mm, terms.plate_mm
    )
    return max(terms.local_peak, float(bridge.max()))


def ligament_table(kind: Kind) -> dict[str, object]:
    """``biomill sim ligament``: per remaining ligament of ``T_GRID_MM`` (t_um null: no
    groove; negative: milled that far past, through), the reduced model's probe stiffness
    and breaking load (null where nothing is left to break) and the FEM's stiffness, both in
    the world's N/mm: the FEM ratio to its own intact plate times the world's intact k_b (a
    flat plate has no shell curvature, so only ratios carry over)."""
    from dataclasses import replace

    from biomill_core.errors import InputError
    from biomill_hardware.material.params import KT_RATIO, POISSON, reissner_stiffness

    try:
        import skfem  # noqa: F401
    except ImportError as exc:
        raise InputError(
            "the FEM reference needs scikit-fem, a dev dependency: pip install -e '.[dev]'"
        ) from exc
    if kind not in PLATES:
        raise InputError(f"unknown kind {kind!r}; valid: {', '.join(PLATES)}")
    case0 = PLATES[kind]
    case = replace(case0, foundation_n_mm3=foundation_for(case0, KT_RATIO[0]))
    k_b = reissner_stiffness(
        case.youngs_gpa, POISSON[kind], case.thickness_mm, SHELL_RADIUS_MM[kind]
    )
    k0 = solve(case, uniform(np.inf)).stiffness_n_mm
    rows = []
    for t in T_GRID_MM:
        ratio, load = reduced_ratio(case, uniform(t), kind)
        rows.append(
            {
                "t_um": None if not np.isfinite(t) else round(t * 1e3, 3),
                "stiffness_n_mm": ratio * k_b,
                "breaking_load_n": None if t <= 0.0 or not np.isfinite(load) else load,
                "fem_stiffness_n_mm": solve(case, uniform(t)).stiffness_n_mm / k0 * k_b,
            }
        )
    from biomill_hardware.material.params import mean_strength

    strength = mean_strength(kind, case.youngs_gpa)
    bridge_rows = []
    for t, width, centres in BRIDGE_TABLE:
        prof = bridges(t, width, centres)
        ref = solve(case, prof).peak_stress_mpa_per_n
        red = reduced_peak_stress(bridge_terms(case, prof, kind, t))
        bridge_rows.append(
            {
                "t_um": round(t * 1e3, 3),
                "width_deg": width,
                "centres_deg": list(centres),
                "breaking_load_n": strength / red if red > 0 else None,
                "fem_breaking_load_n": strength / ref if ref > 0 else None,
            }
        )
    return {
        "kind": kind,
        "intact_stiffness_n_mm": k_b,
        "plate": {
            "thickness_mm": case.thickness_mm,
            "contour_radius_mm": case.contour_r_mm,
            "probe_inset_mm": case.inset_mm,
            "foundation_n_mm3": case.foundation_n_mm3,
        },
        "rows": rows,
        "bridges": bridge_rows,
    }
