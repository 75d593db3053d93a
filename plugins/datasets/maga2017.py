"""Readers for the maga2017 mouse skull CT data (Maga, Tustison & Avants 2017, GPL-3.0).

Written once, used by the mouse prior and by the simulator. Everything is in millimetres and
in each volume's RAS world coordinates (its NIfTI affine).

Landmarks are keyed by the Slicer markup ``label`` of each control point ("1" ... "51"; the
45 labels are not consecutive: 23, 26, 34, 35, 45 and 48 are absent). The label, not the
position in the file nor the ``id`` (an int in the template, a VTK node id in the targets),
is what the template and every target share. Bregma is "13" and Lambda is "16": in the
template they are 4.23 mm apart and both lie on the dorsal midline.

Any directory laid out like the shared one works::

    DIR/templates/...                      (the atlas, see ``TEMPLATE_LABELS``)
    DIR/targets/STRAIN.nii.gz              (CT intensity, uint8, bone >= BONE_THRESHOLD)
    DIR/target_landmarks/STRAIN.mrk.json   (the same 45 landmarks, Slicer markups JSON)
"""

from __future__ import annotations

import gzip
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic

import nibabel as nib
import numpy as np
from nibabel.spatialimages import SpatialImage
from numpy.typing import NDArray
from scipy import ndimage

from biomill_core.arrays import FloatArray, frozen
from biomill_core.errors import InputError
from biomill_core.frames import F
from biomill_core.geometry import Points
from biomill_core.values import Landmarks

BREGMA = "13"
"""Frontal-parietal junction on the dorsal midline."""
LAMBDA = "16"
"""Parietal-interparietal junction on the dorsal midline."""
FRONTONASAL = "51"
"""Dorsal midline landmark at the anterior end of the frontal bones (6.1 mm anterior of
Bregma in the template): the anterior end of the interfrontal suture."""
BILATERAL_PAIRS: tuple[tuple[str, str], ...] = (
    ("4", "5"),
    ("8", "9"),
    ("10", "11"),
    ("12", "14"),
    ("15", "17"),
    ("18", "20"),
)
"""(left, right) landmark pairs, mirror images across the midsagittal plane."""

TEMPLATE_LABELS = "templates/35_mic_23strain_mus_template_UCHAR-label.nii.gz"
TEMPLATE_LANDMARKS = "templates/45_LM-skull.mrk.json"
LABEL_SKULL = 1
LABEL_ENDOCRANIAL = 15
LABEL_MANDIBLE_RIGHT = 2
LABEL_MANDIBLE_LEFT = 21
BONE_THRESHOLD = 20
"""CT intensity at and above which a target voxel is bone (the original pipeline's value)."""


# ---------------------------------------------------------------- volumes


@dataclass(frozen=True)
class Volume(Generic[F]):
    """A voxel volume in frame F: ``data`` (I, J, K) and ``affine`` (4, 4) voxel -> RAS mm."""

    frame: type[F]
    data: NDArray[Any]
    affine: FloatArray
    path: Path

    def __post_init__(self) -> None:
        if np.asarray(self.data).ndim != 3:
            raise InputError(f"{self.path}: expected a 3-D volume, got shape {self.data.shape}")
        aff = frozen(self.affine, shape=(4, 4), what=f"{self.path} affine")
        if abs(np.linalg.det(aff[:3, :3])) < 1e-12:
            raise InputError(f"{self.path}: the affine is singular")
        object.__setattr__(self, "affine", aff)

    @property
    def voxel_size_mm(self) -> FloatArray:
        """Edge lengths (3,) of one voxel."""
        size: FloatArray = np.linalg.norm(self.affine[:3, :3], axis=0)
        return size

    def to_voxel(self, points: Points[F]) -> FloatArray:
        """Continuous voxel indices (N, 3) of ``points`` (voxel centres are integers)."""
        inv = np.linalg.inv(self.affine)
        ijk: FloatArray = points.xyz @ inv[:3, :3].T + inv[:3, 3]
        return ijk

    def to_world(self, ijk: NDArray[Any]) -> Points[F]:
        """RAS mm of continuous voxel indices (N, 3)."""
        xyz = np.asarray(ijk, dtype=np.float64) @ self.affine[:3, :3].T + self.affine[:3, 3]
        return Points(self.frame, xyz)


