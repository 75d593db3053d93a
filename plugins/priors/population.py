"""A population's thickness at a prior's vertices: the spread that one atlas's D does not carry.

The atlas gives one thickness per vertex of S. Across mice the same place differs: behind
Lambda the skull thins steeply, and a few tenths of a millimetre of shape move that slope
(docs/method.md, twenty-third round). Given CT scans of other mice (maga2017 targets, by
name), this reads each one's dorsal plate on vertical rays in its own stereotaxic frame (the
measurement of ``biomill_plugins.datasets.maga2017.plate_heights``), carries the prior's
vertices into that frame by a thin-plate spline through the landmarks that the prior and the
scan share, and takes the plate's thickness along its surface normal (vertical thickness x
n_z) there. Vertices outside a scan's vault read NaN for it.

The scans named stand for the mice the prior was learned from, so not the specimen a run
mills: the cranial experiment leaves each of its scans out of the population.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.interpolate import RBFInterpolator, RegularGridInterpolator

from biomill_core.arrays import FloatArray
from biomill_core.errors import InputError
from biomill_core.frames import Pri
from biomill_core.geometry import Points
from biomill_core.paths import cache_dir, cache_lock
from biomill_core.values import Anatomy
from biomill_plugins.datasets.maga2017 import (
    LAMBDA,
    VAULT_RAY_STEP_MM,
    list_targets,
    plate_heights,
    read_landmarks,
    read_volume,
    stereotaxic_axes,
    vault_rays,
)

VERSION = 1
TPS_SMOOTHING = 1e-3
"""A near-interpolating spline: hand-placed landmarks are good to ~0.05 mm (the README)."""


def scan_thickness(anatomy: Anatomy, scan: Path, landmarks: Path) -> FloatArray:
    """(V,) the scan's plate thickness along its normal at each of the prior's vertices."""
    volume = read_volume(scan, Pri)
    lm = read_landmarks(landmarks, Pri)
    axes = stereotaxic_axes(lm)
    lam_ap = float(axes.coordinates(Points(Pri, lm[LAMBDA][None, :]))[0, 0])
    xs, ys = vault_rays(lam_ap)  # the simulator's rays over the vault
    outer, inner = plate_heights(volume, axes, xs, ys)
    zy, zx = np.gradient(outer, VAULT_RAY_STEP_MM)
    normal = (outer - inner) / np.sqrt(1.0 + zx**2 + zy**2)
    shared = [n for n in anatomy.landmarks.names if n in lm.names]
    if len(shared) < 10:
        raise InputError(
            f"scan {str(scan)!r}: {len(shared)} landmarks shared with the prior; need 10"
        )
    prior_axes = stereotaxic_axes(anatomy.landmarks)
    src = prior_axes.coordinates(Points(Pri, np.array([anatomy.landmarks[n] for n in shared])))
    dst = axes.coordinates(Points(Pri, np.array([lm[n] for n in shared])))
    warp = RBFInterpolator(src, dst, kernel="thin_plate_spline", smoothing=TPS_SMOOTHING)
    at = warp(prior_axes.coordinates(anatomy.surface.vertices))  # (AP, ML, DV) in the scan
    read = RegularGridInterpolator((ys, xs), normal, bounds_error=False, fill_value=np.nan)
    out: FloatArray = read(at[:, :2])
    return out


def population_thickness(anatomy: Anatomy, root: Path, scans: Sequence[str]) -> FloatArray:
    """(S, V): ``scan_thickness`` of each scan named, from the cache when built before."""
    records = {r.name: r for r in list_targets(root)}
    missing = [s for s in scans if s not in records]
    if missing:
        raise InputError(
            f"population scans {missing} not in {str(root)!r}; valid: {', '.join(records)}"
        )
    h = hashlib.sha256(f"population v{VERSION}".encode())
    h.update(np.ascontiguousarray(anatomy.surface.vertices.xyz).tobytes())
    for s in scans:
        st = records[s].scan.stat()
        h.update(f"{s}:{st.st_size}:{records[s].landmarks.stat().st_size}".encode())
    path = cache_dir("priors") / f"population-{h.hexdigest()[:16]}.npz"
    with cache_lock(path):
        if path.is_file():
            with np.load(path, allow_pickle=False) as z:
                cached: FloatArray = z["thickness"]
            return cached
        rows = np.array(
            [scan_thickness(anatomy, records[s].scan, records[s].landmarks) for s in scans]
        )
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
        os.close(fd)
        np.savez_compressed(tmp, thickness=rows)
        os.replace(tmp, path)
    return rows


def thickness_range(anatomy: Anatomy, population: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Per vertex, the smallest and the largest thickness of the atlas and the population
    (where a scan read NaN, the others decide; where all did, the atlas alone)."""
    d = anatomy.thickness_mm
    rows = np.vstack([d[None, :], population])
    with np.errstate(invalid="ignore"):
        lo: FloatArray = np.nanmin(rows, axis=0)
        hi: FloatArray = np.nanmax(rows, axis=0)
    return lo, hi
