"""``bench_sim()``: how fast the simulated world runs (for ``biomill bench sim --json``).

realtime_factor: simulated over wall time while the spinning burr mills one pass of a 3 mm
radius circular groove through an eggshell (egg seed 0, about 0.32 mm thick at the window
site) at 0.5 mm/s, physics at 1 kHz, with the arm servo, the IK and the material model in
the loop. Rendering is excluded (no camera is rendered during milling). Feed: 0.5 mm/s, the
lower end of the speeds implied by Zhao et al. 2025 (arXiv:2503.04038: a 2-4 mm radius
cranial window milled in layers in 2.1 min on average by the same group's platform).

realtime_factor_cpu is the same run over the process's CPU time: on a machine shared with
other work the wall clock also counts time the process waited for a core, CPU time does not.
``cpu_us_per_control_period`` splits one control period (10 ms simulated) into physics
(``mj_step`` x 10 with the servo), material (``Workpiece.mill``), IK (amortised over the
path) and the rest (the coupling in Python), from a second, instrumented run of the groove.
The removal figures and the render time are documented in docs/performance.md.
"""

from __future__ import annotations

import os

# Offscreen rendering on the CPU (Mesa); must be set before MuJoCo first creates a context.
os.environ.setdefault("MUJOCO_GL", "egl")

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from biomill_core.frames import R, Specimen
from biomill_core.geometry import Points
from biomill_hardware.material import removal_throughput
from biomill_hardware.material.kernel import kernel_throughput
from biomill_hardware.mujoco.backend import MujocoConfig, MujocoRig, _engine_of, workpiece_of
from biomill_hardware.mujoco.robot import BURR_RADIUS_M, PHYSICS_DT_S
from biomill_hardware.mujoco.scene import WORKSPACE_CENTRE_R_MM
from biomill_hardware.specimens import make_specimen
from biomill_hardware.specimens.truth import SpecimenTruth

FEED_MM_S = 0.5
GROOVE_RADIUS_MM = 3.0


def circle_through_shell(truth: Any, radius_mm: float, n: int = 721) -> Points[R]:
    """A circle of ``radius_mm`` about the window site with the burr's lowest point on the
    inner boundary (a through cut), in {R}."""
    g = truth.grid
    x, y = g.axes()
    cx, cy = x[g.nx // 2], y[g.ny // 2]
    th = np.linspace(0.0, 2.0 * np.pi, n)
    px, py = cx + radius_mm * np.cos(th), cy + radius_mm * np.sin(th)
    jx = np.clip(np.round((px - g.x0_mm) / g.cell_mm).astype(int), 0, g.nx - 1)
    jy = np.clip(np.round((py - g.y0_mm) / g.cell_mm).astype(int), 0, g.ny - 1)
    pz = truth.inner_z_mm[jy, jx] + BURR_RADIUS_M * 1000.0
    pts: Points[R] = truth.pose.apply(Points(Specimen, np.column_stack([px, py, pz])))
    return pts


def _groove(truth: SpecimenTruth, seed: int, config: MujocoConfig, timed: bool) -> dict[str, Any]:
    """Mill the groove on a fresh rig; with ``timed``, split the CPU time by component."""
    rig = MujocoRig(config, truth, seed, microscope=False)
    spent = {"physics": 0.0, "material": 0.0, "ik": 0.0}
    try:
        path = circle_through_shell(truth, GROOVE_RADIUS_MM)
        first = Points(R, path.xyz[:1] + np.array([0.0, 0.0, 1.0]))
        rig.arm.follow(first, 5.0)
        rig.spindle.set_running(True)
        rig.arm.follow(Points(R, path.xyz[:1]), 0.2)
        if timed:
            engine = _engine_of(rig)
            clock = time.process_time

            def timing(key: str, fn: Callable[..., Any]) -> Callable[..., Any]:
                def wrapped(*args: Any, **kwargs: Any) -> Any:
                    t0 = clock()
                    try:
                        return fn(*args, **kwargs)
                    finally:
                        spent[key] += clock() - t0

                return wrapped

            # instance attributes shadow the methods for this rig only
            engine.servo.run = timing("physics", engine.servo.run)  # type: ignore[method-assign]
            engine.kin.ik_step = timing("ik", engine.kin.ik_step)  # type: ignore[method-assign]
            engine.material.mill = timing("material", engine.material.mill)  # type: ignore[method-assign]
        t_sim0, t_wall0, t_cpu0 = rig.now_s(), time.perf_counter(), time.process_time()
        rig.arm.follow(path, FEED_MM_S)
        wall = time.perf_counter() - t_wall0
        cpu = time.process_time() - t_cpu0
        sim = rig.now_s() - t_sim0
        removed = float(workpiece_of(rig).removed_mm3)
        rig.spindle.set_running(False)
    finally:
        rig.close()
    n_ctl = sim / config.control_dt_s
    per = {k: v / n_ctl * 1e6 for k, v in spent.items()}
    per["other"] = cpu / n_ctl * 1e6 - sum(per.values())
    per["total"] = cpu / n_ctl * 1e6
    return {"sim": sim, "wall": wall, "cpu": cpu, "removed": removed, "per_period_us": per}


def bench_sim(seed: int = 0, render: bool = True) -> dict[str, Any]:
    """The world's speed figures; prints nothing. ``render=False`` skips the render timing."""
    centre = (
        float(WORKSPACE_CENTRE_R_MM[0]),
        float(WORKSPACE_CENTRE_R_MM[1]),
        float(WORKSPACE_CENTRE_R_MM[2]),
    )
    truth = make_specimen("egg", seed, holder_r_mm=centre)
    config = MujocoConfig()
    run = _groove(truth, seed, config, timed=False)
    split = _groove(truth, seed, config, timed=True)["per_period_us"]
    cells_per_s = removal_throughput()
    kernel_cells_per_s, kernel_us = kernel_throughput()
    out: dict[str, Any] = {
        "realtime_factor": run["sim"] / run["wall"],
        "realtime_factor_cpu": run["sim"] / run["cpu"],
        "sim_s": run["sim"],
        "wall_s": run["wall"],
        "cpu_s": run["cpu"],
        "feed_mm_s": FEED_MM_S,
        "groove_radius_mm": GROOVE_RADIUS_MM,
        "physics_dt_s": PHYSICS_DT_S,
        "control_dt_s": config.control_dt_s,
        "removed_mm3": run["removed"],
        "cpu_us_per_control_period": split,
        "removal_cells_per_s": float(cells_per_s),
        "removal_kernel_cells_per_s": float(kernel_cells_per_s),
        "removal_kernel_us_per_segment": float(kernel_us),
    }
    if render:
        from biomill_hardware.mujoco.microscope import render_benchmark

        out["render_ms_per_stereo_pair"] = float(render_benchmark())
    return out
