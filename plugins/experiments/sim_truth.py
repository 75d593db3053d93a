"""Evaluator-side truth queries of the MuJoCo world shared by the calibration experiment and
the tool-tip detector's training script (never used by a plugin under test)."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.interpolate import RegularGridInterpolator

from biomill_core.arrays import FloatArray
from biomill_core.errors import InputError
from biomill_core.interfaces import Rig
from biomill_hardware.mujoco import microscope
from biomill_hardware.mujoco.backend import MujocoRig, true_burr, true_mi_to_r, truth_of
from biomill_hardware.specimens.truth import SpecimenTruth


def _outer(truth: SpecimenTruth) -> RegularGridInterpolator:
    x, y = truth.grid.axes()
    return RegularGridInterpolator((y, x), truth.outer_z_mm, bounds_error=False, fill_value=None)


def height_above_surface(truth: SpecimenTruth, p_r: FloatArray) -> FloatArray:
    """Vertical ({Specimen} z) height (K,) of points (K, 3) in {R} above the true outer surface."""
    m = truth.pose.matrix
    p_s = (np.atleast_2d(p_r) - m[:3, 3]) @ m[:3, :3]
    out: FloatArray = p_s[:, 2] - _outer(truth)(p_s[:, [1, 0]])
    return out


def surface_r(truth: SpecimenTruth, xy_s: FloatArray) -> FloatArray:
    """The true outer surface (K, 3) in {R} at {Specimen} positions ``xy_s`` (K, 2)."""
    xy = np.atleast_2d(xy_s)
    z = _outer(truth)(xy[:, [1, 0]])
    m = truth.pose.matrix
    out: FloatArray = np.c_[xy, z] @ m[:3, :3].T + m[:3, 3]
    return out


def depth_error_along(truth: SpecimenTruth, p_r: FloatArray, n_r: FloatArray) -> FloatArray:
    """Signed distance (K,) along the unit normals ``n_r`` from the true surface to ``p_r``
    (> 0: the point lies outside the structure): the root t of p - t n on the surface,
    by bisection over +-3 mm."""
    m = truth.pose.matrix
    p_s = (np.atleast_2d(p_r) - m[:3, 3]) @ m[:3, :3]
    n_s = np.atleast_2d(n_r) @ m[:3, :3]
    f = _outer(truth)

    def g(t: FloatArray) -> FloatArray:
        q = p_s - t[:, None] * n_s
        out: FloatArray = q[:, 2] - f(q[:, [1, 0]])
        return out

    lo = np.full(len(p_s), -3.0)
    hi = np.full(len(p_s), 3.0)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        above = g(mid) > 0.0  # still outside: the surface is further along -n
        lo = np.where(above, mid, lo)
        hi = np.where(above, hi, mid)
    out: FloatArray = 0.5 * (lo + hi)
    return out


def true_tip_pixels(rig: Rig) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The burr centre's true pixels in the left and right images and its position in {Mi},
    by the TRUE camera model (with distortion)."""
    handles = rig._handles if isinstance(rig, MujocoRig) else None
    if handles is None:
        raise InputError("true_tip_pixels needs a MuJoCo rig with its microscope")
    cam = microscope.true_camera_model(handles)
    p_mi = true_mi_to_r(rig).inverse().apply(true_burr(rig)).xyz
    uv_l, _ = cv2.projectPoints(p_mi, np.zeros(3), np.zeros(3), cam.left.k, cam.left.dist)
    rl = cam.right_from_left.matrix
    uv_r, _ = cv2.projectPoints(
        p_mi, cv2.Rodrigues(rl[:3, :3])[0], rl[:3, 3], cam.right.k, cam.right.dist
    )
    return (
        np.asarray(uv_l, np.float64).reshape(2),
        np.asarray(uv_r, np.float64).reshape(2),
        np.asarray(p_mi, np.float64).reshape(3),
    )


def site_r(rig: Rig) -> tuple[FloatArray, SpecimenTruth]:
    """The window site (the specimen grid's centre) on the true surface, in {R}."""
    truth = truth_of(rig)
    g = truth.grid
    xs, ys = g.axes()
    return surface_r(truth, np.array([[xs[g.nx // 2], ys[g.ny // 2]]]))[0], truth
