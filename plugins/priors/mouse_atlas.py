"""The mouse skull prior A = {S, D, L} from the maga2017 CT atlas (paper Sec. IV-A).

Built from the 35.28 um label map of the population-average skull and its 45 landmarks, in
{Pri} = the atlas's RAS millimetres. The build takes about 20 s; it is cached as an .npz in
``cache_dir("priors")``, keyed by a hash of both source files and ``BUILDER_VERSION``. Derived
data is GPL-3.0 like its source and is never committed.

Axes. ``stereotaxic_axes`` (from ``biomill_plugins.datasets.maga2017``) gives Bregma-centred
AP (anterior +), ML (right +) and DV (dorsal +) unit vectors from the landmarks: ML is the mean
left->right direction of six bilateral landmark pairs, AP is Lambda->Bregma with its ML part
removed (flat skull: Bregma and Lambda at equal DV), DV = ML x AP. A task places a window
"AP, ML mm from Bregma" with ``surface_point(anatomy, ap_mm, ml_mm)`` (the point of S straight
below along -DV, with its normal) or ``axes.point(ap, ml)`` on the dorsal plane.

S, the outer dorsal surface of the cranial vault. The volume is cropped to the landmarks of
the vault (frontonasal "51", Bregma, Lambda, the lateral pairs 12/14, 15/17, 18/20 and the
posterior midline "19") plus 1 mm; skull (1) and endocranial space (15) are joined into one
solid so that the inner bone surface never appears, smoothed with a 1-voxel Gaussian and
meshed by marching cubes at 0.5 with a 2-voxel (70 um) step. Kept: vertices whose normal faces
dorsally (n . DV > 0.2) and that nothing of the solid covers along +DV (what a camera above
the skull sees), in the largest connected piece, trimming border vertices whose normal tips
below n . DV = 0.1. Vertex normals (area-weighted) are unit and point out of the skull.

D, thickness along the inward normal. From each vertex the label masks are sampled by
trilinear interpolation every 10 um along -n; the outer boundary is the first 0.5 crossing of
the solid, the inner the first 0.5 crossing into the endocranial space, or, where no cavity
lies beneath (e.g. the lateral frontal bone), the solid's falling 0.5 crossing. Crossings are
interpolated linearly between samples. Accuracy, on binary voxelised slabs 0.2-0.45 mm thick
tilted 10-40 deg (tests): mean error under 0.002 mm, each vertex within 0.025 mm (0.7 voxel);
a slab aligned with the voxel grid is off by up to half a voxel, the quantisation of a binary
mask. The label map's own segmentation uncertainty (about one voxel, 0.035 mm) dominates.
Rays that find no inner boundary within 3 mm keep 3 mm (a handful at the mesh border).

L, the labels (``SCHEME``); index 0 is ``background``. Distances are in the dorsal plane
(AP, ML) or to planes through landmarks; sutures are bands ``SUTURE_WIDTH_MM`` = 0.25 mm wide
and are drawn over the regions.

* ``sagittal``: |ML - midline(AP)| <= 0.125 mm between Lambda and the frontonasal landmark
  "51"; the midline is the polyline Lambda-Bregma-"51" (sagittal plus interfrontal suture).
* ``coronal``: within 0.125 mm of the plane through Bregma and the lateral pair 12/14.
* ``lambdoid``: within 0.125 mm of the plane through Lambda and the lateral pair 15/17.
* ``frontal_left/right``: anterior of the coronal plane, posterior of "51".
* ``parietal_left/right``: between the coronal and lambdoid planes.
* ``interparietal``: posterior of the lambdoid plane, anterior of the plane through 18/19/20.

Regions stop laterally at the polyline of the lateral landmarks 12/14, 15/17, 18/20 (|ML| by
AP) and are split left/right by the midline. The rest of S (nasal, occipital, temporal) is
background.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage import measure

from biomill_core.arrays import FloatArray, IntArray
from biomill_core.component import ComponentSpec
from biomill_core.errors import InputError
from biomill_core.frames import Pri
from biomill_core.geometry import Directions, Points
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import PriorSource
from biomill_core.paths import CORRUPT_FILE_ERRORS, cache_dir, cache_lock, maga2017_dir
from biomill_core.values import Anatomy, LabelScheme, Landmarks, TriangleMesh
from biomill_plugins.datasets.maga2017 import (
    BREGMA,
    FRONTONASAL,
    LABEL_ENDOCRANIAL,
    LABEL_SKULL,
    LAMBDA,
    TEMPLATE_LABELS,
    TEMPLATE_LANDMARKS,
    StereotaxicAxes,
    read_landmarks,
    read_volume,
    stereotaxic_axes,
)
from biomill_plugins.priors.population import population_thickness, thickness_range

BUILDER_VERSION = 1
SUTURE_WIDTH_MM = 0.25
SCHEME = LabelScheme(
    (
        "background",
        "sagittal",
        "coronal",
        "lambdoid",
        "frontal_left",
        "frontal_right",
        "parietal_left",
        "parietal_right",
        "interparietal",
    )
)

CROP_LANDMARKS = (FRONTONASAL, BREGMA, LAMBDA, "19", "12", "14", "15", "17", "18", "20")
CROP_MARGIN_MM = 1.0
MAX_THICKNESS_MM = 3.0
STEP_MM = 0.01
DORSAL_MIN_COS = 0.2

_marching_cubes: Any = measure.marching_cubes  # skimage is untyped

__all__ = [
    "BUILDER_VERSION",
    "SCHEME",
    "MouseAtlasConfig",
    "MouseAtlasPrior",
    "StereotaxicAxes",
    "build",
    "build_summary",
    "label_vertices",
    "parietal_mask",
    "stereotaxic_axes",
    "surface_point",
    "thickness_along_normals",
]


# ---------------------------------------------------------------- D: thickness


def _sample(
    volume: NDArray[Any], inv_affine: NDArray[np.floating[Any]], xyz: FloatArray
) -> FloatArray:
    ijk = xyz @ inv_affine[:3, :3].T + inv_affine[:3, 3]
    out: FloatArray = ndimage.map_coordinates(
        volume, ijk.T, order=1, mode="constant", cval=0.0, output=np.float64
    )
    return out


def _first_crossing(
    profile: FloatArray, steps: FloatArray, after: FloatArray, rising: bool
) -> FloatArray:
    """Per row, the first s > ``after`` where ``profile`` crosses 0.5 (NaN if none)."""
    hit = profile >= 0.5 if rising else profile < 0.5
    hit &= steps[None, :] > after[:, None]
    hit[:, 0] = False  # a crossing needs a sample before it
    j = np.argmax(hit, axis=1)
    found = hit[np.arange(len(j)), j]
    p0 = profile[np.arange(len(j)), j - 1]
    p1 = profile[np.arange(len(j)), j]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.clip(np.where(p1 != p0, (0.5 - p0) / (p1 - p0), 0.5), 0.0, 1.0)
    s = steps[j - 1] + frac * (steps[j] - steps[j - 1])
    out: FloatArray = np.where(found, s, np.nan)
    return out


def thickness_along_normals(
    solid: NDArray[Any],
    inner: NDArray[Any],
    affine: FloatArray,
    points: FloatArray,
    normals: FloatArray,
    *,
    max_mm: float = MAX_THICKNESS_MM,
    step_mm: float = STEP_MM,
) -> FloatArray:
    """Thickness (N,) mm from the outer surface to the inner boundary along -normals.

    ``solid`` is 1 inside the structure including its cavity, ``inner`` 1 inside the cavity,
    both voxel masks with ``affine`` voxel -> mm. The outer boundary is the first 0.5
    crossing of ``solid`` along -n starting 0.2 mm outside ``points``; the inner one the
    first crossing into ``inner`` or, if sooner, out of ``solid``. No inner boundary within
    ``max_mm``: ``max_mm``.
    """
    inv = np.linalg.inv(affine)
    steps = np.arange(-0.2, max_mm + 0.2, step_mm)
    out = np.empty(len(points))
    for lo in range(0, len(points), 4000):  # bounded memory
        p, n = points[lo : lo + 4000], normals[lo : lo + 4000]
        ray = (p[:, None, :] - steps[None, :, None] * n[:, None, :]).reshape(-1, 3)
        sol = _sample(solid, inv, ray).reshape(len(p), -1)
        cav = _sample(inner, inv, ray).reshape(len(p), -1)
        start = np.full(len(p), steps[0] - 1.0)
        t_out = _first_crossing(sol, steps, start, rising=True)
        t_out = np.where(np.isnan(t_out), 0.0, t_out)
        t_in = np.fmin(
            _first_crossing(cav, steps, t_out, rising=True),
            _first_crossing(sol, steps, t_out, rising=False),
        )
        th = np.where(np.isnan(t_in), max_mm, t_in - t_out)
        out[lo : lo + 4000] = np.clip(th, 0.0, max_mm)
    return out


# ---------------------------------------------------------------- L: labels


def _plane(a: FloatArray, b: FloatArray, c: FloatArray, towards: FloatArray) -> FloatArray:
    """(4,) plane n.x + d = 0 through a, b, c with n on the side of ``towards``."""
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    if n @ towards < 0:
        n = -n
    return np.append(n, -n @ a)


def label_vertices(vertices: Points[Pri], landmarks: Landmarks[Pri]) -> IntArray:
    """The class in ``SCHEME`` of every vertex, from the landmarks (module docstring)."""
    axes = stereotaxic_axes(landmarks)
    apml = axes.coordinates(vertices)
    ap, ml = apml[:, 0], apml[:, 1]
    lm = {k: axes.coordinates(Points(Pri, landmarks[k][None, :]))[0] for k in landmarks.names}
    xyz = vertices.xyz

    mid_ap = [lm[LAMBDA][0], 0.0, lm[FRONTONASAL][0]]
    mid = np.interp(ap, mid_ap, [lm[LAMBDA][1], 0.0, lm[FRONTONASAL][1]])
    rel = ml - mid
    right = rel > 0

    def lateral(left: str, right_: str) -> tuple[float, float]:
        return lm[left][0], 0.5 * (abs(lm[left][1]) + abs(lm[right_][1]))

    bounds = sorted([lateral("18", "20"), lateral("15", "17"), lateral("12", "14")])
    inside = np.abs(rel) <= np.interp(ap, [b[0] for b in bounds], [b[1] for b in bounds])

    def side(plane: FloatArray) -> FloatArray:
        d: FloatArray = xyz @ plane[:3] + plane[3]
        return d

    coronal = side(_plane(landmarks[BREGMA], landmarks["12"], landmarks["14"], axes.ap))
    lambdoid = side(_plane(landmarks[LAMBDA], landmarks["15"], landmarks["17"], axes.ap))
    occipital = side(_plane(landmarks["19"], landmarks["18"], landmarks["20"], axes.ap))

    half = SUTURE_WIDTH_MM / 2
    lab = np.zeros(len(xyz), dtype=np.int64)
    frontal = inside & (coronal > 0) & (ap <= lm[FRONTONASAL][0])
    parietal = inside & (coronal <= 0) & (lambdoid > 0)
    interparietal = inside & (lambdoid <= 0) & (occipital > 0)
    lab[frontal & ~right] = SCHEME.index("frontal_left")
    lab[frontal & right] = SCHEME.index("frontal_right")
    lab[parietal & ~right] = SCHEME.index("parietal_left")
    lab[parietal & right] = SCHEME.index("parietal_right")
    lab[interparietal] = SCHEME.index("interparietal")
    sagittal = (np.abs(rel) <= half) & (ap >= mid_ap[0]) & (ap <= mid_ap[2])
    lab[sagittal] = SCHEME.index("sagittal")
    lab[inside & (np.abs(coronal) <= half)] = SCHEME.index("coronal")
    lab[inside & (np.abs(lambdoid) <= half)] = SCHEME.index("lambdoid")
    return lab


# ---------------------------------------------------------------- S: the surface


def _crop_box(
    shape: tuple[int, ...], affine: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Voxel index range [i0, i1) holding the world box [lo, hi] mm."""
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    inv = np.linalg.inv(affine)
    ijk = corners @ inv[:3, :3].T + inv[:3, 3]
    i0 = np.maximum(np.floor(ijk.min(0)).astype(np.int64), 0)
    i1 = np.minimum(np.ceil(ijk.max(0)).astype(np.int64) + 1, np.array(shape, dtype=np.int64))
    return i0, i1


