"""``biomill experiment accuracy``: the paper's Exp II (Tables IV and V) in simulation.

Open-loop grooves on simulated eggs, planned by each trajectory optimiser on the same
specimens and milled by the MuJoCo rig; measured against the world's truth (this module is an
evaluator: the planners get only a surface map and two transforms).

* Lateral contour error (Table IV): each shape (circle of ``circle_radius_mm``, square and
  equilateral triangle of side ``side_mm``) milled as one pass ``lateral_depth_mm`` deep. At
  every contour point the groove's cross-section is read off the true height field along the
  contour's in-plane normal; its centre is the removal-weighted centroid of the part deeper
  than a fifth of its peak. The machined centreline is registered to the template by a
  translation (the paper registers machined contours to their templates), and the error is
  the distance of each registered centre from the template along the normal (near a corner
  only the part of the cross-section nearest this stretch of the template counts). These
  errors were fitted to nothing in the world.
* Depth error per layer (Table V): a circle of ``depth_circle_mm`` radius milled in one pass
  at each commanded depth; commanded minus realised depth below the true surface at the
  contour points (positive: shallower), the first 5 % of the loop (re-milled on closing)
  skipped, and the gears' error common to the circle removed as a contact-calibrated
  surface absorbs it (as ``biomill sim stats`` does). **The world's depth law (line load
  and gear error) was fitted to Table V**, so this column checks the planners against a
  world tuned to the paper, not the world against the paper.
* ``milling_min``: simulated minutes to execute one whole 4-layer window plan (circle of
  ``circle_radius_mm``, 0.32 mm deep: the open-loop group's statistical shell thickness) at
  the planner's feeds (``open_loop_spline``: the controllers' 0.5 mm/s).

The planners' surface map is the true outer surface within 2 mm of the contour, sampled
every 0.04 mm with the stereo reconstruction's measured depth noise (``surface_noise_mm``);
{Pri} = {Mi} = the specimen's frame shifted to its window site, and T_{Mi->R} the holder's
true pose: Exp II measures execution, perception is Exp I's.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any

import annotated_types as at
import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from biomill_core.arrays import FloatArray
from biomill_core.component import ComponentSpec
from biomill_core.frames import Mi, Pri, R
from biomill_core.geometry import Directions, Points, Transform
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Experiment, TrajectoryOptimiser
from biomill_core.registry import Registry
from biomill_core.values import DepthProfile, MillingPath, MillingPlan, SurfaceMap, TaskConstraint
from biomill_hardware.mujoco.scene import WORKSPACE_CENTRE_R_MM
from biomill_hardware.specimens import make_specimen
from biomill_hardware.specimens.truth import SpecimenTruth
from biomill_plugins.trajectory.bench import shape_xy

PAPER: dict[str, Any] = {
    "lateral_error_mm": {  # Table IV: mean, max, std
        "circle_r2": {"mean": 0.037, "max": 0.117, "std": 0.028},
        "circle_r3": {"mean": 0.040, "max": 0.149, "std": 0.029},
        "circle_r4": {"mean": 0.043, "max": 0.176, "std": 0.037},
        "square": {"mean": 0.039, "max": 0.128, "std": 0.035},
        "triangle": {"mean": 0.042, "max": 0.182, "std": 0.032},
    },
    "depth_error_mm": {  # Table V: mean, RMSE
        "0.06": {"mean": 0.000, "rmse": 0.027},
        "0.09": {"mean": 0.005, "rmse": 0.027},
        "0.12": {"mean": 0.008, "rmse": 0.025},
    },
    "milling_min": 23.8,  # Table VI's proposed egg window (with probing and refinement)
}
DEPTH_NOTE = "the world's depth law (line load, gear error) was fitted to Table V"
OPEN_LOOP_FEED_MM_S = 0.5  # the controllers' milling feed (feed_mm_s)
WINDOW_DEPTH_MM = 0.32
HOLDER: tuple[float, float, float] = (
    float(WORKSPACE_CENTRE_R_MM[0]),
    float(WORKSPACE_CENTRE_R_MM[1]),
    float(WORKSPACE_CENTRE_R_MM[2]),
)
"""Where the backend's holder puts the window site (``MujocoBackend.connect``)."""


