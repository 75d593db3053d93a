"""Labelled dorsal surfaces of the individual maga2017 CT scans, for measuring registrars.

Each scan's outer dorsal vault is built the way the prior's is (``mouse_atlas``: crop to the
vault landmarks plus 1 mm, Gaussian-smoothed marching cubes, keep what a camera above the
skull sees) from the bone mask CT >= ``BONE_THRESHOLD``, and labelled with ``mouse_atlas``'s
scheme from the scan's *own* landmarks. Those labels are an oracle: a segmenter that never
errs. A registrar measured on them gives an upper bound on what it reaches with a real one.

The scans have 0.141 mm voxels, four times the atlas's. The CT intensity is resampled
``upsample`` times finer (linear) before thresholding so that the mesher, which steps two
voxels, gives vertices about 0.14 mm apart rather than 0.28 mm and the iso-surface follows
the intensity between voxels instead of the voxel staircase.

Surfaces are cached in ``cache_dir("registration")`` keyed by the scan's bytes and
``BUILDER_VERSION``: derived data of GPL-3.0 scans, never committed.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from biomill_core.arrays import FloatArray, IntArray
from biomill_core.errors import InputError
from biomill_core.frames import Pri, Specimen
from biomill_core.geometry import Points
from biomill_core.paths import CORRUPT_FILE_ERRORS, cache_dir, cache_lock
from biomill_core.values import Landmarks
from biomill_plugins.datasets.maga2017 import (
    BONE_THRESHOLD,
    TargetRecord,
    read_landmarks,
    read_volume,
    stereotaxic_axes,
)
from biomill_plugins.priors.mouse_atlas import (
    CROP_LANDMARKS,
    CROP_MARGIN_MM,
    _crop_box,
    _outer_surface,
    label_vertices,
)

BUILDER_VERSION = 1


@dataclass(frozen=True)
class LabelledScan:
    """One scan's dorsal vault in {Spec}: ``points`` (K, 3) mm, outward unit ``normals``,
    ``labels`` (K,) in ``mouse_atlas.SCHEME`` and the scan's ``landmarks``."""

    name: str
    points: FloatArray
    normals: FloatArray
    labels: IntArray
    landmarks: Landmarks[Specimen]


def _build(record: TargetRecord, upsample: int) -> LabelledScan:
    volume = read_volume(record.scan, Specimen)
    landmarks = read_landmarks(record.landmarks, Specimen)
    axes = stereotaxic_axes(landmarks)
    sel = np.array([landmarks[k] for k in CROP_LANDMARKS])
    i0, i1 = _crop_box(
        volume.data.shape, volume.affine, sel.min(0) - CROP_MARGIN_MM, sel.max(0) + CROP_MARGIN_MM
    )
    crop = np.asarray(volume.data[i0[0] : i1[0], i0[1] : i1[1], i0[2] : i1[2]], dtype=np.float32)
    fine = ndimage.zoom(crop, upsample, order=1, grid_mode=False)
    solid = (fine >= BONE_THRESHOLD).astype(np.float32)
    if not solid.any():
        raise InputError(f"{record.scan}: no bone (>= {BONE_THRESHOLD}) around the vault")
    # zoom with grid_mode=False maps fine index j to coarse index j * (n - 1) / (m - 1).
    scale = (np.array(crop.shape) - 1) / (np.array(fine.shape) - 1)
    affine = volume.affine.copy()
    affine[:3, 3] += affine[:3, :3] @ i0
    affine[:3, :3] = affine[:3, :3] * scale[None, :]
    v, _, vn = _outer_surface(solid, affine, axes.dv)
    # label_vertices only relates the vertices to landmarks given in the same frame; it is
    # typed for {Pri}, so both are tagged {Pri} for this call alone.
    labels = label_vertices(
        Points(Pri, v), Landmarks(landmarks.names, Points(Pri, landmarks.points.xyz))
    )
    return LabelledScan(record.name, v, vn, labels, landmarks)


def _cache_path(record: TargetRecord, upsample: int) -> Path:
    h = hashlib.sha256(f"ct_targets v{BUILDER_VERSION} x{upsample}".encode())
    h.update(record.scan.read_bytes())
    h.update(record.landmarks.read_bytes())
    return cache_dir("registration") / f"{record.name}-{h.hexdigest()[:16]}.npz"


def labelled_scan(record: TargetRecord, upsample: int = 2) -> LabelledScan:
    """The scan's labelled dorsal vault, from the cache when it is there (module docstring)."""
    if upsample < 1:
        raise InputError(f"upsample must be >= 1, got {upsample}")
    path = _cache_path(record, upsample)
    landmarks = read_landmarks(record.landmarks, Specimen)
    with cache_lock(path):  # parallel trials on one scan build it once
        if path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    return LabelledScan(
                        record.name, z["points"], z["normals"], z["labels"], landmarks
                    )
            except CORRUPT_FILE_ERRORS:  # a broken cache: rebuild it
                pass
        scan = _build(record, upsample)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
        os.close(fd)
        np.savez_compressed(tmp, points=scan.points, normals=scan.normals, labels=scan.labels)
        os.replace(tmp, path)  # atomic: a concurrent reader never sees half a file
        return scan
