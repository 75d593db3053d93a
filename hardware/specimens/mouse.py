"""A mouse skull from a real micro-CT scan (maga2017 targets) with its hand-placed landmarks.

Scan. One of ``list_targets(targets_dir)`` (chosen from the seed, or by name), read with the
shared readers of ``biomill_plugins.datasets.maga2017`` (RAS mm; landmarks LPS -> RAS).

Frame {Specimen}: stereotaxic, Bregma-centred: x = ML (animal's right), y = AP (anterior),
z = DV (dorsal, out of the skull), from ``stereotaxic_axes`` of the scan's own landmarks.

Heights by vertical rays. Over the dorsal vault (x in [-5, 5] mm, y from Lambda - 2 mm to
Bregma + 3 mm) rays every 0.05 mm run down -z through the CT intensity (Gaussian-smoothed with
sigma 0.5 voxel, cubic spline), sampled every 0.02 mm. Trilinear sampling flattens a 2-voxel
plate's peak by how far the ray passes from voxel centres, so its half-maximum width ripples
with the voxel grid: against the 35 um label map averaged into 141 um voxels, over the
default window's region (docs/sim-world.md), trilinear read +43 um (median) with a high-pass
ripple of 9.4 um std, cubic +23 um and 2.5 um. On each ray the bone plate is the first
run of intensity >= 20 (the original pipeline's bone threshold) met from above; its outer and
inner boundaries are the crossings, interpolated linearly between samples, of the level
max(20, peak / 2), peak the plate's maximum on that ray: the full width at half maximum of the
plate's profile. A plate of 2 voxels is blurred by the scanner and by partial volume, so its
peak falls and a fixed threshold of 20 on a bright profile would widen it; the half-maximum
width does not depend on the contrast. Rays that meet no bone keep the neighbours' values
with zero thickness. Heights are interpolated bicubically to the 0.02 mm grid.

Accuracy: checked on the atlas's 141 um skull-only template against the README's thickness of
the same template measured on its 35 um label map (tests/test_sim_world.py; docs).

Labels: the mouse prior's scheme and labeller (``plugins/priors/mouse_atlas.py``
``SCHEME``/``label_vertices``) applied to the specimen's surface points with the scan's
landmarks: the same sutures and regions, derived the same way. Albedo: bone base colour with
coarse mottling and fine speckle; sutures darker.

Pose: in a stereotaxic frame, skull flat within a tilt of std 1.5 deg, yaw within +/- 5 deg,
the window site within 0.5 mm (std) of the holder point.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.interpolate import RectBivariateSpline

from biomill_core.arrays import FloatArray
from biomill_core.errors import InputError
from biomill_core.frames import Pri, Specimen
from biomill_core.geometry import Points
from biomill_core.paths import maga2017_dir
from biomill_core.values import Landmarks
from biomill_hardware.material.params import draw_material
from biomill_hardware.specimens.common import holder_pose, speckle_albedo, to_uint8
from biomill_hardware.specimens.truth import Grid, SpecimenTruth
from biomill_plugins.datasets.maga2017 import (
    BREGMA,
    LAMBDA,
    VAULT_ANTERIOR_MM,
    VAULT_BEHIND_LAMBDA_MM,
    VAULT_HALF_ML_MM,
    list_targets,
    plate_heights,
    read_landmarks,
    read_volume,
    stereotaxic_axes,
    vault_rays,
)
from biomill_plugins.priors.mouse_atlas import SCHEME, label_vertices

CELL_MM = 0.02
HALF_ML_MM = VAULT_HALF_ML_MM
SITE_APML = (-2.0, 2.5)
"""The window site (AP, ML) mm from Bregma: the default cranial window of the task."""
SUTURE_DARKEN = 0.62


def _fill(a: FloatArray) -> FloatArray:
    bad = ~np.isfinite(a)
    if not bad.any():
        return a
    if bad.all():
        raise InputError("mouse specimen: no bone found over the dorsal vault")
    _, (iy, ix) = ndimage.distance_transform_edt(bad, return_indices=True)
    out: FloatArray = a[iy, ix]
    return out


# The paper's mouse skulls are 0.27-0.51 mm thick (Sec. I); the 16 maga2017 scans read
# 0.256-0.307 mm at the site (2026-12-18). Outside this the scan is corrupt or not a vault.
SITE_THICKNESS_RANGE_MM = (0.1, 1.0)


def check_vault(
    name: str, path: Path, outer: FloatArray, inner: FloatArray, site_thickness_mm: float
) -> None:
    """Refuse a vault no skull has: surfaces not finite, or the site's thickness outside
    ``SITE_THICKNESS_RANGE_MM`` (a scan whose bytes are wrong can still decode)."""
    lo, hi = SITE_THICKNESS_RANGE_MM
    where = f"scan {name!r} ({str(path)!r})"
    if not (np.all(np.isfinite(outer)) and np.all(np.isfinite(inner))):
        raise InputError(f"{where}: the vault's surfaces are not finite; the file may be corrupt")
    if not lo <= site_thickness_mm <= hi:
        raise InputError(
            f"{where}: the skull is {site_thickness_mm:.3f} mm thick at the window site, "
            f"outside the plausible {lo}-{hi} mm; the file may be corrupt or not a mouse skull"
        )


def scan_names(targets_dir: Path | None = None) -> list[str]:
    root = targets_dir if targets_dir is not None else maga2017_dir()
    return [r.name for r in list_targets(root)]


def make_mouse(
    seed: int,
    *,
    targets_dir: Path | None = None,
    scan: str | None = None,
    holder_r_mm: tuple[float, float, float] | None = None,
) -> SpecimenTruth:
    """The mouse specimen of ``seed``: scan ``scan`` (a strain name) or one chosen from the
    seed among ``list_targets(targets_dir)`` (default ``maga2017_dir()``)."""
    rng = np.random.default_rng([seed, 2])
    root = targets_dir if targets_dir is not None else maga2017_dir()
    records = list_targets(root)
    if scan is None:
        rec = records[int(rng.integers(len(records)))]
    else:
        found = [r for r in records if r.name == scan]
        if not found:
            names = ", ".join(r.name for r in records)
            raise InputError(f"scan {scan!r} not in {str(root)!r}; valid: {names}")
        rec = found[0]
    volume = read_volume(rec.scan, Specimen)
    lm_ras = read_landmarks(rec.landmarks, Specimen)
    axes = stereotaxic_axes(lm_ras)
    lm_st = axes.coordinates(lm_ras.points)  # (AP, ML, DV) per landmark
    lam_ap = float(lm_st[lm_ras.names.index(LAMBDA), 0])
    y_lo, y_hi = lam_ap - VAULT_BEHIND_LAMBDA_MM, VAULT_ANTERIOR_MM

    xs, ys = vault_rays(lam_ap)
    out_c, in_c = plate_heights(volume, axes, xs, ys)
    missing = ~np.isfinite(out_c)
    out_c = _fill(out_c)
    in_c = np.where(missing, out_c, _fill(in_c))
    nx = round(2 * HALF_ML_MM / CELL_MM) + 1
    ny = round((y_hi - y_lo) / CELL_MM) + 1
    grid = Grid(-HALF_ML_MM, y_lo, CELL_MM, nx, ny)
    gx, gy = grid.axes()
    outer = RectBivariateSpline(ys, xs, out_c, kx=3, ky=3)(gy, gx)
    inner = RectBivariateSpline(ys, xs, in_c, kx=3, ky=3)(gy, gx)
    inner = np.minimum(inner, outer)

    # landmarks in {Specimen}: (ML, AP, DV)
    lm_s = Landmarks(lm_ras.names, Points(Specimen, lm_st[:, [1, 0, 2]]))
    # labels with the prior's labeller, in the scan's RAS (frame tag Pri: the labeller is
    # written for {Pri} but uses only the landmarks given with the points)
    xx, yy = np.meshgrid(gx, gy)
    pts_s = np.column_stack([xx.ravel(), yy.ravel(), outer.ravel()])
    basis = np.column_stack([axes.ml, axes.ap, axes.dv])
    ras = axes.origin + pts_s @ basis.T
    lab = label_vertices(
        Points(Pri, ras), Landmarks(lm_ras.names, Points(Pri, lm_ras.points.xyz))
    ).reshape(grid.shape)

    alb = speckle_albedo(
        rng, grid.shape, CELL_MM, (222.0, 208.0, 186.0), fine_std=0.08, coarse_std=0.06
    )
    suture = np.isin(lab, [SCHEME.index(n) for n in ("sagittal", "coronal", "lambdoid")])
    core = ndimage.binary_erosion(suture, iterations=3)  # a thin line (~0.1 mm) in the band
    alb[core] *= SUTURE_DARKEN

    iy = round((SITE_APML[0] - grid.y0_mm) / CELL_MM)
    ix = round((SITE_APML[1] - grid.x0_mm) / CELL_MM)
    site = np.array([SITE_APML[1], SITE_APML[0], float(outer[iy, ix])])
    t_site = float(outer[iy, ix] - inner[iy, ix])
    check_vault(rec.name, rec.scan, outer, inner, t_site)
    zy, zx = np.gradient(outer, CELL_MM)
    zyy, _ = np.gradient(zy, CELL_MM)
    _, zxx = np.gradient(zx, CELL_MM)
    k = 31  # 0.6 mm window for a stable curvature
    kappa = abs(float(np.mean((zxx + zyy)[iy - k : iy + k, ix - k : ix + k])) / 2)
    r_site = float(np.clip(1.0 / max(kappa, 1e-6), 2.0, 50.0))
    material = draw_material("mouse", rng, max(t_site, 0.05), r_site)
    pose = holder_pose(rng, site, holder_r_mm, tilt_deg=1.5, yaw_deg=5.0, offset_mm=0.5)
    bl = float(np.linalg.norm(lm_ras[BREGMA] - lm_ras[LAMBDA]))
    return SpecimenTruth(
        kind="mouse",
        name=f"mouse-{rec.name}-{seed}",
        seed=seed,
        grid=grid,
        outer_z_mm=outer,
        inner_z_mm=inner,
        membrane_mm=material.membrane_mm,
        labels=lab,
        scheme=SCHEME,
        albedo=to_uint8(alb),
        landmarks=lm_s,
        pose=pose,
        material=material,
        notes={
            "site_thickness_mm": t_site,
            "site_radius_mm": r_site,
            "bregma_lambda_mm": bl,
            "voxel_mm": float(np.mean(volume.voxel_size_mm)),
        },
    )


def parietal_thickness(truth: SpecimenTruth, normal: bool = True) -> FloatArray:
    """Thickness (mm) of the cells between Bregma and Lambda, 0.5-3 mm lateral (the README's
    parietal region); along the surface normal (vertical thickness x n_z) when ``normal``."""
    x, y = truth.grid.axes()
    lam_ap = float(truth.landmarks[LAMBDA][1])
    sel = (
        (y[:, None] <= 0.0)
        & (y[:, None] >= lam_ap)
        & (np.abs(x[None, :]) >= 0.5)
        & (np.abs(x[None, :]) <= 3.0)
    )
    t = truth.thickness_mm
    if normal:
        gy, gx = np.gradient(truth.outer_z_mm, truth.grid.cell_mm)
        t = t / np.sqrt(1.0 + gx**2 + gy**2)
    out: FloatArray = t[sel]
    return out