@dataclass(frozen=True)
class AccuracyConfig:
    """Specimens ``seed``.. (eggs); planners compared on each; the grooves' geometry."""

    specimens: Annotated[int, at.Ge(1), at.Le(200)] = 10
    seed: int = 0
    planner: tuple[str, ...] = ("open_loop_spline", "casadi_nlp")
    shapes: tuple[str, ...] = ("circle", "square", "triangle")
    circle_radius_mm: Annotated[float, at.Gt(0.5), at.Le(5.0)] = 3.0
    side_mm: Annotated[float, at.Gt(1.0), at.Le(8.0)] = 4.0
    lateral_depth_mm: Annotated[float, at.Gt(0.0), at.Le(0.3)] = 0.09
    depths_mm: tuple[float, ...] = (0.06, 0.09, 0.12)
    depth_circle_mm: Annotated[float, at.Gt(0.5), at.Le(5.0)] = 2.0
    skip_window: bool = False  # leave out the 4-layer window run (milling_min)
    surface_noise_mm: Annotated[float, at.Ge(0.0), at.Le(0.2)] = 0.024
    out: str = ""


def _planner(registry: Registry, name: str, **overrides: Any) -> TrajectoryOptimiser:
    """``name`` at its defaults, with those of ``overrides`` its config has."""
    spec = registry.spec(TrajectoryOptimiser, name)
    base = spec.config()
    names = {f.name for f in dataclasses.fields(base)}
    config = dataclasses.replace(base, **{k: v for k, v in overrides.items() if k in names})
    return registry.get(TrajectoryOptimiser, name, config)


def _site_frame(truth: SpecimenTruth) -> tuple[FloatArray, Transform[Mi, R]]:
    """The window site (specimen frame) and T_{Mi->R} with {Mi} = {Specimen} moved to it."""
    site = np.asarray(truth.landmarks["window_site"], dtype=np.float64)
    shift = np.eye(4)
    shift[:3, 3] = site
    return site, Transform(Mi, R, truth.pose.matrix @ shift)


def _surface(
    truth: SpecimenTruth, site: FloatArray, reach: float, noise: float, seed: int
) -> SurfaceMap[Mi]:
    """The true outer surface near the site every 0.04 mm, with depth noise, in {Mi}."""
    g = truth.grid
    x, y = g.axes()
    step = max(1, round(0.04 / g.cell_mm))
    xs, ys = x[::step], y[::step]
    z = truth.outer_z_mm[::step, ::step]
    grad: list[FloatArray] = list(np.gradient(truth.outer_z_mm, g.cell_mm))
    gy, gx = grad
    xx, yy = np.meshgrid(xs, ys)
    keep = (np.abs(xx - site[0]) <= reach) & (np.abs(yy - site[1]) <= reach)
    rng = np.random.default_rng([seed, 0xACC])
    pts = np.c_[xx[keep], yy[keep], z[keep] + rng.normal(0.0, noise, int(keep.sum()))] - site
    n = np.c_[-gx[::step, ::step][keep], -gy[::step, ::step][keep], np.ones(int(keep.sum()))]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return SurfaceMap(Points(Mi, pts), Directions(Mi, n))


def _constraint(xy: FloatArray, depth: float) -> TaskConstraint:
    contour = MillingPath(
        Points(Pri, np.c_[xy, np.zeros(len(xy))]),
        Directions(Pri, np.tile([0.0, 0.0, 1.0], (len(xy), 1))),
        True,
    )
    return TaskConstraint(contour, DepthProfile(np.full(len(xy), depth)))


def _execute(rig: Any, plan: MillingPlan) -> float:
    """Mill ``plan.tau_open`` open loop at its planned feeds; returns the simulated seconds."""
    feed = getattr(plan, "tau_feed_mm_s", None)
    tau = plan.tau_open.xyz
    speeds = np.full(len(tau), OPEN_LOOP_FEED_MM_S) if feed is None else np.asarray(feed)
    above = tau[:1] + 1.0 * plan.surface_path.normals.uvw[:1]
    rig.arm.follow(Points(R, above), 5.0)
    rig.spindle.set_running(True)
    t0 = rig.now_s()
    rig.arm.follow(Points(R, tau[:1]), 0.2)
    # one guarded move per run of (nearly) equal planned feed
    bins = np.round(speeds / 0.02) * 0.02
    cuts = np.flatnonzero(np.diff(bins) != 0) + 1
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(tau)], strict=True):
        rig.arm.follow(Points(R, tau[a:b]), float(max(bins[a], 0.02)))
    rig.spindle.set_running(False)
    return float(rig.now_s() - t0)


def _rig(truth: SpecimenTruth, seed: int) -> Any:
    from biomill_hardware.mujoco.backend import MujocoConfig, MujocoRig

    return MujocoRig(MujocoConfig(), truth, seed, microscope=False)