def _keep_largest_piece(mesh: Any) -> None:
    tri, counts, _ = mesh.cluster_connected_triangles()
    mesh.remove_triangles_by_mask(np.asarray(tri) != int(np.argmax(np.asarray(counts))))
    mesh.remove_unreferenced_vertices()


def _outer_surface(
    solid: NDArray[np.float32], affine: FloatArray, dv: FloatArray
) -> tuple[FloatArray, NDArray[np.int64], FloatArray]:
    """Vertices, faces and outward unit normals of the dorsal outer surface of ``solid``."""
    smooth = ndimage.gaussian_filter(solid, 1.0)
    verts, faces, vnorm, _ = _marching_cubes(smooth, 0.5, step_size=2)
    lin = affine[:3, :3]
    xyz = verts @ lin.T + affine[:3, 3]
    n = vnorm @ np.linalg.inv(lin)  # covectors transform by the inverse transpose
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    if np.linalg.det(lin) < 0:
        faces = faces[:, ::-1]

    inv = np.linalg.inv(affine)
    covered = np.zeros(len(xyz), dtype=bool)
    for s in np.arange(0.15, 4.0, 0.05):
        covered |= _sample(solid, inv, xyz + s * dv) >= 0.5
    keep = ~covered & (n @ dv > DORSAL_MIN_COS)

    # skimage's winding is opposite to its (outward) gradient normals: flip for Open3D.
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(xyz), o3d.utility.Vector3iVector(faces[:, [0, 2, 1]])
    )
    mesh.remove_vertices_by_mask(~keep)
    mesh.remove_duplicated_vertices()
    _keep_largest_piece(mesh)
    # No mesh smoothing: the Gaussian already smooths, and Taubin passes fold slivers over.
    mesh.compute_vertex_normals()
    if np.mean(np.asarray(mesh.vertex_normals) @ dv) < 0:  # guard the winding convention
        mesh.triangles = o3d.utility.Vector3iVector(np.asarray(mesh.triangles)[:, ::-1].copy())
        mesh.compute_vertex_normals()
    for _ in range(3):  # a few border normals tip past horizontal: trim them
        down = np.asarray(mesh.vertex_normals) @ dv <= DORSAL_MIN_COS / 2
        if not down.any():
            break
        mesh.remove_vertices_by_mask(down.tolist())
        _keep_largest_piece(mesh)
        mesh.compute_vertex_normals()
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.triangles, dtype=np.int64)
    vn = np.asarray(mesh.vertex_normals, dtype=np.float64)
    return v, f, vn


