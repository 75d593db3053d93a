"""What the run loop records of each stage, as a researcher looks at a run.

The scene is one transform tree rooted in {R} (entity ``r``): ``r/mi`` is placed by the
calibration's T_{Mi->R}, ``r/mi/pri`` by the registration's T_{Pri->Mi}, both as estimated,
so the prior, the reconstructed target and the plan meet where the run believed they were.
The rig's bodies and the tool are posed in {R} over the ``sim`` timeline from what its
drivers buffered (``Telemetry``); ground truth is the evaluator's to log, under ``truth/``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from biomill_core.arrays import FloatArray
from biomill_core.config import RunConfig
from biomill_core.context import ControlContext, MillingState
from biomill_core.frames import R
from biomill_core.geometry import Points
from biomill_core.interfaces import Recorder, Rig, Telemetry
from biomill_core.values import (
    Anatomy,
    CalibrationResult,
    LabelledPointCloud,
    LabelMask,
    MillingPlan,
    RegistrationResult,
    StereoCalibration,
    StereoPair,
    SurfaceMap,
    TaskConstraint,
)

ROOT = "r"  # {R}
MI = f"{ROOT}/mi"  # {Mi}, placed in {R} by T_{Mi->R}
PRI = f"{MI}/pri"  # {Pri}, placed in {Mi} by T_{Pri->Mi}
TOOL = f"{ROOT}/tool"  # {Tool}, posed over time from the encoders
RIG = f"{ROOT}/rig"  # the rig's bodies, each posed in {R}

WRENCH_PERIOD_S = 0.02
"""F/T wrench, tool pose and spindle at 50 Hz on the ``sim`` timeline."""
BODY_EVERY = 10
"""The arm's links at a tenth of that (5 Hz): enough to watch it move at 0.5 mm/s."""
PATH_EVERY = 5
"""The executed tip path keeps every fifth sample: 0.1 s apart, 50 um at 0.5 mm/s."""


def prior(rec: Recorder, anatomy: Anatomy, constraint: TaskConstraint) -> None:
    rec.classes(anatomy.scheme)
    rec.mesh(f"{PRI}/surface", anatomy.surface, labels=anatomy.labels.tolist())
    rec.points(f"{PRI}/landmarks", anatomy.landmarks.points)
    rec.path(f"{PRI}/contour", constraint.contour.points)


LEFT = f"{MI}/left"  # the left camera: {Mi} itself
RIGHT = f"{MI}/right"  # the right camera, placed by the lab's T_{CamR->Mi}


def stereo(rec: Recorder, pair: StereoPair, calibration: StereoCalibration) -> None:
    rec.frame(RIGHT, calibration.right_from_left.inverse())
    rec.image(LEFT, pair.left)
    rec.image(RIGHT, pair.right)


def surface(rec: Recorder, surface: SurfaceMap[Any], calibration: StereoCalibration) -> None:
    rec.points(f"{MI}/surface", surface.points)
    # the images drawn in 3D at the specimen: the cameras' frusta reach the surface
    distance = float(np.median(surface.points.xyz[:, 2])) if len(surface) else 100.0
    rec.camera(LEFT, calibration.left, distance)
    rec.camera(RIGHT, calibration.right, distance)


def segmentation(rec: Recorder, mask: LabelMask, labelled: LabelledPointCloud[Any]) -> None:
    rec.segmentation(f"{LEFT}/segmentation", mask)
    rec.points(f"{MI}/labelled", labelled.surface.points, labelled.labels.tolist())


def registration(rec: Recorder, reg: RegistrationResult) -> None:
    rec.frame(PRI, reg.transform)
    rec.scalar("registration/fitness", reg.fitness)
    rec.scalar("registration/inlier_rmse_mm", reg.inlier_rmse_mm)


def calibration(rec: Recorder, cal: CalibrationResult) -> None:
    rec.frame(MI, cal.transform)
    rec.curve(
        "calibration/residuals_mm", list(range(len(cal.residuals_mm))), cal.residuals_mm.tolist()
    )


def plan(rec: Recorder, plan: MillingPlan) -> None:
    rec.path(f"{ROOT}/plan/tau_open", plan.tau_open)
    rec.path(f"{ROOT}/plan/surface_path", plan.surface_path.points)
    rec.scalar("plan/geometric_error_mm", plan.geometric_error_mm)