def lateral_errors(
    top: FloatArray, truth: SpecimenTruth, path_s: FloatArray, closed: bool = True
) -> FloatArray:
    """|registered groove centre - template| (mm) at every point of ``path_s`` (K, 2)."""
    g = truth.grid
    removed = truth.outer_z_mm - top
    t = np.roll(path_s, -1, 0) - np.roll(path_s, 1, 0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    nrm = np.c_[t[:, 1], -t[:, 0]]
    off = np.arange(-0.8, 0.8 + 1e-9, 0.005)
    pts = path_s[:, None, :] + off[None, :, None] * nrm[:, None, :]
    cols = (pts[..., 0] - g.x0_mm) / g.cell_mm
    rows = (pts[..., 1] - g.y0_mm) / g.cell_mm
    prof = map_coordinates(removed, [rows.ravel(), cols.ravel()], order=1).reshape(rows.shape)
    # near a corner the normal line also crosses the other side's groove: keep only the part
    # of the profile whose nearest template point lies within 0.5 mm of arc of this one
    seg = np.linalg.norm(np.diff(np.vstack([path_s, path_s[:1]]), axis=0), axis=1)
    arc = np.r_[0.0, np.cumsum(seg)[:-1]]
    _, nearest = cKDTree(path_s).query(pts.reshape(-1, 2))
    gap = np.abs(arc[np.asarray(nearest).reshape(rows.shape)] - arc[:, None])
    gap = np.minimum(gap, seg.sum() - gap)  # a closed contour's arc wraps
    prof = np.where(gap <= 0.5, prof, 0.0)
    peak = prof.max(axis=1, keepdims=True)
    w = np.where(prof > 0.2 * peak, prof, 0.0)
    centre_off = (w * off).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-12)
    # registration to the template: the translation t minimising sum ((e_i - t.n_i)^2), the
    # point-to-line least squares (a mean of the offsets would find only half of a shift
    # on a circle, where the mean of n n^T is I / 2)
    t_reg = np.linalg.lstsq(nrm, centre_off, rcond=None)[0]
    err: FloatArray = np.abs(centre_off - nrm @ t_reg)
    return err


def _lateral(
    registry: Registry, name: str, truth: SpecimenTruth, seed: int, shape: str, c: AccuracyConfig
) -> FloatArray:
    size = c.circle_radius_mm if shape == "circle" else c.side_mm
    xy = shape_xy(shape, size)
    site, mi_to_r = _site_frame(truth)
    surface = _surface(truth, site, float(np.max(np.abs(xy))) + 2.0, c.surface_noise_mm, seed)
    planner = _planner(
        registry, name, layers=1, safety_mm=0.0, initial_margin_mm=0.0, fixtures="egg"
    )
    plan = planner.plan(
        _constraint(xy, c.lateral_depth_mm), Transform(Pri, Mi, np.eye(4)), surface, mi_to_r
    )
    rig = _rig(truth, seed)
    try:
        _execute(rig, plan)
        from biomill_hardware.mujoco.backend import workpiece_of

        top = np.array(workpiece_of(rig).top_z_mm)
    finally:
        rig.close()
    return lateral_errors(top, truth, xy + site[:2])