def _build_anatomy(atlas_dir: Path) -> Anatomy:
    volume = read_volume(atlas_dir / TEMPLATE_LABELS, Pri)
    landmarks = read_landmarks(atlas_dir / TEMPLATE_LANDMARKS, Pri)
    axes = stereotaxic_axes(landmarks)
    sel = np.array([landmarks[k] for k in CROP_LANDMARKS])
    i0, i1 = _crop_box(
        volume.data.shape, volume.affine, sel.min(0) - CROP_MARGIN_MM, sel.max(0) + CROP_MARGIN_MM
    )
    crop = volume.data[i0[0] : i1[0], i0[1] : i1[1], i0[2] : i1[2]]
    skull = crop == LABEL_SKULL
    cavity = crop == LABEL_ENDOCRANIAL
    if not skull.any() or not cavity.any():
        raise InputError(
            f"{volume.path}: no skull ({LABEL_SKULL}) or endocranial ({LABEL_ENDOCRANIAL}) "
            "voxels around the vault landmarks"
        )
    solid = (skull | cavity).astype(np.float32)
    inner = cavity.astype(np.float32)
    affine = volume.affine.copy()
    affine[:3, 3] += affine[:3, :3] @ i0  # the crop's own voxel -> mm

    v, f, vn = _outer_surface(solid, affine, axes.dv)
    thickness = thickness_along_normals(solid, inner, affine, v, vn)
    verts = Points(Pri, v)
    return Anatomy(
        name="mouse_atlas",
        surface=TriangleMesh(verts, f, Directions(Pri, vn)),
        thickness_mm=thickness,
        labels=label_vertices(verts, landmarks),
        scheme=SCHEME,
        landmarks=landmarks,
    )