class RunLog:
    """The parts of the record that follow the rig and the controller through time."""

    def __init__(self, rig: Rig, rec: Recorder) -> None:
        self._rec = rec
        self._telemetry = rig if isinstance(rig, Telemetry) else None
        self._since = -1.0
        self._pieces = 0
        self._state: MillingState | None = None
        self._spinning: bool | None = None
        self._gamma: dict[int, float] = {}
        if self._telemetry is not None:
            for body in self._telemetry.geometry():
                entity = f"{RIG}/{body.name}"
                rec.mesh(entity, body.mesh, rgba=body.rgba)
                rec.frame(entity, body.pose)

    def drain(self) -> None:
        """Log what the rig's drivers buffered since the last drain."""
        if self._telemetry is None:
            return
        tr = self._telemetry.trace(self._since, WRENCH_PERIOD_S)
        if len(tr) == 0:
            return
        rec = self._rec
        rec.series("rig/force_n", tr.time_s, tr.force_n, ("x", "y", "z"))
        rec.series("rig/torque_nmm", tr.time_s, tr.torque_nmm, ("x", "y", "z"))
        self._spindle(tr.time_s, tr.spindle)
        rec.poses(TOOL, tr.tool)
        for name, track in tr.bodies.items():
            rec.poses(f"{RIG}/{name}", track.every(BODY_EVERY))
        tip = tr.tool.matrices[::PATH_EVERY, :3, 3]
        if len(tip) >= 2:  # one piece per drain: the path grows without re-logging it
            rec.path(f"{ROOT}/executed/{self._pieces:04d}", Points(R, tip))
            self._pieces += 1
        self._since = float(tr.time_s[-1])

    def _spindle(self, t: FloatArray, on: NDArray[np.bool_]) -> None:
        """On/off at its changes only (each as the sample before and the one after, so the
        plot steps), not at 50 Hz: a run switches it a few dozen times."""
        prev = on[0] if self._spinning is None else self._spinning
        flips = np.flatnonzero(np.diff(np.r_[prev, on].astype(np.int8)))
        keep = np.unique(np.r_[flips - 1, flips].clip(0, len(on) - 1))
        if self._spinning is None:
            keep = np.unique(np.r_[0, keep])
        if len(keep):
            self._rec.series("rig/spindle", t[keep], on[keep].astype(np.float64)[:, None], ("on",))
        self._spinning = bool(on[-1])

    def step(self, ctx: ControlContext) -> None:
        """After a controller step: new probes coloured by Gamma_i, a state change."""
        if ctx.state is not self._state:
            self._rec.text("run/state", ctx.state.value)
            self._state = ctx.state
        if ctx.probes and ctx.gamma_by_index != self._gamma:
            self._gamma = dict(ctx.gamma_by_index)
            latest = {p.path_index: p for p in ctx.probes}  # a location's latest response
            idx = sorted(latest)
            xyz = np.array([latest[i].location.xyz[0] for i in idx])
            gamma = [ctx.gamma_by_index.get(i, 0.0) for i in idx]
            self._rec.points(f"{ROOT}/perception/probes", Points(R, xyz), values=gamma)


def resolved_config(cfg: RunConfig) -> dict[str, Any]:
    """Every role's component and all its parameters, as ``--config`` reads them back."""
    out: dict[str, Any] = {"seed": cfg.seed}
    for role, choice in {"task": cfg.task, **cfg.components}.items():
        out[role] = {"name": choice.name, **dataclasses.asdict(choice.config)}
    return out


def describe(cfg: RunConfig) -> Mapping[str, str | int | float | bool]:
    """The recording properties of a run from its config (a catalogue lists them)."""
    return {
        "task": cfg.task.name,
        "shape": str(getattr(cfg.task.config, "shape", "")),
        "components": json.dumps({role: c.name for role, c in cfg.components.items()}),
        "config": json.dumps(resolved_config(cfg), default=_plain),
    }


def _plain(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def describe_end(
    outcome: str, fault: str | None, sim_s: float, wall_s: float, refinements: int
) -> Mapping[str, str | int | float | bool]:
    """The recording properties a run adds when it ends (a catalogue lists them)."""
    return {
        "outcome": outcome,
        "fault": fault or "",
        "sim_seconds": float(sim_s),
        "wall_seconds": float(wall_s),
        "refinement_iterations": int(refinements),
        "finished": True,
    }