def read_volume(path: Path, frame: type[F]) -> Volume[F]:
    """Read a NIfTI volume (any dtype, as stored) with its affine, taken to be in ``frame``."""
    if not path.is_file():
        raise InputError(f"volume {str(path)!r} not found: expected a NIfTI .nii or .nii.gz file")
    try:
        if path.name.endswith(".gz"):
            _check_gzip(path)
        img = nib.load(str(path))
        if isinstance(img, SpatialImage):
            data = np.asarray(img.dataobj)
            affine = np.asarray(img.affine, dtype=np.float64)
    except Exception as exc:  # nibabel raises many types for a bad or truncated file
        raise InputError(f"cannot read {str(path)!r} as NIfTI: {exc}") from exc
    if not isinstance(img, SpatialImage):
        raise InputError(f"{str(path)!r} is not a volume image: expected NIfTI")
    return Volume(frame, data, affine, path)


def _check_gzip(path: Path) -> None:
    """Read the whole gzip stream once: Python's gzip checks its CRC-32 and length at the
    end, which nibabel's reader does not (a scan with 8 corrupted bytes read as bone-free)."""
    with gzip.open(path, "rb") as f:
        while f.read(1 << 22):
            pass


# ---------------------------------------------------------------- landmarks


def read_landmarks(path: Path, frame: type[F]) -> Landmarks[F]:
    """Read a Slicer markups ``.mrk.json`` into named landmarks in RAS mm.

    Names are the control points' ``label`` strings. LPS positions are converted to RAS by
    negating x and y; RAS files are taken as they are.
    """
    if not path.is_file():
        raise InputError(f"landmarks {str(path)!r} not found: expected a Slicer .mrk.json file")
    try:
        doc = json.loads(path.read_text())
        markup = doc["markups"][0]
        points = markup["controlPoints"]
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read {str(path)!r} as JSON: {exc}") from exc
    except (KeyError, IndexError, TypeError):
        raise InputError(
            f"{str(path)!r} is not a Slicer markups file: expected markups[0].controlPoints"
        ) from None
    system = str(markup.get("coordinateSystem", "LPS")).upper()
    units = str(markup.get("coordinateUnits", "mm"))
    if system not in ("LPS", "RAS"):
        raise InputError(f"{str(path)!r}: coordinateSystem {system!r}, expected LPS or RAS")
    if units != "mm":
        raise InputError(f"{str(path)!r}: coordinateUnits {units!r}, expected mm")
    names: list[str] = []
    xyz: list[list[float]] = []
    for i, cp in enumerate(points):
        try:
            name = str(cp["label"])
            pos = [float(v) for v in cp["position"]]
        except (KeyError, TypeError, ValueError):
            raise InputError(
                f"{str(path)!r}: control point {i} needs a label and a 3-number position"
            ) from None
        if len(pos) != 3:
            raise InputError(f"{str(path)!r}: control point {name!r} position is not 3 numbers")
        names.append(name)
        xyz.append(pos)
    if not names:
        raise InputError(f"{str(path)!r}: no control points")
    if len(set(names)) != len(names):
        raise InputError(f"{str(path)!r}: duplicate landmark labels")
    arr = np.array(xyz, dtype=np.float64)
    if system == "LPS":
        arr[:, :2] *= -1.0
    return Landmarks(tuple(names), Points(frame, arr))


# ---------------------------------------------------------------- anatomical axes