# ---------------------------------------------------------------- cache


def _cache_path(atlas_dir: Path) -> Path:
    h = hashlib.sha256(f"mouse_atlas v{BUILDER_VERSION}".encode())
    for rel in (TEMPLATE_LABELS, TEMPLATE_LANDMARKS):
        path = atlas_dir / rel
        if not path.is_file():
            raise InputError(f"atlas file {str(path)!r} not found: expected {rel} under DIR")
        h.update(path.read_bytes())
    return cache_dir("priors") / f"mouse_atlas-{h.hexdigest()[:16]}.npz"


def _save(anatomy: Anatomy, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
    os.close(fd)
    np.savez_compressed(
        tmp,
        vertices=anatomy.surface.vertices.xyz,
        faces=anatomy.surface.faces,
        normals=anatomy.surface.normals.uvw,
        thickness=anatomy.thickness_mm,
        labels=anatomy.labels,
        scheme=np.array(anatomy.scheme.names),
        landmark_names=np.array(anatomy.landmarks.names),
        landmarks=anatomy.landmarks.points.xyz,
    )
    os.replace(tmp, path)  # atomic: a concurrent reader never sees half a file


def _load(path: Path) -> Anatomy:
    with np.load(path, allow_pickle=False) as z:
        return Anatomy(
            name="mouse_atlas",
            surface=TriangleMesh(
                Points(Pri, z["vertices"]), z["faces"], Directions(Pri, z["normals"])
            ),
            thickness_mm=z["thickness"],
            labels=z["labels"],
            scheme=LabelScheme(tuple(str(s) for s in z["scheme"])),
            landmarks=Landmarks(
                tuple(str(s) for s in z["landmark_names"]), Points(Pri, z["landmarks"])
            ),
        )


def build(atlas_dir: Path | None = None, force: bool = False) -> tuple[Anatomy, dict[str, Any]]:
    """The anatomy, from the cache unless ``force`` or absent, and its summary.

    The summary (``build_summary``) gains ``cache`` (the file), ``built`` (whether it was
    built now) and ``seconds`` (time taken).
    """
    t0 = time.perf_counter()
    root = atlas_dir if atlas_dir is not None else maga2017_dir()
    path = _cache_path(root)
    with cache_lock(path):  # a second process waits for the first one's build, then reads it
        built = force or not path.is_file()
        if built:
            anatomy = _build_anatomy(root)
            _save(anatomy, path)
        else:
            broken: tuple[type[BaseException], ...] = (*CORRUPT_FILE_ERRORS, InputError)
            try:
                anatomy = _load(path)
            except broken:  # a stale or broken cache: rebuild
                anatomy, built = _build_anatomy(root), True
                _save(anatomy, path)
    summary = build_summary(anatomy)
    summary.update(cache=str(path), built=built, seconds=round(time.perf_counter() - t0, 2))
    return anatomy, summary


# ---------------------------------------------------------------- summary and placement


def parietal_mask(anatomy: Anatomy) -> NDArray[np.bool_]:
    """Vertices between Bregma and Lambda (AP) and 0.5-3 mm lateral (|ML|)."""
    axes = stereotaxic_axes(anatomy.landmarks)
    c = axes.coordinates(anatomy.surface.vertices)
    lam = axes.coordinates(Points(Pri, anatomy.landmarks[LAMBDA][None, :]))[0, 0]
    mask: NDArray[np.bool_] = (
        (c[:, 0] <= 0) & (c[:, 0] >= lam) & (np.abs(c[:, 1]) >= 0.5) & (np.abs(c[:, 1]) <= 3)
    )
    return mask


def build_summary(anatomy: Anatomy) -> dict[str, Any]:
    """JSON-ready figures: vertex count, parietal thickness, Bregma-Lambda, label counts."""
    par = anatomy.thickness_mm[parietal_mask(anatomy)]
    p5, med, p95 = np.percentile(par, [5, 50, 95]) if par.size else (np.nan,) * 3
    bl = np.linalg.norm(anatomy.landmarks[BREGMA] - anatomy.landmarks[LAMBDA])
    counts = np.bincount(anatomy.labels, minlength=len(anatomy.scheme))
    return {
        "vertices": len(anatomy.surface),
        "faces": int(anatomy.surface.faces.shape[0]),
        "thickness_mm": {
            "region": "parietal, Bregma to Lambda, 0.5-3 mm lateral",
            "median": round(float(med), 4),
            "p5": round(float(p5), 4),
            "p95": round(float(p95), 4),
            "vertices": int(par.size),
        },
        "bregma_lambda_mm": round(float(bl), 4),
        "labels": {n: int(c) for n, c in zip(anatomy.scheme.names, counts, strict=True)},
    }


def surface_point(
    anatomy: Anatomy, ap_mm: float, ml_mm: float
) -> tuple[Points[Pri], Directions[Pri]]:
    """The point of S at stereotaxic (AP, ML) mm from Bregma, straight below along -DV,
    with its outward normal (interpolated from the three nearest vertices in the AP-ML plane).
    """
    axes = stereotaxic_axes(anatomy.landmarks)
    c = axes.coordinates(anatomy.surface.vertices)
    d, i = cKDTree(c[:, :2]).query([ap_mm, ml_mm], k=3)
    dist, idx = np.asarray(d, dtype=np.float64), np.asarray(i, dtype=np.int64)
    if dist[0] > 0.2:
        raise InputError(f"(AP {ap_mm}, ML {ml_mm}) mm from Bregma is outside the prior's surface")
    w = 1.0 / np.maximum(dist, 1e-9)
    w /= w.sum()
    dv = float(w @ c[idx, 2])
    normal = w @ anatomy.surface.normals.uvw[idx]
    return axes.point(ap_mm, ml_mm, dv), Directions(Pri, normal[None, :])


# ---------------------------------------------------------------- the component


@dataclass(frozen=True)
class MouseAtlasConfig:
    """``atlas_dir``: the maga2017 directory; empty means ``biomill_core.paths.maga2017_dir``.
    ``population``: target scans (by name) whose thickness widens D into a range per vertex
    (``population.py``): D becomes the smallest of the atlas's and theirs, and
    ``thickness_max_mm`` the largest. Empty: the atlas's D alone (the paper's prior).
    ``population_cap``: what ``thickness_max_mm`` is, so what bounds a controller's depth:
    the population's thickest (``thickest``) or the atlas's D (``atlas``: the population
    only lowers D)."""

    atlas_dir: str = ""
    population: tuple[str, ...] = ()
    population_cap: Literal["thickest", "atlas"] = "thickest"


class MouseAtlasPrior(PriorSource):
    """The maga2017 mouse skull prior: built on first use, then read from the cache."""

    def __init__(self, config: MouseAtlasConfig) -> None:
        self.config = config

    def load(self) -> Anatomy:
        root = maga2017_dir(self.config.atlas_dir or None)
        anatomy = build(root)[0]
        if not self.config.population:
            return anatomy
        rows = population_thickness(anatomy, root, self.config.population)
        lo, hi = thickness_range(anatomy, rows)
        if self.config.population_cap == "atlas":
            hi = anatomy.thickness_mm
        return dataclasses.replace(anatomy, thickness_mm=lo, thickness_max_mm=hi)

    def summary(self, anatomy: Anatomy) -> dict[str, Any]:
        """What ``biomill prior build`` prints."""
        return build_summary(anatomy)


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            PriorSource,
            "mouse_atlas",
            MouseAtlasPrior,
            MouseAtlasConfig,
            "Mouse skull from the maga2017 CT atlas: dorsal vault, thickness, sutures.",
        )
    ]
