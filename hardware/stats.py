"""Honesty statistics of the simulated world (``biomill sim stats``).

Samples N specimens and reports the ground-truth figures a reader checks against the
literature. Depth errors come from open-loop milling in the full MuJoCo world: the servoed
arm tracks the commanded circle with the spindle on, and the tracking error, the servo's
yielding to the cutting force and the material's compliance chain make the realised depth
deviate from the commanded one.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from biomill_core.arrays import FloatArray
from biomill_core.frames import R, Specimen
from biomill_core.geometry import Points
from biomill_hardware.material.params import BURR_RADIUS_MM, FT_NOISE_N
from biomill_hardware.material.workpiece import Workpiece
from biomill_hardware.specimens import SpecimenKind, SpecimenTruth, make_specimen

WINDOW_RADIUS_MM: dict[str, float] = {"egg": 3.0, "mouse": 1.5, "cochlea": 0.5}
"""The window whose thickness is summarised: the paper's r = 3 mm egg window, the task's
default 1.5 mm mouse window, a 1 mm cochleostomy."""
DEPTH_CIRCLE_MM: dict[str, float] = {"egg": 2.0, "mouse": 1.5, "cochlea": 1.0}
"""Radius of the open-loop circle of the depth test (the paper's Table IV: r = 2 mm)."""
COMMANDED_DEPTHS_MM = (0.06, 0.09, 0.12)
DEPTH_FEED_MM_S = 0.5
"""Feed of the depth test: the controllers' milling feed (``feed_mm_s``)."""
DEPTH_SPECIMENS_MAX = 6


def window_site(truth: SpecimenTruth) -> FloatArray:
    name = {"egg": "window_site", "cochlea": "cochleostomy_site"}.get(truth.kind)
    if name is not None:
        return np.asarray(truth.landmarks[name], dtype=np.float64)
    from biomill_hardware.specimens.mouse import SITE_APML

    return np.array([SITE_APML[1], SITE_APML[0], 0.0])


def normal_thickness(truth: SpecimenTruth) -> FloatArray:
    """Thickness along the outer surface's normal: vertical thickness x n_z."""
    gy, gx = np.gradient(truth.outer_z_mm, truth.grid.cell_mm)
    out: FloatArray = truth.thickness_mm / np.sqrt(1.0 + gx**2 + gy**2)
    return out


def window_thickness(truth: SpecimenTruth) -> FloatArray:
    site = window_site(truth)
    x, y = truth.grid.axes()
    r = WINDOW_RADIUS_MM[truth.kind]
    sel = (x[None, :] - site[0]) ** 2 + (y[:, None] - site[1]) ** 2 <= r * r
    out: FloatArray = normal_thickness(truth)[sel]
    return out


def measured_kt_over_kb(truth: SpecimenTruth) -> tuple[float, float]:
    """k_b and k_t/k_b read off simulated force-displacement curves: probe the intact flap,
    then cut the groove of the window through (top = inner) and probe again."""
    wp = Workpiece(truth)
    site = window_site(truth)
    x, y = truth.grid.axes()
    r = WINDOW_RADIUS_MM[truth.kind]
    rr = np.sqrt((x[None, :] - site[0]) ** 2 + (y[:, None] - site[1]) ** 2)
    probe_xy = site[:2] + np.array([max(r - 0.9, 0.0), 0.0])
    m = wp.params
    d = np.linspace(0.0, 10.0 * m.soften_after_mm, 41)
    k_mid = 0.5 * (d[1:] + d[:-1])

    def curve() -> FloatArray:
        f = np.array([wp.probe_force_magnitude(probe_xy, float(v)) for v in d])
        return f

    def slopes(f: FloatArray) -> tuple[float, float]:
        k = np.diff(f) / np.diff(d)
        return float(np.mean(k[k_mid < m.soften_after_mm])), float(
            np.mean(k[k_mid > 2.0 * m.soften_after_mm])
        )

    kb0, _ = slopes(curve())
    groove = np.abs(rr - r) <= BURR_RADIUS_MM
    wp.carve(groove, truth.inner_z_mm)
    ks, ke = slopes(curve())
    return kb0, ke / ks


def _gear_offset_s(rig: Any, truth: SpecimenTruth, path_s: FloatArray) -> FloatArray:
    """The normal (specimen z) part of the true minus the encoder-reported burr position at
    each point of ``path_s`` (mm): the arm's gear transmission error there."""
    from biomill_hardware.mujoco.backend import _engine_of

    e = _engine_of(rig)
    pts_r = truth.pose.apply(Points(Specimen, path_s)).xyz / 1000.0
    q = e.kin.solve(pts_r[0], e.q_cmd)
    out = np.empty(len(pts_r))
    for k, target in enumerate(pts_r):
        for _ in range(3):
            q, _ = e.kin.ik_step(q, target)
        d_r = e.kin.burr_pose(e.servo.te.link(q))[0] - e.kin.burr_pose(q)[0]
        out[k] = float((truth.pose.matrix[:3, :3].T @ d_r)[2]) * 1000.0
    return out


def open_loop_depth_errors(truth: SpecimenTruth, depth_mm: float, seed: int) -> FloatArray:
    """Commanded minus realised depth (mm) at the path points of an open-loop circle cut at
    ``depth_mm`` below the true surface by the MuJoCo rig (positive: shallower than
    commanded). The burr plunges at the circle's start, mills one turn at
    ``DEPTH_FEED_MM_S`` and the first 5 % of the circle (re-milled on closing) is skipped."""
    from biomill_hardware.mujoco.backend import MujocoConfig, MujocoRig, workpiece_of

    site = window_site(truth)
    g = truth.grid
    rc = DEPTH_CIRCLE_MM[truth.kind]
    a = np.linspace(0.0, 2 * np.pi, 721)
    px = site[0] + rc * np.cos(a)
    py = site[1] + rc * np.sin(a)
    ix = np.clip(np.round((px - g.x0_mm) / g.cell_mm).astype(int), 0, g.nx - 1)
    iy = np.clip(np.round((py - g.y0_mm) / g.cell_mm).astype(int), 0, g.ny - 1)
    surf = truth.outer_z_mm[iy, ix]
    path_s = np.column_stack([px, py, surf - depth_mm + BURR_RADIUS_MM])
    # the milling model for every kind (the rig would drill a cochlea: drilling.py)
    rig = MujocoRig(MujocoConfig(), truth, seed, microscope=False, material=Workpiece(truth))
    # The paper's paths rest on a contact-calibrated surface, measured by the same arm's
    # encoders, which absorbs the gears' error common to the window; only its variation
    # along the circle is left. Referring the depth to the true surface instead would add
    # that common offset, which no lab's cut carries.
    path_s[:, 2] -= float(np.mean(_gear_offset_s(rig, truth, path_s)))
    path = truth.pose.apply(Points(Specimen, path_s))
    above = truth.pose.apply(Points(Specimen, path_s[:1] + np.array([0.0, 0.0, 1.0])))
    try:
        rig.arm.follow(above, 5.0)
        rig.spindle.set_running(True)
        rig.arm.follow(Points(R, path.xyz[:1]), 0.2)
        rig.arm.follow(path, DEPTH_FEED_MM_S)
        rig.spindle.set_running(False)
        real = surf - workpiece_of(rig).top_z_mm[iy, ix]
    finally:
        rig.close()
    skip = len(a) // 20
    out: FloatArray = (depth_mm - real)[skip:]
    return out


def sim_stats(kind: SpecimenKind, n: int = 20, seed: int = 0) -> dict[str, Any]:
    """The JSON object of ``biomill sim stats --task KIND --n N --seed S``."""
    if n < 2:
        raise ValueError("sim_stats: n must be at least 2 (a between-specimen std)")
    means, stds, kbs, ratios = [], [], [], []
    errors: dict[float, list[FloatArray]] = {d: [] for d in COMMANDED_DEPTHS_MM}
    for i in range(n):
        truth = make_specimen(kind, seed + i)
        t = window_thickness(truth)
        means.append(float(np.mean(t)))
        stds.append(float(np.std(t)))
        kb, ratio = measured_kt_over_kb(truth)
        kbs.append(kb)
        ratios.append(ratio)
        if i < DEPTH_SPECIMENS_MAX:
            for d in COMMANDED_DEPTHS_MM:
                errors[d].append(open_loop_depth_errors(truth, d, seed + i))
    depth: dict[str, dict[str, float]] = {}
    for d, errs in errors.items():
        e = np.concatenate(errs)
        depth[f"{d:.2f}"] = {
            "mean": round(float(np.mean(e)), 4),
            "rmse": round(float(np.sqrt(np.mean(e**2))), 4),
        }
    kb_arr = np.array(kbs)
    return {
        "task": kind,
        "n": n,
        "seed": seed,
        "thickness_mm": {
            "mean": round(float(np.mean(means)), 4),
            "between_std": round(float(np.std(means, ddof=1)), 4),
            "within_std": round(float(np.mean(stds)), 4),
            "window_radius_mm": WINDOW_RADIUS_MM[kind],
        },
        "k_b": {
            "mean": round(float(kb_arr.mean()), 2),
            "cv": round(float(kb_arr.std(ddof=1) / kb_arr.mean()), 4),
            "unit": "N/mm",
        },
        "kt_over_kb": {
            "mean": round(float(np.mean(ratios)), 4),
            "std": round(float(np.std(ratios, ddof=1)), 4),
        },
        "ft_noise_n": round(FT_NOISE_N, 5),
        "depth_error_mm": depth,
        "depth_error_specimens": min(n, DEPTH_SPECIMENS_MAX),
        "depth_error_sign": "commanded minus realised (positive: shallower)",
        "stereo_reprojection_px": _reprojection_px(seed),
    }


def _reprojection_px(seed: int) -> float | None:
    """The lab calibration's RMS reprojection error, if the microscope model provides it."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering on the CPU
    try:
        from biomill_hardware.mujoco import microscope
    except ImportError:
        return None
    fn = getattr(microscope, "lab_calibration", None)
    if fn is None:
        return None
    return round(float(fn(seed).reprojection_px), 4)