@dataclass(frozen=True)
class StereotaxicAxes(Generic[F]):
    """Bregma-centred skull axes in frame F, as a stereotaxic atlas uses them (flat skull).

    ``ml`` points to the animal's right: the mean of the bilateral landmark pairs' left->right
    directions. ``ap`` points anterior: Lambda->Bregma with its ML part removed, so Bregma
    and Lambda have the same DV coordinate. ``dv`` = ml x ap points dorsal. All unit (3,).
    """

    frame: type[F]
    origin: FloatArray
    ap: FloatArray
    ml: FloatArray
    dv: FloatArray

    def coordinates(self, points: Points[F]) -> FloatArray:
        """(N, 3) AP, ML, DV mm of ``points`` relative to Bregma (anterior, right, dorsal +)."""
        basis = np.column_stack([self.ap, self.ml, self.dv])
        out: FloatArray = (points.xyz - self.origin) @ basis
        return out

    def point(self, ap_mm: float, ml_mm: float, dv_mm: float = 0.0) -> Points[F]:
        """The point at stereotaxic coordinates (AP, ML, DV) mm from Bregma."""
        xyz = self.origin + ap_mm * self.ap + ml_mm * self.ml + dv_mm * self.dv
        return Points(self.frame, xyz[None, :])


def stereotaxic_axes(landmarks: Landmarks[F]) -> StereotaxicAxes[F]:
    """The skull's AP/ML/DV axes from the maga2017 landmarks (template or target)."""
    lr = [landmarks[r] - landmarks[left] for left, r in BILATERAL_PAIRS]
    ml = np.mean([v / np.linalg.norm(v) for v in lr], axis=0)
    ml /= np.linalg.norm(ml)
    bl = landmarks[BREGMA] - landmarks[LAMBDA]
    ap = bl - (bl @ ml) * ml
    ap /= np.linalg.norm(ap)
    dv = np.cross(ml, ap)
    origin = np.array(landmarks[BREGMA], dtype=np.float64)
    return StereotaxicAxes(landmarks.points.frame, origin, ap, ml, dv)


# ---------------------------------------------------------------- targets


@dataclass(frozen=True)
class TargetRecord:
    """One individual scan: ``name`` (the strain), its CT ``scan`` and ``landmarks`` files."""

    name: str
    scan: Path
    landmarks: Path


def list_targets(root: Path) -> list[TargetRecord]:
    """Every ``root/targets/NAME.nii.gz`` with its ``root/target_landmarks/NAME.mrk.json``.

    Sorted by name. Landmark files without a scan are ignored; a scan without landmarks, a
    missing folder or an empty one is an ``InputError`` saying what is expected.
    """
    layout = "DIR/targets/NAME.nii.gz beside DIR/target_landmarks/NAME.mrk.json"
    scans_dir, marks_dir = root / "targets", root / "target_landmarks"
    if not root.is_dir():
        raise InputError(f"target directory {str(root)!r} does not exist: expected {layout}")
    for d in (scans_dir, marks_dir):
        if not d.is_dir():
            raise InputError(f"{str(d)!r} is missing: expected {layout}")
    scans = sorted(scans_dir.glob("*.nii.gz"))
    if not scans:
        raise InputError(f"no *.nii.gz scans in {str(scans_dir)!r}: expected {layout}")
    records = []
    missing = []
    for scan in scans:
        name = scan.name[: -len(".nii.gz")]
        marks = marks_dir / f"{name}.mrk.json"
        if marks.is_file():
            records.append(TargetRecord(name, scan, marks))
        else:
            missing.append(marks.name)
    if missing:
        raise InputError(
            f"{len(missing)} scan(s) in {str(scans_dir)!r} have no landmarks in "
            f"{str(marks_dir)!r}: missing {', '.join(missing)}"
        )
    return records


# ---------------------------------------------------------------- the dorsal plate on rays

RAY_STEP_Z_MM = 0.02
RAY_TOP_MM, RAY_BOTTOM_MM = 2.5, -3.5
"""Vertical rays from DV +2.5 to -3.5 mm (stereotaxic), sampled every 0.02 mm."""
VAULT_RAY_STEP_MM = 0.05
VAULT_HALF_ML_MM = 5.0
VAULT_BEHIND_LAMBDA_MM, VAULT_ANTERIOR_MM = 2.0, 3.0
"""The dorsal vault read: rays every 0.05 mm over ML within +-5 mm and AP from Lambda - 2 mm
to Bregma + 3 mm (the simulator's specimen and the population prior alike)."""


