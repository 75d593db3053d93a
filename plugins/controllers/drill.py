"""Drilling along an axis (the cochleostomy): the state-adaptive machine, and an open-loop drill.

The plan's surface path is the opening's rim on the measured surface; its centroid is the
entry and the burr's axis (the rig's fixed approach direction, ``Arm.pose`` z) passes through
it; the rim's mean normal checks that the axis reaches the site through the access. Depth is
measured along the axis from the contact the still burr makes at the entry.

``state_adaptive_drill`` (Sec. V's machine, one location on the axis):

S_open  drill (spindle on) in ``open_layer_mm`` layers at ``open_feed_mm_s`` to D_P - Delta d_p
        (D_P the prior's thickness at the site, Delta d_p = ``margin_mm``, both in thickness,
        along the axis over the cosine of its tilt); then S_perc
S_perc  passive perceiver: the F/T samples of the layers while they fed (Coulson's transients;
        from the second refinement on: the first settles the thrust at the slower feed);
        active: the spindle stops and the still burr probes the hole's floor (the cap's
        stiffness against the first probe's). g2: Gamma_trans >= Gamma_th -> S_term, else
        S_refi; past D_P + ``max_over_prior_mm`` or ``max_refinements``: S_term (fault noted)
S_refi  one layer at ``refine_feed_mm_s``, its depth shrinking as the cap thins by the prior:
        Delta = clip(``refine_fraction`` (D_P - d), ``min_layer_mm``, ``max_layer_mm``);
        then S_perc. A passive perceiver also watches a judged layer as it feeds
        (``watch_feed``): the feed stops in the control period where it reads breakthrough,
        as Coulson's robot stops the drill, instead of finishing the layer past it
S_term  spindle off (the run loop retracts)

``open_loop_drill``: from the contact, drill to D_P at ``feed_mm_s`` and stop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
from annotated_types import Ge, Gt, Le

from biomill_core.arrays import FloatArray
from biomill_core.component import ComponentSpec
from biomill_core.context import ControlContext, MillingState
from biomill_core.errors import InputError
from biomill_core.frames import R
from biomill_core.geometry import Directions, Points
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import BoundaryPerceiver, MillingController, Recorder, Rig
from biomill_core.values import MillingPlan, MillingSample, ProbeResponse
from biomill_plugins.probing import ContactSettings, NoContact, approach, probe


@dataclass(frozen=True)
class DrillAxis:
    """Entry point on the surface (burr's lowest point at contact), unit drilling direction,
    the prior's thickness along it, all in {R}."""

    entry: FloatArray
    direction: FloatArray
    prior_mm: float
    per_thickness: float = 1.0
    """Axial length per unit of bone thickness (1 / cos of the axis' tilt)."""

    def centre(self, depth_mm: float, burr_radius_mm: float) -> FloatArray:
        """The burr centre whose lowest point lies ``depth_mm`` past the entry."""
        out: FloatArray = self.entry + (depth_mm - burr_radius_mm) * self.direction
        return out


def tool_axis(rig: Rig) -> FloatArray:
    """The drilling direction in {R}: {Tool} z, out of the tool."""
    d: FloatArray = rig.arm.pose().matrix[:3, 2].copy()
    return d / np.linalg.norm(d)


def find_axis(
    plan: MillingPlan, rig: Rig, max_tilt_deg: float, settings: ContactSettings
) -> DrillAxis:
    """Touch the surface at the rim's centroid along the tool's axis; refuse an axis more
    than ``max_tilt_deg`` off the site's normal (the access does not allow it)."""
    pts = plan.surface_path.points.xyz
    n = plan.surface_path.normals.uvw.mean(axis=0)
    n /= np.linalg.norm(n)
    d = tool_axis(rig)
    tilt = float(np.degrees(np.arccos(np.clip(-d @ n, -1.0, 1.0))))
    if tilt > max_tilt_deg:
        raise InputError(
            f"the burr's axis is {tilt:.1f} deg off the site's normal; the access allows "
            f"{max_tilt_deg} deg (controller.max_tilt_deg)"
        )
    centroid = pts.mean(axis=0)
    r = plan.burr_radius_mm
    # come in along the axis: a straight move from the park position may cross the dome
    rig.arm.follow(Points(R, (centroid - (r + AXIS_CLEAR_MM) * d)[None]), 2.0)
    contact = approach(
        rig, Points(R, centroid[None]), Directions(R, -d[None]), ENTRY_OFFSET_MM, r, settings
    )
    entry = contact.burr_centre.xyz[0] + r * d
    per = 1.0 / max(float(-d @ n), 1e-3)
    return DrillAxis(entry, d, float(np.mean(plan.thickness.depths_mm)) * per, per)


ENTRY_OFFSET_MM = 1.0
"""The contact at the entry is sought from this far short of the planned surface (and twice
as far): the planned centroid lies off the surface by the registration's error and the rim's
sag on the dome, some tenths of a millimetre."""
AXIS_CLEAR_MM = 3.0
"""The approach to the entry starts this far back along the axis (clear of a 1.4 mm dome)."""


def drill_to(
    rig: Rig,
    end: FloatArray,
    feed_mm_s: float,
    max_force_n: float,
    start: FloatArray | None = None,
    watch: Callable[[float], Callable[[], bool]] | None = None,
    origin: FloatArray | None = None,
) -> tuple[float, float, float]:
    """Feed the burr centre (spindle on; guarded) from ``start`` (reached at 1 mm/s; None:
    from where it is) to ``end``; the rig times at which the feed began and ended, and how
    far short of ``end`` it ended (mm). ``watch(t0)``: a stop condition for the feed begun
    at ``t0`` (it ends the feed early). ``origin``: where the arm's command stands when
    ``start`` is None (None: the measured tip). The arm moves its command, and under thrust
    the tip lags it by microns, so a feed timed from the tip comes out short without a stop."""
    rig.spindle.set_running(True)
    if start is not None:
        rig.arm.follow(Points(R, start[None]), 1.0, max_force_n)
        here = start
    elif origin is not None:
        here = origin
    else:
        here = rig.arm.tip().xyz[0]
    t0 = rig.now_s()
    stop = watch(t0) if watch is not None else None
    rig.arm.follow(Points(R, end[None]), feed_mm_s, max_force_n, stop)
    t1 = t0 + float(np.linalg.norm(end - here)) / feed_mm_s
    return t0, min(t1, rig.now_s()), max(t1 - rig.now_s(), 0.0) * feed_mm_s


BACK_OFF_MM = 0.01
"""A layer after a probe starts this far short of the floor the probe touched."""


@dataclass(frozen=True)
class DrillConfig:
    """The drilling machine's parameters (calibrated on cochlea seeds >= 2000, then fixed)."""

    gamma_th: Annotated[float, Gt(0.0), Le(1.0)] = 0.5
    open_feed_mm_s: Annotated[float, Gt(0.0), Le(1.0)] = 0.1
    open_layer_mm: Annotated[float, Gt(0.0), Le(0.5)] = 0.1
    # 3 sd of the site's thickness over cochlea seeds 2000-2039 (0.06 mm), in thickness
    margin_mm: Annotated[float, Ge(0.0), Le(0.5)] = 0.2
    # the fourteenth round's rule on seeds 2006-2025 (docs/method.md): the thrust ~ feed^0.5,
    # and with it the cap's bend and the arm's deflection carried past at the break
    refine_feed_mm_s: Annotated[float, Gt(0.0), Le(1.0)] = 0.0025
    refine_fraction: Annotated[float, Gt(0.0), Le(1.0)] = 0.1
    min_layer_mm: Annotated[float, Gt(0.0), Le(0.1)] = 0.005
    max_layer_mm: Annotated[float, Gt(0.0), Le(0.2)] = 0.01
    max_over_prior_mm: Annotated[float, Ge(0.0), Le(1.0)] = 0.6
    max_refinements: Annotated[int, Ge(1), Le(500)] = 150
    probe_depth_mm: Annotated[float, Gt(0.0), Le(0.1)] = 0.05
    max_tilt_deg: Annotated[float, Ge(0.0), Le(90.0)] = 60.0
    max_drilling_force_n: Annotated[float, Gt(0.0), Le(20.0)] = 5.0
    # a passive perceiver watches each judged layer as it feeds and stops it at breakthrough
    # (Coulson's robot stops the drill there); False: the layer is judged once it has fed
    watch_feed: bool = True
    contact: ContactSettings = field(
        default_factory=lambda: ContactSettings(step_mm=0.002, fine_step_mm=0.0005)
    )


@dataclass
class DrillContext(ControlContext):
    """The run's state, plus the axis found at the first step."""

    axis: DrillAxis | None = None
    floor: FloatArray | None = None  # the burr centre at the last probe's contact


class FeedWatch:
    """A layer's stop condition: the perceiver's judgement of the layer's readings so far,
    with the previous layer's (its end level), at every control period."""

    def __init__(
        self, context: ControlContext, rig: Rig, perceiver: BoundaryPerceiver, gamma_th: float
    ) -> None:
        self.previous = [s for s in context.milling if s.pass_index == context.passes]
        self.index = context.passes + 1
        self.rig, self.perceiver, self.gamma_th = rig, perceiver, gamma_th
        self.samples: list[MillingSample] = []
        self.last = 0.0

    def begin(self, t0: float) -> Callable[[], bool]:
        self.last = t0
        return self.stop

    def _pull(self) -> bool:
        """Take the readings since the last ones; whether there were any."""
        new = self.rig.force_torque.stream(self.last)
        if new:
            self.last = new[-1].time_s
            self.samples.extend(MillingSample(0, self.index, w) for w in new)
        return bool(new)

    def stop(self) -> bool:
        if not self._pull():
            return False
        est = self.perceiver.estimate([], self.previous + self.samples)
        return est.gamma_trans >= self.gamma_th

    def through(self, t1: float) -> list[MillingSample]:
        """The layer's readings up to ``t1``, those the watch has not seen read now."""
        self._pull()
        return [s for s in self.samples if s.wrench.time_s <= t1]


class StateAdaptiveDrill(MillingController):
    """Sec. V's machine along one axis, passive or active by the perceiver."""

    def __init__(self, config: DrillConfig) -> None:
        self.config = config

    def start(self, plan: MillingPlan) -> ControlContext:
        return DrillContext(plan)

    def step(
        self, context: ControlContext, rig: Rig, perceiver: BoundaryPerceiver, recorder: Recorder
    ) -> None:
        c, plan = self.config, context.plan
        if not isinstance(context, DrillContext):
            raise InputError("state_adaptive_drill steps only the context its start made")
        r = plan.burr_radius_mm
        if context.axis is None:
            context.axis = find_axis(plan, rig, c.max_tilt_deg, c.contact)
            recorder.points("r/plan/drill_entry", Points(R, context.axis.entry[None]))
        ax = context.axis
        d = float(context.depth_mm[0])
        context.k += 1
        if context.state is MillingState.OPEN:
            target = max(ax.prior_mm - c.margin_mm * ax.per_thickness, 0.0)
            nxt = min(d + c.open_layer_mm, target)
            drill_to(rig, ax.centre(nxt, r), c.open_feed_mm_s, c.max_drilling_force_n)
            context.depth_mm = np.full_like(context.depth_mm, nxt)
            context.passes += 1
            if nxt >= target - 1e-9:
                context.enter(MillingState.PERC)
        elif context.state is MillingState.REFI:
            delta = float(
                np.clip(c.refine_fraction * (ax.prior_mm - d), c.min_layer_mm, c.max_layer_mm)
            )
            start = None
            if context.floor is not None:
                start = context.floor - BACK_OFF_MM * ax.direction
                context.floor = None
            judged = not perceiver.needs_probes and context.refinement_iterations >= 1
            watch = None
            if c.watch_feed and judged:
                watch = FeedWatch(context, rig, perceiver, c.gamma_th)
            t0, t1, short = drill_to(
                rig,
                ax.centre(d + delta, r),
                c.refine_feed_mm_s,
                c.max_drilling_force_n,
                start,
                watch.begin if watch is not None else None,
                ax.centre(d, r),
            )
            context.passes += 1
            if watch is not None:  # the readings it judged (a reading is read once)
                context.milling.extend(watch.through(t1))
            else:
                feeding = [w for w in rig.force_torque.stream(t0) if w.time_s <= t1]
                context.milling.extend(MillingSample(0, context.passes, w) for w in feeding)
            delta -= short  # where the watch ended the feed early
            context.depth_mm = np.full_like(context.depth_mm, d + delta)
            context.refinement_iterations += 1
            context.enter(MillingState.PERC)
        elif context.state is MillingState.PERC:
            if perceiver.needs_probes:
                rig.spindle.set_running(False)
                resp, context.floor = self._probe(rig, ax, d, r)
                context.probes.append(resp)
                recorder.curve(
                    f"perception/probe/{len(context.probes)}",
                    resp.displacement_mm.tolist(),
                    resp.force_n.tolist(),
                )
            # the first refinement settles the thrust from the open feed to the refining
            # feed: a passive perceiver judges from the second on
            if perceiver.needs_probes or context.refinement_iterations >= 2:
                est = perceiver.estimate(context.probes, context.milling)
                context.boundary = est
                gamma = est.gamma_trans
            else:
                gamma = 0.0
            recorder.scalar("controller/gamma_trans", gamma)
            if gamma >= c.gamma_th:
                rig.spindle.set_running(False)
                context.enter(MillingState.TERM)
            elif d >= ax.prior_mm + c.max_over_prior_mm or (
                context.refinement_iterations >= c.max_refinements
            ):
                rig.spindle.set_running(False)
                context.fault = f"no breakthrough sensed by {d:.3f} mm"
                context.enter(MillingState.TERM)
            else:
                context.enter(MillingState.REFI)
        recorder.text("controller/state", context.state.value)
        recorder.scalar("controller/depth_mm", float(context.depth_mm[0]))

    def _probe(
        self, rig: Rig, ax: DrillAxis, d: float, r: float
    ) -> tuple[ProbeResponse, FloatArray | None]:
        """Press the still burr on the hole's floor; a floor that gives no contact within
        the approach's travel reads as no force over it. Also the burr centre at contact."""
        c = self.config
        n = Directions(R, -ax.direction[None])
        floor = Points(R, (ax.entry + d * ax.direction)[None])
        try:
            contact = approach(rig, floor, n, PROBE_OFFSET_MM, r, c.contact)
        except NoContact:
            travel = np.arange(0.0, c.probe_depth_mm + 1e-12, c.contact.step_mm)
            return ProbeResponse(floor, n, travel, np.zeros_like(travel), 0), None
        resp = probe(rig, contact, n, c.probe_depth_mm, 0, c.contact)
        return resp, contact.burr_centre.xyz[0]


PROBE_OFFSET_MM = 0.15
"""The probe's approach starts this far short of the commanded floor (the cut lags the command by
the thrust over the arm's compliance) and looks twice as far."""


@dataclass(frozen=True)
class OpenLoopDrillConfig:
    feed_mm_s: Annotated[float, Gt(0.0), Le(1.0)] = 0.1
    max_tilt_deg: Annotated[float, Ge(0.0), Le(90.0)] = 60.0
    max_drilling_force_n: Annotated[float, Gt(0.0), Le(20.0)] = 5.0
    contact: ContactSettings = field(
        default_factory=lambda: ContactSettings(step_mm=0.002, fine_step_mm=0.0005)
    )


class OpenLoopDrill(MillingController):
    """Touch the entry, drill to the prior's thickness D_P in one feed, stop."""

    def __init__(self, config: OpenLoopDrillConfig) -> None:
        self.config = config

    def start(self, plan: MillingPlan) -> ControlContext:
        return ControlContext(plan)

    def step(
        self, context: ControlContext, rig: Rig, perceiver: BoundaryPerceiver, recorder: Recorder
    ) -> None:
        c = self.config
        ax = find_axis(context.plan, rig, c.max_tilt_deg, c.contact)
        r = context.plan.burr_radius_mm
        drill_to(rig, ax.centre(ax.prior_mm, r), c.feed_mm_s, c.max_drilling_force_n)
        recorder.points("r/plan/drill_entry", Points(R, ax.entry[None]))
        context.depth_mm = np.full_like(context.depth_mm, ax.prior_mm)
        context.k += 1
        context.passes += 1
        rig.spindle.set_running(False)
        context.enter(MillingState.TERM)
        recorder.text("controller/state", context.state.value)


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            MillingController,
            "state_adaptive_drill",
            StateAdaptiveDrill,
            DrillConfig,
            "Sec. V's state machine along a drilling axis: layers as the cap thins (cochleostomy).",
        ),
        ComponentSpec(
            MillingController,
            "open_loop_drill",
            OpenLoopDrill,
            OpenLoopDrillConfig,
            "Baseline drill: touch the entry, drill to the prior's thickness D_P, stop.",
        ),
    ]
