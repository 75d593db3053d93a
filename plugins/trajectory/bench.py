"""``bench_trajectory()``: how long the planners take (``biomill bench trajectory --json``).

Two plans of the issue's benchmark on a spherical cap of 21 mm radius (a hen egg's at its
window site) posed at the workspace centre: a circle of 3 mm radius with 4 layers (the
paper's egg window) and a square of 4 mm side, both 0.32 mm deep (the open-loop group's
statistical shell thickness, Sec. VI-D), each planned by ``open_loop_spline`` and
``casadi_nlp`` at their defaults. Times are wall and process CPU seconds of ``plan()``
alone, the best of ``repeats`` (the first call of a process also builds the CasADi
functions; it is reported as ``first_s``). The planner runs in one thread, so CPU time is
its time on one core.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from biomill_core.arrays import FloatArray
from biomill_core.frames import Mi, Pri, R
from biomill_core.geometry import Directions, Points, Transform
from biomill_core.interfaces import TrajectoryOptimiser
from biomill_core.values import DepthProfile, MillingPath, SurfaceMap, TaskConstraint
from biomill_plugins.trajectory.nlp import CasadiNlp, CasadiNlpConfig, NlpReport
from biomill_plugins.trajectory.obstacles import WORKSPACE_CENTRE_R_MM
from biomill_plugins.trajectory.open_loop import OpenLoopConfig, OpenLoopSpline

CAP_RADIUS_MM = 21.0
DEPTH_MM = 0.32


def shape_xy(shape: str, size_mm: float, spacing_mm: float = 0.05) -> FloatArray:
    """A closed contour (K, 2): a circle of radius ``size_mm``, or a square / equilateral
    triangle of side ``size_mm`` centred on the origin, sampled every ~``spacing_mm``."""
    if shape == "circle":
        k = max(int(np.ceil(2.0 * np.pi * size_mm / spacing_mm)), 8)
        a = np.linspace(0.0, 2.0 * np.pi, k, endpoint=False)
        circle: FloatArray = np.c_[size_mm * np.cos(a), size_mm * np.sin(a)]
        return circle
    corners: FloatArray
    if shape == "square":
        h = size_mm / 2.0
        corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    elif shape == "triangle":
        r = size_mm / np.sqrt(3.0)  # circumradius of an equilateral triangle
        ang = np.pi / 2.0 + np.arange(3) * 2.0 * np.pi / 3.0
        corners = np.asarray(np.c_[r * np.cos(ang), r * np.sin(ang)], dtype=np.float64)
    else:
        raise ValueError(f"unknown shape {shape!r}; valid: circle, square, triangle")
    out = []
    for i in range(len(corners)):
        p0, p1 = corners[i], corners[(i + 1) % len(corners)]
        k = max(int(np.ceil(np.linalg.norm(p1 - p0) / spacing_mm)), 2)
        t = np.linspace(0.0, 1.0, k, endpoint=False)[:, None]
        out.append(p0 + t * (p1 - p0))
    poly: FloatArray = np.concatenate(out)
    return poly


def cap_inputs(
    xy: FloatArray, depth_mm: float = DEPTH_MM
) -> tuple[TaskConstraint, Transform[Pri, Mi], SurfaceMap[Mi], Transform[Mi, R]]:
    """The planners' inputs for contour ``xy`` on the cap, {Pri} = {Mi}, {Mi} at the centre."""
    contour = MillingPath(
        Points(Pri, np.c_[xy, np.zeros(len(xy))]),
        Directions(Pri, np.tile([0.0, 0.0, 1.0], (len(xy), 1))),
        True,
    )
    constraint = TaskConstraint(contour, DepthProfile(np.full(len(xy), depth_mm)))
    reach = float(np.max(np.abs(xy))) + 2.0
    g = np.arange(-reach, reach + 1e-9, 0.04)
    x, y = np.meshgrid(g, g)
    z = -(x**2 + y**2) / (2.0 * CAP_RADIUS_MM)
    n = np.c_[x.ravel() / CAP_RADIUS_MM, y.ravel() / CAP_RADIUS_MM, np.ones(x.size)]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    surface = SurfaceMap(Points(Mi, np.c_[x.ravel(), y.ravel(), z.ravel()]), Directions(Mi, n))
    m = np.eye(4)
    m[:3, 3] = WORKSPACE_CENTRE_R_MM
    return constraint, Transform(Pri, Mi, np.eye(4)), surface, Transform(Mi, R, m)


def _time(planner: TrajectoryOptimiser, inputs: Any, repeats: int) -> dict[str, Any]:
    walls, cpus = [], []
    plan = None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        plan = planner.plan(*inputs)
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    out: dict[str, Any] = {
        "first_s": round(walls[0], 3),
        "wall_s": round(min(walls), 3),
        "cpu_s": round(min(cpus), 3),
    }
    rep = getattr(plan, "report", None)
    if isinstance(rep, NlpReport):
        out.update(
            knots=rep.knots,
            variables=rep.variables,
            ipopt_iterations=rep.iterations,
            sqp_rounds=rep.rounds,
            status=rep.status,
            planned_milling_s=round(rep.milling_s, 1),
        )
    return out


def bench_trajectory(repeats: int = 3) -> dict[str, Any]:
    cases = {"circle_r3_4_layers": ("circle", 3.0, 4), "square_l4": ("square", 4.0, 4)}
    out: dict[str, Any] = {"target_s": 2.0}
    for name, (shape, size, layers) in cases.items():
        inputs = cap_inputs(shape_xy(shape, size))
        out[name] = {
            "open_loop_spline": _time(OpenLoopSpline(OpenLoopConfig(layers=layers)), inputs, 1),
            "casadi_nlp": _time(CasadiNlp(CasadiNlpConfig(layers=layers)), inputs, repeats),
        }
    return out