def vault_rays(lambda_ap_mm: float) -> tuple[FloatArray, FloatArray]:
    """The rays' stereotaxic (ML, AP) axes over a vault whose Lambda lies at ``lambda_ap_mm``."""
    xs = np.arange(-VAULT_HALF_ML_MM, VAULT_HALF_ML_MM + 1e-9, VAULT_RAY_STEP_MM)
    ys = np.arange(
        lambda_ap_mm - VAULT_BEHIND_LAMBDA_MM, VAULT_ANTERIOR_MM + 1e-9, VAULT_RAY_STEP_MM
    )
    return xs, ys


def _crossing(
    prof: FloatArray, level: FloatArray, start: NDArray[np.int64], rising: bool
) -> FloatArray:
    """Per row, the first sample index >= start where ``prof`` crosses ``level``, as a
    fractional index (linear interpolation); NaN where none."""
    ns = prof.shape[1]
    idx = np.arange(ns)[None, :]
    hit = (prof >= level[:, None]) if rising else (prof < level[:, None])
    hit &= idx >= np.maximum(start, 1)[:, None]
    j = np.argmax(hit, axis=1)
    found = hit[np.arange(len(j)), j]
    rows = np.arange(len(j))
    p0, p1 = prof[rows, j - 1], prof[rows, j]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.clip(np.where(p1 != p0, (level - p0) / (p1 - p0), 0.5), 0.0, 1.0)
    out: FloatArray = np.where(found, j - 1 + frac, np.nan)
    return out


def plate_heights(
    volume: Volume[F], axes: StereotaxicAxes[F], xs: FloatArray, ys: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Outer and inner heights z (len(ys), len(xs)) of the dorsal bone plate on vertical rays
    at stereotaxic (ML = xs, AP = ys); NaN where a ray meets no bone. The plate is the first
    run of intensity >= BONE_THRESHOLD from above, bounded by its full width at half maximum
    (the method and its accuracy: ``biomill_hardware.specimens.mouse``)."""
    data = ndimage.gaussian_filter(np.asarray(volume.data, dtype=np.float32), 0.5)
    coeffs = ndimage.spline_filter(data, order=3)  # once, not per row
    inv = np.linalg.inv(volume.affine)
    zs = np.arange(RAY_TOP_MM, RAY_BOTTOM_MM, -RAY_STEP_Z_MM)
    outer = np.full((len(ys), len(xs)), np.nan)
    inner = np.full((len(ys), len(xs)), np.nan)
    basis = np.column_stack([axes.ml, axes.ap, axes.dv])  # specimen xyz -> RAS offsets
    for iy, y in enumerate(ys):
        pts = np.stack(np.meshgrid(xs, [y], zs, indexing="ij"), axis=-1).reshape(-1, 3)
        ras = axes.origin + pts @ basis.T
        ijk = ras @ inv[:3, :3].T + inv[:3, 3]
        raw = ndimage.map_coordinates(
            coeffs, ijk.T, order=3, mode="constant", cval=0.0, prefilter=False
        )
        prof: FloatArray = np.asarray(raw, dtype=np.float64).reshape(len(xs), len(zs))
        bone = prof >= BONE_THRESHOLD
        has = bone.any(axis=1)
        j_in = np.argmax(bone, axis=1)
        idx = np.arange(len(zs))[None, :]
        exit_ = (~bone) & (idx > j_in[:, None])
        j_out = np.where(exit_.any(axis=1), np.argmax(exit_, axis=1), len(zs) - 1)
        inside = (idx >= j_in[:, None]) & (idx < j_out[:, None])
        peak = np.where(inside, prof, -np.inf).max(axis=1)
        j_peak = np.argmax(np.where(inside, prof, -np.inf), axis=1)
        level = np.maximum(float(BONE_THRESHOLD), 0.5 * peak)
        f_out = _crossing(prof, level, np.maximum(j_in - 1, 0), rising=True)
        f_in = _crossing(prof, level, j_peak, rising=False)
        ok = has & np.isfinite(f_out) & np.isfinite(f_in)
        outer[iy] = np.where(ok, RAY_TOP_MM - f_out * RAY_STEP_Z_MM, np.nan)
        inner[iy] = np.where(ok, RAY_TOP_MM - f_in * RAY_STEP_Z_MM, np.nan)
    return outer, inner