def _depth(
    registry: Registry, name: str, truth: SpecimenTruth, seed: int, depth: float, c: AccuracyConfig
) -> FloatArray:
    from biomill_hardware.mujoco.backend import workpiece_of
    from biomill_hardware.stats import _gear_offset_s

    xy = shape_xy("circle", c.depth_circle_mm)
    site, mi_to_r = _site_frame(truth)
    g = truth.grid
    px, py = xy[:, 0] + site[0], xy[:, 1] + site[1]
    ix = np.clip(np.round((px - g.x0_mm) / g.cell_mm).astype(int), 0, g.nx - 1)
    iy = np.clip(np.round((py - g.y0_mm) / g.cell_mm).astype(int), 0, g.ny - 1)
    surf = truth.outer_z_mm[iy, ix]
    rig = _rig(truth, seed)
    try:
        # the gears' error common to the circle, absorbed by a contact-calibrated surface
        path_s = np.c_[px, py, surf + 0.5 - depth]
        common = float(np.mean(_gear_offset_s(rig, truth, path_s)))
        shift = np.eye(4)
        shift[2, 3] = -common
        lift = Transform(R, R, truth.pose.matrix @ shift @ np.linalg.inv(truth.pose.matrix))
        mi_to_r_cal = lift @ mi_to_r
        surface = _surface(truth, site, c.depth_circle_mm + 2.0, c.surface_noise_mm, seed)
        planner = _planner(
            registry, name, layers=1, safety_mm=0.0, initial_margin_mm=0.0, fixtures="egg"
        )
        plan = planner.plan(
            _constraint(xy, depth), Transform(Pri, Mi, np.eye(4)), surface, mi_to_r_cal
        )
        _execute(rig, plan)
        real = surf - workpiece_of(rig).top_z_mm[iy, ix]
    finally:
        rig.close()
    out: FloatArray = (depth - real)[len(xy) // 20 :]
    return out


def _window_minutes(
    registry: Registry, name: str, truth: SpecimenTruth, seed: int, c: AccuracyConfig
) -> float:
    xy = shape_xy("circle", c.circle_radius_mm)
    site, mi_to_r = _site_frame(truth)
    surface = _surface(truth, site, c.circle_radius_mm + 2.0, c.surface_noise_mm, seed)
    planner = _planner(registry, name, layers=4, fixtures="egg")
    plan = planner.plan(
        _constraint(xy, WINDOW_DEPTH_MM), Transform(Pri, Mi, np.eye(4)), surface, mi_to_r
    )
    rig = _rig(truth, seed)
    try:
        return _execute(rig, plan) / 60.0
    finally:
        rig.close()


def _stats(e: FloatArray) -> dict[str, float]:
    return {
        "mean": round(float(np.mean(e)), 4),
        "std": round(float(np.std(e)), 4),
        "max": round(float(np.max(e)), 4),
    }


class Accuracy(Experiment):
    """Lateral and depth accuracy of open-loop grooves, planner against planner."""

    def __init__(self, config: AccuracyConfig) -> None:
        self.config = config

    def run(self, registry: Registry) -> Mapping[str, Any]:
        c = self.config
        for name in c.planner:
            registry.spec(TrajectoryOptimiser, name)  # unknown names refused before milling
        lateral: dict[str, dict[str, list[FloatArray]]] = {
            p: {s: [] for s in c.shapes} for p in c.planner
        }
        depth: dict[str, dict[float, list[FloatArray]]] = {
            p: {d: [] for d in c.depths_mm} for p in c.planner
        }
        minutes: dict[str, list[float]] = {p: [] for p in c.planner}
        for i in range(c.specimens):
            seed = c.seed + i
            truth = make_specimen("egg", seed, holder_r_mm=HOLDER)
            for name in c.planner:
                for shape in c.shapes:
                    lateral[name][shape].append(_lateral(registry, name, truth, seed, shape, c))
                for d in c.depths_mm:
                    depth[name][d].append(_depth(registry, name, truth, seed, d, c))
                if not c.skip_window:
                    minutes[name].append(_window_minutes(registry, name, truth, seed, c))
        planners: dict[str, Any] = {}
        for name in c.planner:
            allp = (
                np.concatenate([e for s in c.shapes for e in lateral[name][s]])
                if c.shapes
                else np.zeros(1)
            )
            row: dict[str, Any] = {
                "lateral_error_mm": {
                    **_stats(allp),
                    "per_shape": {s: _stats(np.concatenate(lateral[name][s])) for s in c.shapes},
                },
                "depth_error_mm": {
                    f"{d:.2f}": {
                        "mean": round(float(np.mean(np.concatenate(depth[name][d]))), 4),
                        "rmse": round(
                            float(np.sqrt(np.mean(np.concatenate(depth[name][d]) ** 2))), 4
                        ),
                    }
                    for d in c.depths_mm
                },
                "depth_error_note": DEPTH_NOTE,
                "milling_min": round(float(np.mean(minutes[name])), 2) if minutes[name] else None,
            }
            planners[name] = row
        result = {
            "planners": planners,
            "specimens": c.specimens,
            "seed": c.seed,
            "shapes": {
                "circle_radius_mm": c.circle_radius_mm,
                "side_mm": c.side_mm,
                "lateral_depth_mm": c.lateral_depth_mm,
            },
            "depth_sign": "commanded minus realised (positive: shallower)",
            "milling_min_is": "simulated minutes of one 4-layer window plan, open loop",
            "paper": PAPER,
        }
        if c.out:
            os.makedirs(c.out, exist_ok=True)
            with open(os.path.join(c.out, "result.json"), "w") as fh:
                json.dump(result, fh, indent=2)
        return result

    def report(self, result: Mapping[str, Any]) -> str:
        lines = [
            f"{'planner':<18} {'lateral mean/std/max mm':<26} depth mean/rmse mm ({DEPTH_NOTE})"
        ]
        for name, row in result["planners"].items():
            lat = row["lateral_error_mm"]
            dep = "  ".join(
                f"{k}: {v['mean']:+.4f}/{v['rmse']:.4f}" for k, v in row["depth_error_mm"].items()
            )
            lines.append(f"{name:<18} {lat['mean']:.4f}/{lat['std']:.4f}/{lat['max']:.4f}    {dep}")
            for s, v in lat["per_shape"].items():
                lines.append(f"  {s:<16} {v['mean']:.4f}/{v['std']:.4f}/{v['max']:.4f}")
            lines.append(f"  milling_min      {row['milling_min']}")
        lines.append(f"paper: {PAPER}")
        return "\n".join(lines)


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            Experiment,
            "accuracy",
            Accuracy,
            AccuracyConfig,
            "Exp II (Tables IV-V): lateral and depth accuracy of open-loop grooves, per planner.",
        )
    ]
