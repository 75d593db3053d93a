"""The state-adaptive FSM: every guard, every transition, the refinement update, faults."""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

from biomill_core.component import NoConfig
from biomill_core.context import ControlContext, MillingState
from biomill_core.errors import HardwareFault, InputError
from biomill_core.frames import R
from biomill_core.geometry import Directions, Points
from biomill_core.interfaces import BoundaryPerceiver
from biomill_core.values import (
    BoundaryEstimate,
    DepthProfile,
    MillingPath,
    MillingPlan,
    MillingSample,
    ProbeResponse,
    TipTrace,
    Wrench,
)
from biomill_plugins.controllers.open_loop import OpenLoopControl, OpenLoopControlConfig
from biomill_plugins.controllers.state_adaptive import (
    StateAdaptive,
    StateAdaptiveConfig,
    WindowQuadric,
    g1,
    g2,
    g3,
    g4,
    probe_indices,
    probe_point,
    refinement_target,
    segment_of,
    surface_offsets,
)
from biomill_plugins.perception.stiffness import RelativeConfig, RelativeStiffness
from biomill_plugins.recorders import NullRecorder

from doubles import FakeRig

N = 64
R_D = 0.5


def test_guards_match_their_equations() -> None:
    d_p = np.array([0.3, 0.32, 0.35])
    assert g1(d_p, np.array([0.1, 0.25, 0.1]), 0.08)  # 0.32 - 0.25 = 0.07 <= 0.08
    assert not g1(d_p, np.array([0.1, 0.2, 0.1]), 0.08)
    assert g2(0.6, 0.2, gamma_th=0.5, u_term=0.3) and not g3(0.6, 0.2, 0.5, 0.3)
    assert not g2(0.4, 0.2, 0.5, 0.3) and g3(0.4, 0.2, 0.5, 0.3)  # boundary not through
    assert not g2(0.6, 0.3, 0.5, 0.3) and g3(0.6, 0.3, 0.5, 0.3)  # too uncertain to stop
    start = np.array([0.2, 0.2, 0.2])
    assert g4(np.array([0.2, 0.22, 0.2]), start, 0.02)
    assert not g4(np.array([0.21, 0.21, 0.21]), start, 0.02)


def test_refinement_update_smooths_and_clamps_penetrated_regions() -> None:
    start = np.full(12, 0.30)
    start[4:8] = 0.33  # already milled deeper there
    gamma = np.zeros(12)
    gamma[4:8] = 0.9  # penetrated
    t = refinement_target(start, gamma, gamma_th=0.5, step_mm=0.02, window=3, closed=True)
    np.testing.assert_allclose(t[4:8], 0.33)  # clamped to their executed depth
    np.testing.assert_allclose(t[10], 0.32)  # far from the penetrated run: the full step
    # Next to the penetrated run the smoothed step is the Hanning-weighted mean.
    w = np.hanning(5)[1:-1]
    want = (w[0] * 0.33 + w[1] * 0.32 + w[2] * 0.32) / w.sum()
    assert t[3] == pytest.approx(want)
    assert np.all(t >= start)


def test_segments_wrap_on_closed_paths() -> None:
    seg = segment_of(8, [0, 3], closed=True)
    assert seg.tolist() == [0, 0, 1, 1, 1, 1, 0, 0]  # points 6, 7 are nearer probe 0 round the end


class ShellRig(FakeRig):
    """A flat shell of thickness t (per path point) on z < 0 under a circular contour.

    Milling deeper than t there cuts through; probing the inset point next to it then
    softens from k_b to k_t past ``knee`` of displacement. A test double, not the simulator.
    """

    def __init__(
        self,
        path: np.ndarray,
        thickness: np.ndarray,
        k_b: float = 30.0,
        k_t: float = 6.0,
        nan_at: int | None = None,
    ) -> None:
        super().__init__()
        self.path, self.t_true, self.k_b, self.k_t = path, thickness, k_b, k_t
        self.milled = np.zeros(len(path))
        self.knee = 0.01
        self._arm._tip = np.array([0.0, 0.0, 5.0])
        arm_follow = self._arm.follow

        def follow(p: Points[R], speed: float, max_force_n: float = np.inf) -> None:
            d = float(np.linalg.norm(p.xyz[-1] - self._arm._tip))
            arm_follow(p, speed)
            self.t += max(d / speed, 0.002)
            if self.spindle.running:
                i = np.argmin(
                    np.linalg.norm(p.xyz[:, None, :2] - self.path[None, :, :2], axis=2), axis=1
                )
                np.maximum.at(self.milled, i, -(p.xyz[:, 2] - R_D))
                f = float(np.linalg.norm(self._ft.read().force_n))
                if f > max_force_n:  # the rig's guarded move
                    raise HardwareFault(f"guarded move: force {f:.2f} N over the limit")

        self._arm.follow = follow  # type: ignore[method-assign]
        self._ft.read = self._read  # type: ignore[method-assign]

    def through(self) -> np.ndarray:
        return self.milled >= self.t_true

    def _read(self) -> Wrench:
        tip = self._arm._tip
        pressed = max(0.0, R_D - tip[2])
        f = 0.0
        if pressed > 0 and np.linalg.norm(tip[:2]) < 2.6:  # the shell, out past the groove
            i = int(np.argmin(np.linalg.norm(self.path[:, :2] - tip[:2], axis=1)))
            soft = self.through()[i]
            f = self.k_b * min(pressed, self.knee) + (self.k_t if soft else self.k_b) * max(
                0.0, pressed - self.knee
            )
        rot = np.diag([1.0, -1.0, -1.0])
        return Wrench(rot.T @ np.array([0.0, 0.0, f]), np.zeros(3), self.t)


def _plan(thickness_prior: float = 0.30, surface_error_mm: float = 0.0) -> MillingPlan:
    a = np.linspace(0, 2 * np.pi, N, endpoint=False)
    # The planned surface may lie off the true one (z = 0) by a wave along the contour.
    p = np.c_[2.0 * np.cos(a), 2.0 * np.sin(a), surface_error_mm * np.cos(3 * a)]
    n = np.tile([0.0, 0.0, 1.0], (N, 1))
    path = MillingPath(Points(R, p), Directions(R, n), closed=True)
    d_p = np.full(N, thickness_prior)
    layers = np.array([-0.2 + j / 4 * (d_p - 0.1 - 0.2 + 0.2) for j in range(5)])
    tau = np.concatenate([p + (R_D - layers[j])[:, None] * n for j in range(5)])
    return MillingPlan(
        path,
        path,
        DepthProfile(d_p),
        Points(R, tau),
        np.tile(np.arange(N), 5),
        burr_radius_mm=R_D,
        safety_mm=0.2,
        tau_layer=np.repeat(np.arange(5), N),
        layer_depths_mm=layers,
        initial_margin_mm=0.1,
        geometric_error_mm=0.02,
    )


def _run(
    rig: ShellRig, cfg: StateAdaptiveConfig, max_steps: int = 200, plan: MillingPlan | None = None
) -> list[MillingState]:
    # The double's knee is at 0.01 mm: probe past it, in steps that resolve it.
    cfg = dataclasses.replace(cfg, probe_depth_mm=0.03, probe_step_mm=0.002)
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(plan if plan is not None else _plan())
    perceiver = RelativeStiffness(RelativeConfig())
    while not ctx.state.terminal and ctx.k < max_steps:
        ctl.step(ctx, rig, perceiver, NullRecorder(NoConfig()))
    return ctx.states


def test_full_cycle_open_perceive_refine_terminate() -> None:
    thick = np.full(N, 0.34)  # thicker than the prior's 0.30: refinement is needed
    rig = ShellRig(_plan().surface_path.points.xyz, thick)
    states = _run(rig, StateAdaptiveConfig(n_probes=8, refine_step_mm=0.02))
    assert states[0] is MillingState.OPEN and states[-1] is MillingState.TERM
    assert MillingState.REFI in states
    # Every transition is one the FSM allows.
    allowed = {
        (MillingState.OPEN, MillingState.PERC),
        (MillingState.PERC, MillingState.REFI),
        (MillingState.REFI, MillingState.PERC),
        (MillingState.PERC, MillingState.TERM),
    }
    assert set(itertools.pairwise(states)) <= allowed
    # It stopped because the groove is through, and not far past the true thickness.
    assert rig.through().mean() >= 0.9
    assert rig.milled.max() <= 0.34 + 0.02 + 0.02 + 1e-9
    assert not rig.spindle.running or states[-1] is MillingState.TERM


def test_later_cycles_reprobe_from_the_previous_contact(monkeypatch: pytest.MonkeyPatch) -> None:
    import biomill_plugins.controllers.state_adaptive as sa

    calls: list[tuple[float, float]] = []  # (offset, nominal z) of every approach
    real = sa.approach

    def spy(rig: Any, nominal: Points[R], normal: Any, offset: float, *rest: Any) -> Any:
        calls.append((offset, float(nominal.xyz[0, 2])))
        return real(rig, nominal, normal, offset, *rest)

    monkeypatch.setattr(sa, "approach", spy)
    rig = ShellRig(_plan().surface_path.points.xyz, np.full(N, 0.34))
    cfg = StateAdaptiveConfig(n_probes=8, refine_step_mm=0.02)
    states = _run(rig, cfg)
    assert states.count(MillingState.PERC) >= 2
    # the path survey before S_open comes first: every survey_spacing_mm of the 2 mm circle
    survey = round(2 * np.pi * 2.0 / cfg.survey_spacing_mm)
    assert [o for o, _ in calls[:survey]] == [cfg.survey_offset_mm] * survey
    first, later = calls[survey : survey + 8], calls[survey + 8 :]
    assert later and all(o == cfg.approach_offset_mm for o, _ in first)
    # Later approaches start just above the contact found before (the surface z = 0).
    assert all(o == cfg.reprobe_offset_mm for o, _ in later)
    assert all(abs(z) < 0.01 for _, z in later)


def test_surface_offsets_recover_the_planned_surface_error() -> None:
    # True surface: a smooth cap z = -(x^2 + y^2) / 40 + 0.01 x. The plan's path (r = 3) sits
    # off it by a wave e(theta); contacts lie on the true surface at r = 2.2.
    a = np.linspace(0, 2 * np.pi, 160, endpoint=False)

    def true_z(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out: np.ndarray = -(x * x + y * y) / 40 + 0.01 * x
        return out

    x, y = 3 * np.cos(a), 3 * np.sin(a)
    e = 0.03 * np.cos(3 * a) + 0.01 * np.sin(7 * a)
    pts = np.c_[x, y, true_z(x, y) + e]
    nrm = np.c_[x / 20 - 0.01, y / 20, np.ones_like(x)]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    idx = list(range(0, 160, 10))
    cx, cy = 2.2 * np.cos(a[idx]), 2.2 * np.sin(a[idx])
    contacts = np.c_[cx, cy, true_z(cx, cy)]
    off = surface_offsets(pts, nrm, idx, contacts, closed=True, window=9)
    # The measured-minus-planned surface is -e; a wave the quadric cannot hold is recovered.
    assert np.max(np.abs(off + e)) < 0.004
    assert np.max(np.abs(off + e)) < 0.2 * np.max(np.abs(e))


def test_refinement_mills_relative_to_the_measured_surface() -> None:
    spread = {}
    for on in (False, True):
        plan = _plan(surface_error_mm=0.03)
        rig = ShellRig(plan.surface_path.points.xyz, np.full(N, 0.34))
        cfg = StateAdaptiveConfig(n_probes=8, refine_step_mm=0.02, surface_correction=on)
        states = _run(rig, cfg, plan=plan)
        assert MillingState.REFI in states
        spread[on] = float(np.ptp(rig.milled))
    # Open loop leaves the groove up to 0.06 mm uneven below the true surface; refinement
    # referred to the planned surface keeps much of that, referred to the contacts levels it.
    assert spread[False] > 0.02
    assert spread[True] < 0.2 * spread[False]


def test_high_uncertainty_keeps_refining_even_when_through() -> None:
    # thinner than the prior but for one thick sector: the first perception sees 7 of 8
    # locations through, Gamma_trans >= Gamma_th
    thick = np.full(N, 0.25)
    thick[:4] = thick[-4:] = 0.45
    rig = ShellRig(_plan().surface_path.points.xyz, thick)
    strict = StateAdaptiveConfig(n_probes=8, u_term=0.0, max_refinements=2)  # U_k < 0: never
    states = _run(rig, strict)
    assert MillingState.REFI in states  # g3 by U_k
    assert states[-1] is MillingState.ABORTED  # and the refinement cap ends it safely


def test_all_penetrated_with_high_uncertainty_stops_for_the_operator() -> None:
    # once every location is through but U_k >= U_term, refinement would mill nothing: the
    # run stops then instead of cycling to the refinement cap
    rig = ShellRig(_plan().surface_path.points.xyz, np.full(N, 0.25))
    ctl = StateAdaptive(
        dataclasses.replace(
            StateAdaptiveConfig(u_term=0.0), probe_depth_mm=0.03, probe_step_mm=0.002
        )
    )
    ctx = ctl.start(_plan())
    while not ctx.state.terminal:
        ctl.step(ctx, rig, RelativeStiffness(RelativeConfig()), NullRecorder(NoConfig()))
    assert ctx.states[-2:] == [MillingState.PERC, MillingState.ABORTED]
    assert ctx.refinement_iterations < ctl.config.max_refinements
    assert rig.through().all()
    assert ctx.fault is not None and "every location is penetrated" in ctx.fault


def _run_ctx(rig: ShellRig, cfg: StateAdaptiveConfig, plan: MillingPlan) -> ControlContext:
    cfg = dataclasses.replace(cfg, probe_depth_mm=0.03, probe_step_mm=0.002)
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(plan)
    while not ctx.state.terminal and ctx.k < 200:
        ctl.step(ctx, rig, RelativeStiffness(RelativeConfig()), NullRecorder(NoConfig()))
    return ctx


@pytest.mark.parametrize("plan_error_mm", [0.0, 0.05])
def test_depth_never_exceeds_prior_plus_margin_below_either_surface(plan_error_mm: float) -> None:
    # The bone is far thicker than the prior: probing never shows support loss. The plan
    # lies up to plan_error_mm above the true surface (z = 0), which the survey touches.
    plan = _plan(surface_error_mm=plan_error_mm)
    rig = ShellRig(plan.surface_path.points.xyz, np.full(N, 1.0))
    ctx = _run_ctx(rig, StateAdaptiveConfig(max_over_prior_mm=0.1, refine_step_mm=0.02), plan)
    assert ctx.state is MillingState.ABORTED
    assert ctx.fault is not None and "would exceed D_P + 0.1 mm" in ctx.fault
    # below the touched surface (the depth reference) and below the planned one alike
    error = plan_error_mm * np.cos(3 * np.linspace(0, 2 * np.pi, N, endpoint=False))
    tol = 0.005  # the survey's contact resolution
    deepest = np.maximum(rig.milled, rig.milled + error)
    assert deepest.max() <= 0.30 + 0.1 + tol
    assert deepest.max() >= 0.30 + 0.1 - 0.02 - tol  # it got to the limit, one step short


def test_the_depth_cap_follows_the_priors_largest_thickness() -> None:
    # A population prior's largest thickness, 0.05 mm above D_P, moves the cap as far: the
    # bone is thicker than both, so the run mills to that cap and stops (unit: one
    # simulated run on the shell double; the D_P cap of 0.40 is the test above).
    top = np.full(N, 0.35)
    plan = dataclasses.replace(_plan(), thickness_max=DepthProfile(top))
    assert np.array_equal(plan.thickness_bound.depths_mm, top)
    rig = ShellRig(plan.surface_path.points.xyz, np.full(N, 1.0))
    ctx = _run_ctx(rig, StateAdaptiveConfig(max_over_prior_mm=0.1, refine_step_mm=0.02), plan)
    assert ctx.state is MillingState.ABORTED
    assert ctx.fault is not None and "the prior's largest thickness + 0.1 mm" in ctx.fault
    tol = 0.005
    assert 0.45 - 0.02 - tol <= rig.milled.max() <= 0.45 + tol
    with pytest.raises(InputError, match="thickness_max"):
        dataclasses.replace(plan, thickness_max=DepthProfile(top[:-1]))


def test_nan_in_the_force_stream_is_a_fault() -> None:
    rig = ShellRig(_plan().surface_path.points.xyz, np.full(N, 0.34))

    def nan_read() -> Wrench:
        return Wrench(np.array([0.0, np.nan, 0.0]), np.zeros(3), 0.0)

    rig._ft.read = nan_read  # type: ignore[method-assign]
    with pytest.raises(Exception, match="non-finite"):
        _run(rig, StateAdaptiveConfig())


def test_milling_force_over_the_limit_is_a_fault() -> None:
    rig = ShellRig(_plan().surface_path.points.xyz, np.full(N, 0.34))

    def hard_read() -> Wrench:
        return Wrench(np.array([0.0, 0.0, -12.0]), np.zeros(3), 0.0)

    rig._ft.read = hard_read  # type: ignore[method-assign]
    with pytest.raises(HardwareFault, match="over the limit"):  # the guarded milling move
        _run(rig, StateAdaptiveConfig(survey_spacing_mm=0.0))


def test_open_loop_baseline_mills_to_the_prior_and_stops() -> None:
    rig = ShellRig(_plan().surface_path.points.xyz, np.full(N, 0.34))
    ctl = OpenLoopControl(OpenLoopControlConfig(layers=4))
    ctx = ctl.start(_plan())
    while not ctx.state.terminal:
        ctl.step(ctx, rig, RelativeStiffness(RelativeConfig()), NullRecorder(NoConfig()))
    assert ctx.states == [MillingState.OPEN, MillingState.TERM]
    np.testing.assert_allclose(rig.milled, 0.30, atol=1e-9)
    assert not rig.through().any()  # 0.30 of a 0.34 shell: incomplete, as the paper found


def test_survey_contacts_cancel_the_planned_paths_noise_between_them() -> None:
    # The real surface is the plane z = wave (over the contacts' 0.4 mm spacing); the plan's
    # path carries a 35 um step between two points, between contacts, as egg 3002's did.
    a = np.linspace(0, 2 * np.pi, 160, endpoint=False)
    wave = 0.02 * np.cos(3 * a)
    step = np.where((np.arange(160) >= 147) & (np.arange(160) < 150), 0.035, 0.0)
    planned = np.c_[3.0 * np.cos(a), 3.0 * np.sin(a), step]
    normals = np.tile([0.0, 0.0, 1.0], (160, 1))
    idx = probe_indices(160, 47)
    assert not set(range(147, 150)) & set(idx)  # the step lies between contacts
    contacts = np.c_[planned[idx, :2], wave[idx]]
    off = surface_offsets(planned, normals, idx, contacts, True, 3)
    np.testing.assert_allclose(planned[:, 2] + off, wave, atol=0.002)


def test_window_quadric_places_points_and_normals_on_a_cap() -> None:
    a = np.linspace(0, 2 * np.pi, 160, endpoint=False)
    x, y = 3.0 * np.cos(a), 3.0 * np.sin(a)
    z = -(x**2 + y**2) / 40 + 0.05 * x + 2.0
    grad = np.c_[-x / 20 + 0.05, -y / 20]
    normals = np.c_[-grad, np.ones(160)]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    quad = WindowQuadric.fit(np.c_[x, y, z], normals, 1.0)
    inside = np.array([[0.8, -0.5, 5.0], [-1.2, 0.4, -3.0]])
    on = quad.project(inside)
    want_z = -(on[:, 0] ** 2 + on[:, 1] ** 2) / 40 + 0.05 * on[:, 0] + 2.0
    # the fit is a graph over the tilted window frame, the cap one over {R}: close, not equal
    np.testing.assert_allclose(on[:, 2], want_z, atol=1e-3)
    n = quad.normal(on)
    g = np.c_[-on[:, 0] / 20 + 0.05, -on[:, 1] / 20]
    want_n = np.c_[-g, np.ones(2)] / np.linalg.norm(np.c_[-g, np.ones(2)], axis=1, keepdims=True)
    np.testing.assert_allclose(n, want_n, atol=2e-3)


def test_a_probe_keeps_its_inset_from_the_grooves_floor_on_a_steep_cap() -> None:
    # A mouse-like vault (R = 6.5 mm) under a 1.5 mm circle: at the rim the normals lean
    # ~13 deg off the window's axis, so the floor 0.35 mm down lies ~0.08 mm inward of the
    # surface point, and the probe must keep its inset from the floor, not from the surface.
    a = np.linspace(0, 2 * np.pi, 160, endpoint=False)
    x, y = 1.5 * np.cos(a), 1.5 * np.sin(a)
    z = np.sqrt(6.5**2 - x**2 - y**2)
    normals = np.c_[x, y, z] / 6.5
    quad = WindowQuadric.fit(np.c_[x, y, z], normals, 1.0)
    p, n, centroid = np.array([x[0], y[0], z[0]]), normals[0], np.c_[x, y, z].mean(axis=0)
    floor = p - 0.35 * n
    at = probe_point(quad, p, n, 0.35, centroid, 0.8)[0]
    assert np.hypot(*(floor - at)[:2]) == pytest.approx(0.8, abs=0.01)
    assert np.hypot(*(p - at)[:2]) == pytest.approx(0.8 + 0.35 * 1.5 / 6.5, abs=0.01)
    assert abs(np.linalg.norm(at) - 6.5) < 0.005  # on the vault


def _record_follows(rig: ShellRig) -> list[np.ndarray]:
    """Every path the rig's arm is then commanded through, in order."""
    seen: list[np.ndarray] = []
    follow = rig._arm.follow

    def spy(p: Points[R], speed: float, max_force_n: float = np.inf) -> None:
        seen.append(p.xyz.copy())
        follow(p, speed, max_force_n)

    rig._arm.follow = spy  # type: ignore[method-assign]
    return seen


def _first_segment_through(
    ctl: StateAdaptive, plan: MillingPlan
) -> tuple[ControlContext, np.ndarray]:
    """A context 0.2 mm deep with a 0.02 mm lag everywhere, whose first of 4 segments is
    judged penetrated; also returns that segment's points."""
    ctx = ctl.start(plan)
    probes = probe_indices(N, 4)
    ctx.gamma_by_index = {i: (0.9 if k == 0 else 0.0) for k, i in enumerate(probes)}
    ctx.depth_mm = np.full(N, 0.2)
    ctx.lag_mm = np.full(N, 0.02)
    return ctx, segment_of(N, probes, closed=True) == 0


def test_without_the_hold_penetrated_points_get_no_deflection_compensation() -> None:
    # Segment 0 is penetrated: with hold_penetrated_lag off it is milled again at its
    # executed depth with no lag added; the others at target + lag.
    plan = _plan()
    rig = ShellRig(plan.surface_path.points.xyz, np.full(N, 0.34))
    cfg = StateAdaptiveConfig(n_probes=4, spark_out_passes=0, hold_penetrated_lag=False)
    ctl = StateAdaptive(cfg)
    ctx, pen = _first_segment_through(ctl, plan)
    ctl._begin_refinement(ctx)
    assert ctx.refinement_target_mm is not None
    target = ctx.refinement_target_mm.copy()
    seen = _record_follows(rig)
    ctl._refine(ctx, rig)
    loop = seen[0][1:-2]  # the moves in and out and the closing point left off
    commanded = R_D - loop[:, 2]  # flat plan on z = 0 with normals +z
    np.testing.assert_allclose(commanded[pen], 0.2, atol=1e-9)
    np.testing.assert_allclose(commanded[~pen], target[~pen] + 0.02, atol=1e-9)
    assert np.all(target[~pen] > 0.2)


class YieldingRig(ShellRig):
    """A ShellRig whose encoders report the burr ``yield_mm`` (per path point, along +z)
    above its command while the spindle runs, one sample per 10 ms at the commanded speed."""

    def __init__(self, path: np.ndarray, thickness: np.ndarray, yield_mm: np.ndarray) -> None:
        super().__init__(path, thickness)
        self.yield_mm = yield_mm
        self.times: list[float] = []
        self.points: list[np.ndarray] = []
        self.commands: list[np.ndarray] = []
        mill = self._arm.follow

        def follow(p: Points[R], speed: float, max_force_n: float = np.inf) -> None:
            start, t0 = self._arm._tip.copy(), self.t
            self.commands.append(p.xyz.copy())
            mill(p, speed, max_force_n)
            poly = np.vstack([start[None], p.xyz])
            s_vert = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))]
            t = t0 + 0.01 * np.arange(1, int(np.ceil(s_vert[-1] / speed / 0.01)) + 1)
            s = np.minimum(speed * (t - t0), s_vert[-1])
            cmd = np.column_stack([np.interp(s, s_vert, poly[:, j]) for j in range(3)])
            if self.spindle.running:
                near = np.argmin(np.linalg.norm(cmd[:, None, :2] - path[None, :, :2], axis=2), 1)
                cmd[:, 2] += self.yield_mm[near]
            self.times += t.tolist()
            self.points += list(cmd)
            self.t = max(self.t, float(t[-1]))

        self._arm.follow = follow  # type: ignore[method-assign]
        self._arm.stream = self._stream  # type: ignore[method-assign]

    def _stream(self, since_s: float) -> TipTrace:
        keep = np.array(self.times) > since_s
        xyz = np.array(self.points).reshape(-1, 3)[keep]
        return TipTrace(np.array(self.times)[keep], Points(R, xyz))


class SeamRig(YieldingRig):
    """A YieldingRig whose milling passes read 2 N of thrust and the full yield only while
    the burr cuts along the path, from one point to the next: nothing on the moves in and
    out, and nothing on a closed pass's return to its first point, where the burr meets the
    groove it cut as it began (as the world's burr does)."""

    def __init__(self, path: np.ndarray, thickness: np.ndarray, yield_mm: np.ndarray) -> None:
        super().__init__(path, thickness, yield_mm)
        self.wrenches: list[Wrench] = []
        measured = self._arm.follow

        def follow(p: Points[R], speed: float, max_force_n: float = np.inf) -> None:
            start, t0, n0 = self._arm._tip.copy(), self.t, len(self.times)
            measured(p, speed, max_force_n)
            poly = np.vstack([start[None], p.xyz])
            s_vert = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))]
            t = np.array(self.times[n0:])
            seg = np.clip(np.searchsorted(s_vert, speed * (t - t0)) - 1, 0, len(poly) - 2)
            # a refinement pass: start, above, the path's N points, the first again, out
            cutting = (seg >= 2) & (seg <= len(poly) - 4) & self.spindle.running
            for k, (tk, on) in enumerate(zip(t, cutting, strict=True)):
                if not on:
                    self.points[n0 + k] = self.points[n0 + k] - [0.0, 0.0, self.yield_mm[0]]
                self.wrenches.append(Wrench(np.array([0.0, 0.0, -2.0 * on]), np.zeros(3), tk))

        self._arm.follow = follow  # type: ignore[method-assign]
        self._ft.stream = lambda since_s: [w for w in self.wrenches if w.time_s > since_s]  # type: ignore[method-assign]


def test_a_closed_pass_reads_its_first_point_only_where_it_cuts_it() -> None:
    # Unit: the path point of one closed refinement pass. The plunge in, the return over the
    # pass's own start and the move out are no point's thrust or yield; before this, point 0
    # averaged them in (a quarter of its neighbours' thrust in the world: a false through).
    plan = _plan()
    yield_mm = np.full(N, 0.006)
    rig = SeamRig(plan.surface_path.points.xyz, np.full(N, 0.34), yield_mm)
    ctl = StateAdaptive(StateAdaptiveConfig(n_probes=4))
    ctx = ctl.start(plan)
    pts, idx = ctl._loop(ctx, np.full(N, 0.1))
    assert idx[0] == idx[-1] == idx[-2] == -1  # in, out and the return to the start
    rig.spindle.set_running(True)
    done = ctl._mill(ctx, rig, pts, idx)
    np.testing.assert_allclose(done.thrust_n, 2.0)
    np.testing.assert_allclose(done.yield_mm, yield_mm, atol=1e-12)


def test_a_held_lag_stays_at_penetrated_points_and_updates_elsewhere() -> None:
    # hold_penetrated_lag: segment 0 (through) is re-milled at its executed command, depth
    # plus the lag it had, and that lag does not take up the walls' yield of this pass.
    plan = _plan()
    rig = YieldingRig(plan.surface_path.points.xyz, np.full(N, 0.34), np.full(N, 0.006))
    cfg = StateAdaptiveConfig(n_probes=4, spark_out_passes=0, lag_smoothing_points=1)
    ctl = StateAdaptive(cfg)
    ctx, pen = _first_segment_through(ctl, plan)
    ctl._begin_refinement(ctx)
    assert ctx.refinement_target_mm is not None
    target = ctx.refinement_target_mm.copy()
    ctl._refine(ctx, rig)
    commanded = R_D - rig.commands[-1][1:-2, 2]
    np.testing.assert_allclose(commanded[pen], 0.22, atol=1e-9)
    np.testing.assert_allclose(commanded[~pen], target[~pen] + 0.02, atol=1e-9)
    assert ctx.lag_mm is not None
    np.testing.assert_allclose(ctx.lag_mm[pen], 0.02)
    np.testing.assert_allclose(ctx.lag_mm[~pen], 0.006, atol=1e-9)


def test_each_layer_is_commanded_deeper_by_the_last_ones_measured_yield() -> None:
    plan = _plan()
    yield_mm = np.where(np.arange(N) < N // 2, 0.004, 0.012)
    rig = YieldingRig(plan.surface_path.points.xyz, np.full(N, 0.34), yield_mm)
    cfg = StateAdaptiveConfig(
        n_probes=4, surface_correction=False, lag_gain=2.0, lag_smoothing_points=1
    )
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(plan)
    ctl._open(ctx, rig, NullRecorder(NoConfig()))
    assert ctx.lag_mm is not None
    # away from the step (a sample there may fall on either side) the lag is gain x yield
    inner = np.abs(np.arange(N) - N // 2) > 1
    inner[[0, N - 1]] = False
    np.testing.assert_allclose(ctx.lag_mm[inner], 2.0 * yield_mm[inner], atol=1e-9)
    lag = ctx.lag_mm.copy()
    ctl._open(ctx, rig, NullRecorder(NoConfig()))
    assert plan.tau_layer is not None
    layer1 = plan.tau_open.xyz[plan.tau_layer == 1]
    np.testing.assert_allclose(rig.commands[-1][:, 2], layer1[:, 2] - lag, atol=1e-12)
    # a clipped lag: never more than max_lag_mm, whatever the encoders say
    rig.yield_mm = np.full(N, 1.0)
    ctl._open(ctx, rig, NullRecorder(NoConfig()))
    np.testing.assert_allclose(ctx.lag_mm, cfg.max_lag_mm)


def test_termination_clears_the_whole_path_once_within_the_depth_limit() -> None:
    plan = _plan()  # D_P 0.30 everywhere
    rig = ShellRig(plan.surface_path.points.xyz, np.full(N, 0.34))
    cfg = StateAdaptiveConfig(  # the whole-path clearing (no thrust clamp)
        n_probes=4,
        clearing_pass_mm=0.01,
        clearing_passes=2,
        max_over_prior_mm=0.15,
        through_thrust_ratio=0.0,
    )
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(plan)
    # half the path near the limit D_P + 0.15 = 0.45: clearing stops there
    ctx.depth_mm = np.where(np.arange(N) < N // 2, 0.2, 0.445)
    seen = _record_follows(rig)
    ctl._clear(ctx, rig)
    want = np.where(np.arange(N) < N // 2, 0.21, 0.45)
    # two passes, both at the clearing depth: this rig's encoders show no yield to add
    assert len(seen) == 2
    for p in seen:
        np.testing.assert_allclose(R_D - p[1:-2, 2], want, atol=1e-12)
    np.testing.assert_allclose(ctx.depth_mm, want)
    assert not rig.spindle.running
    ctl2 = StateAdaptive(dataclasses.replace(cfg, clearing_pass_mm=0.0))
    seen.clear()
    ctl2._clear(ctx, rig)
    assert seen == []  # switched off: the paper's S_term, no pass


def test_each_clearing_pass_goes_deeper_only_where_the_last_one_met_shell() -> None:
    plan = _plan()
    yield_mm = np.where(np.arange(N) < N // 2, 0.0, 0.006)  # shell left on one half only
    rig = YieldingRig(plan.surface_path.points.xyz, np.full(N, 0.34), yield_mm)
    cfg = StateAdaptiveConfig(
        n_probes=4,
        lag_gain=2.0,
        lag_smoothing_points=1,
        clearing_pass_mm=0.01,
        clearing_passes=2,
        through_thrust_ratio=0.0,
    )
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(plan)
    ctx.depth_mm = np.full(N, 0.2)
    ctl._clear(ctx, rig)
    first, second = (R_D - p[1:-2, 2] for p in rig.commands[-2:])
    np.testing.assert_allclose(first, 0.21, atol=1e-12)
    inner = np.abs(np.arange(N) - N // 2) > 1
    inner[[0, N - 1]] = False
    np.testing.assert_allclose(second[inner], 0.21 + 2.0 * yield_mm[inner], atol=1e-9)


def test_the_clearing_pass_treats_penetrated_points_as_refinement_does() -> None:
    # Segment 0 is through: cleared at depth + clearing_pass_mm plus its held lag (default),
    # or with none when the hold is off; intact segments at that plus their lag.
    for hold, at_pen in ((True, 0.23), (False, 0.21)):
        plan = _plan()
        rig = ShellRig(plan.surface_path.points.xyz, np.full(N, 0.34))
        cfg = StateAdaptiveConfig(n_probes=4, clearing_pass_mm=0.01, hold_penetrated_lag=hold)
        ctl = StateAdaptive(cfg)
        ctx, pen = _first_segment_through(ctl, plan)
        seen = _record_follows(rig)
        ctl._clear(ctx, rig)
        commanded = R_D - seen[0][1:-2, 2]
        np.testing.assert_allclose(commanded[pen], at_pen, atol=1e-9)
        np.testing.assert_allclose(commanded[~pen], 0.23, atol=1e-9)
        np.testing.assert_allclose(ctx.depth_mm, 0.21)


def test_a_thrust_drop_marks_a_point_through_and_refinement_clamps_it() -> None:
    # Unit: the path point. Point 5 loses 20 % of its thrust in one pass; point 9 loses 5 %
    # a pass (each within the ratio, together past it); point 20's pass was too short to
    # compare; the rest hold their thrust within 1 %.
    cfg = StateAdaptiveConfig(n_probes=4, through_thrust_ratio=0.9, refine_step_mm=0.01)
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(_plan())
    step = np.full(N, 0.01)
    rng = np.random.default_rng(0)
    thrust = 2.0 * (1 + 0.005 * rng.standard_normal((4, N)))
    thrust[1:, 5] = 1.6
    thrust[:, 9] = 2.0 * 0.95 ** np.arange(4)
    thrust[1:, 20] = 0.5
    for k in range(4):
        ctl._thrust_drop(ctx, thrust[k], np.where(np.arange(N) == 20, 0.001, step))
        assert ctx.through_points is not None
        if k == 1:
            assert list(np.flatnonzero(ctx.through_points)) == [5]
    assert ctx.through_points is not None
    assert list(np.flatnonzero(ctx.through_points)) == [5, 9]
    ctx.gamma_by_index = {i: 0.0 for i in probe_indices(N, 4)}
    ctx.depth_mm = np.full(N, 0.2)
    ctl._begin_refinement(ctx)
    assert ctx.refinement_target_mm is not None
    assert ctx.refinement_target_mm[5] == ctx.refinement_target_mm[9] == 0.2
    assert ctx.refinement_target_mm[30] == pytest.approx(0.21)
    off = StateAdaptive(StateAdaptiveConfig(n_probes=4, through_thrust_ratio=0.0))
    ctx_off = off.start(_plan())
    off._thrust_drop(ctx_off, thrust[0], step)
    off._thrust_drop(ctx_off, thrust[1], step)
    assert ctx_off.through_points is None  # switched off: the paper's per-segment clamp


def _clear_with_first_points_through(
    clearing_pass_mm: float,
    through_clearing_mm: float,
    through_step_mm: float = 0.01,
    neighbour_reach_mm: float = 0.0,
) -> tuple[ControlContext, list[np.ndarray], ShellRig]:
    """S_term's clearing from 0.2 mm everywhere, the first 8 points already through by
    their thrust (this rig's thrust never drops)."""
    plan = _plan()
    rig = ShellRig(plan.surface_path.points.xyz, np.full(N, 0.34))
    cfg = StateAdaptiveConfig(
        n_probes=4,
        through_thrust_ratio=0.9,
        refine_step_mm=0.01,
        clearing_pass_mm=clearing_pass_mm,
        through_clearing_mm=through_clearing_mm,
        through_step_mm=through_step_mm,
        neighbour_reach_mm=neighbour_reach_mm,
        neighbour_points=3,
    )
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(plan)
    ctx.depth_mm = np.full(N, 0.2)
    ctx.through_points = np.arange(N) < 8
    ctx.thrust_n = np.full(N, 2.0)
    seen = _record_follows(rig)
    ctl._clear(ctx, rig)
    return ctx, seen, rig


def test_thrust_guided_clearing_stops_where_each_point_shows_through() -> None:
    # The clearing passes go Delta d_r deeper where no drop has shown yet, up to
    # clearing_pass_mm; a point through before S_term is left alone.
    ctx, seen, rig = _clear_with_first_points_through(0.03, 0.0)
    assert len(seen) == 3  # the cap, in three passes
    np.testing.assert_allclose(ctx.depth_mm[:8], 0.2)
    np.testing.assert_allclose(ctx.depth_mm[8:], 0.23, atol=1e-12)
    assert not rig.spindle.running


def test_the_through_clearing_pass_goes_deeper_only_where_a_drop_showed_through() -> None:
    ctx, seen, _ = _clear_with_first_points_through(0.01, 0.015)
    assert len(seen) == 2  # one guided pass where not through, then the through points'
    np.testing.assert_allclose(ctx.depth_mm[:8], 0.215, atol=1e-12)
    np.testing.assert_allclose(ctx.depth_mm[8:], 0.21, atol=1e-12)


def _refinement_from(
    cfg: StateAdaptiveConfig, gamma: list[float], through: np.ndarray | None = None
) -> np.ndarray:
    """The refinement target from 0.2 mm everywhere, the probes reading ``gamma``."""
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(_plan())
    ctx.gamma_by_index = dict(zip(probe_indices(N, cfg.n_probes), gamma, strict=True))
    ctx.depth_mm = np.full(N, 0.2)
    ctx.through_points = through
    ctl._begin_refinement(ctx)
    assert ctx.refinement_target_mm is not None
    return ctx.refinement_target_mm


def test_a_segment_with_a_thrust_through_point_refines_in_the_through_step() -> None:
    # Unit: the path point. Point 3 (segment 0) is through by its thrust: segment 0's other
    # points go through_step_mm deeper, the other segments Delta d_r; point 3 stays.
    cfg = StateAdaptiveConfig(
        n_probes=4, refine_step_mm=0.01, through_step_mm=0.004, hanning_points=3
    )
    probes = probe_indices(N, 4)
    target = _refinement_from(cfg, [0.0] * 4, through=np.arange(N) == 3)
    seg0 = segment_of(N, probes, closed=True) == 0
    assert seg0[3]
    assert target[3] == pytest.approx(0.2)
    others = seg0 & (np.arange(N) != 3)

    def inner(m: np.ndarray) -> np.ndarray:  # clear of the smoothing at the class's edges
        out: np.ndarray = m & np.roll(m, 1) & np.roll(m, -1)
        return out

    assert inner(others).sum() >= 8 and inner(~seg0).sum() >= 30
    np.testing.assert_allclose(target[inner(others)], 0.204, atol=1e-12)
    np.testing.assert_allclose(target[inner(~seg0)], 0.21, atol=1e-12)


def test_the_thrust_guided_clearing_goes_in_the_through_step() -> None:
    ctx, seen, _ = _clear_with_first_points_through(0.02, 0.0, through_step_mm=0.005)
    assert len(seen) == 4  # 0.02 mm in passes of 0.005
    np.testing.assert_allclose(ctx.depth_mm[:8], 0.2)
    np.testing.assert_allclose(ctx.depth_mm[8:], 0.22, atol=1e-12)


def test_the_clearing_keeps_points_near_a_through_one_within_reach_of_its_depth() -> None:
    # Unit: the path point. Points 0-7 are through at 0.2 mm; points within 3 of them
    # (8-10, and N-3..N-1 across the closed path's seam) stop 0.012 mm below that, in the
    # 0.005 steps; every other point goes the clearing's whole 0.03.
    ctx, _, _ = _clear_with_first_points_through(
        0.03, 0.0, through_step_mm=0.005, neighbour_reach_mm=0.012
    )
    near = np.r_[8:11, N - 3 : N]
    np.testing.assert_allclose(ctx.depth_mm[:8], 0.2)
    np.testing.assert_allclose(ctx.depth_mm[near], 0.212, atol=1e-12)
    far = np.setdiff1d(np.arange(8, N), near)
    np.testing.assert_allclose(ctx.depth_mm[far], 0.23, atol=1e-12)


@pytest.mark.parametrize("follows", [True, False])
def test_at_thrust_through_points_the_lag_follows_the_last_yield(follows: bool) -> None:
    # Segment 0 is penetrated by Gamma; points 0-3 of it are also through by their thrust.
    # With through_lag_follows_yield their lag takes this pass's yield (0.006); the rest of
    # the segment keeps its held lag (0.02). Without, all of segment 0 is held.
    plan = _plan()
    rig = YieldingRig(plan.surface_path.points.xyz, np.full(N, 0.34), np.full(N, 0.006))
    cfg = StateAdaptiveConfig(
        n_probes=4,
        spark_out_passes=0,
        lag_smoothing_points=1,
        through_lag_follows_yield=follows,
    )
    ctl = StateAdaptive(cfg)
    ctx, pen = _first_segment_through(ctl, plan)
    thrust_through = pen & (np.arange(N) < 4)
    assert thrust_through.sum() == 4
    ctx.through_points = thrust_through.copy()
    ctl._begin_refinement(ctx)
    ctl._refine(ctx, rig)
    assert ctx.lag_mm is not None
    np.testing.assert_allclose(ctx.lag_mm[thrust_through], 0.006 if follows else 0.02)
    np.testing.assert_allclose(ctx.lag_mm[pen & ~thrust_through], 0.02)
    np.testing.assert_allclose(ctx.lag_mm[~pen], 0.006, atol=1e-9)


def test_the_final_probe_presses_every_location_once_with_the_spindle_off() -> None:
    from doubles import ListRecorder

    plan = _plan()
    rig = ShellRig(plan.surface_path.points.xyz, np.full(N, 0.34))
    cfg = StateAdaptiveConfig(n_probes=4, probe_depth_mm=0.03, probe_step_mm=0.002)
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(plan)
    # every location penetrated: the perception would probe none of them again
    ctx.gamma_by_index = {i: 0.9 for i in probe_indices(N, 4)}
    rig.spindle.set_running(True)
    ListRecorder.log.clear()
    ctl._final_probe(ctx, rig, ListRecorder(NoConfig()))
    assert not rig.spindle.running
    probed = sorted(e for k, e in ListRecorder.log if k == "curve" and "probe_" in e)
    assert probed == sorted(f"perception/probe_{i}" for i in probe_indices(N, 4))


@pytest.mark.parametrize(("final_depth", "pressed"), [(0.0, 0.008), (0.02, 0.02)])
def test_the_final_probe_presses_as_deep_as_configured(
    monkeypatch: pytest.MonkeyPatch, final_depth: float, pressed: float
) -> None:
    import biomill_plugins.controllers.state_adaptive as sa

    from doubles import ListRecorder

    depths: list[float] = []
    real = sa.probe

    def probe(*args: Any) -> Any:
        depths.append(args[3])
        return real(*args)

    monkeypatch.setattr(sa, "probe", probe)
    plan = _plan()
    rig = ShellRig(plan.surface_path.points.xyz, np.full(N, 0.34))
    cfg = StateAdaptiveConfig(
        n_probes=4, probe_depth_mm=0.008, final_probe_depth_mm=final_depth, probe_step_mm=0.002
    )
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(plan)
    ctx.gamma_by_index = {i: 0.9 for i in probe_indices(N, 4)}
    ctl._final_probe(ctx, rig, ListRecorder(NoConfig()))
    assert depths == [pressed] * 4


def test_a_survey_contact_without_a_surface_is_interpolated_and_many_are_a_fault(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import biomill_plugins.controllers.state_adaptive as sa

    real, calls, travels = sa.approach, [0], set()

    def first_step(miss_every: int) -> ControlContext:
        def approach(*args: Any) -> Any:
            calls[0] += 1
            travels.add(args[6])
            if calls[0] % miss_every == 0:
                raise sa.NoContact("no contact within 0.240 mm of travel")
            return real(*args)

        calls[0] = 0
        monkeypatch.setattr(sa, "approach", approach)
        rig = ShellRig(_plan().surface_path.points.xyz, np.full(N, 0.34))
        ctl = StateAdaptive(StateAdaptiveConfig(n_probes=8))
        ctx = ctl.start(_plan())
        ctl.step(ctx, rig, RelativeStiffness(RelativeConfig()), NullRecorder(NoConfig()))
        return ctx

    clean = first_step(10**6)
    survey = calls[0]  # the survey's contacts, all found
    assert survey > 20 and clean.surface_offset_mm is not None
    # the survey searches as far as the largest surface offset it keeps (0.12 + 0.15 mm)
    assert len(travels) == 1 and travels.pop() == pytest.approx(0.27)
    # one miss: the run goes on, the offsets interpolated over the gap
    one = first_step(survey // 2)
    assert one.surface_offset_mm is not None and one.fault is None
    np.testing.assert_allclose(one.surface_offset_mm, clean.surface_offset_mm, atol=0.005)
    # every fifth one missing is more than survey_max_misses allows: a fault naming the count
    with pytest.raises(HardwareFault, match=f"survey: {survey // 5} of {survey} contacts"):
        first_step(5)


def test_a_held_region_keeps_its_depth_until_the_rest_is_through_then_is_refined_alone() -> None:
    # Unit: the path point. Points 10-13 form the plan's "suture" region (the paper's
    # cross-suture procedure): held while any other point is intact, then refined alone in
    # through_step_mm steps once every other point is penetrated.
    plan = dataclasses.replace(_plan(), regions={"suture": (10, 11, 12, 13)})
    cfg = StateAdaptiveConfig(
        n_probes=4,
        refine_step_mm=0.01,
        through_step_mm=0.004,
        hanning_points=3,
        held_region="suture",
    )
    ctl = StateAdaptive(cfg)
    probes = probe_indices(N, 4)
    held = np.isin(np.arange(N), [10, 11, 12, 13])

    ctx = ctl.start(plan)
    ctx.gamma_by_index = {i: 0.0 for i in probes}
    ctx.depth_mm = np.full(N, 0.2)
    ctl._begin_refinement(ctx)
    target = ctx.refinement_target_mm
    assert target is not None
    np.testing.assert_allclose(target[held], 0.2)
    assert target[30] == pytest.approx(0.21)

    # every other point through by its thrust: now the held run's turn, finely
    ctx = ctl.start(plan)
    ctx.gamma_by_index = {i: 0.0 for i in probes}
    ctx.depth_mm = np.full(N, 0.2)
    ctx.through_points = ~held
    ctl._begin_refinement(ctx)
    target = ctx.refinement_target_mm
    assert target is not None
    np.testing.assert_allclose(target[~held], 0.2)
    assert target[11] == pytest.approx(0.204) and target[12] == pytest.approx(0.204)

    # unset, or a plan without the region: nothing is held
    for name, p in (("", plan), ("suture", _plan())):
        c = StateAdaptive(dataclasses.replace(cfg, held_region=name))
        ctx = c.start(p)
        ctx.gamma_by_index = {i: 0.0 for i in probes}
        ctx.depth_mm = np.full(N, 0.2)
        c._begin_refinement(ctx)
        assert ctx.refinement_target_mm is not None
        assert ctx.refinement_target_mm[11] == pytest.approx(0.21)


def test_a_plan_region_off_the_path_is_refused() -> None:
    with pytest.raises(InputError, match="region 'suture'"):
        dataclasses.replace(_plan(), regions={"suture": (N,)})


class _FixedGamma(BoundaryPerceiver):
    """A passive perceiver double: the same Gamma_i at every probe location, every time."""

    needs_probes = False

    def __init__(self, gamma: float) -> None:
        self.gamma = gamma

    def estimate(
        self, probes: Sequence[ProbeResponse], milling: Sequence[MillingSample]
    ) -> BoundaryEstimate:
        idx = np.array(probe_indices(N, 4))
        return BoundaryEstimate(np.full(4, self.gamma), self.gamma, 0.0, idx)


@pytest.mark.parametrize("held_turn", [False, True])
def test_each_phase_of_the_held_procedure_gets_max_refinements(held_turn: bool) -> None:
    # Unit: one perception step after max_refinements refinements. The rest still intact:
    # the guard stops the run. The rest through (its turn came at refinement 5): the held
    # run has had only max_refinements - 5 of its own, so refinement goes on.
    plan = dataclasses.replace(_plan(), regions={"suture": (10, 11, 12, 13)})
    cfg = StateAdaptiveConfig(n_probes=4, max_refinements=8, held_region="suture")
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(plan)
    ctx.enter(MillingState.PERC)
    ctx.depth_mm = np.full(N, 0.2)
    ctx.refinement_iterations = 8
    if held_turn:
        ctx.held_since = 5
        ctx.through_points = ~np.isin(np.arange(N), [10, 11, 12, 13])
    rig = ShellRig(plan.surface_path.points.xyz, np.full(N, 0.34))
    ctl.step(ctx, rig, _FixedGamma(0.0), NullRecorder(NoConfig()))
    if held_turn:
        assert ctx.state is MillingState.REFI and ctx.fault is None
    else:
        assert ctx.state is MillingState.ABORTED
        assert ctx.fault == "no termination after 8 refinements"


def test_segments_that_read_full_support_refine_in_the_intact_step() -> None:
    # Unit: the path point. Segment 0's probe reads Gamma_i 0.05 (< intact_gamma 0.1): its
    # points go intact_step_mm deeper; the others (0.3) Delta d_r.
    cfg = StateAdaptiveConfig(
        n_probes=4, refine_step_mm=0.01, intact_step_mm=0.015, hanning_points=3
    )
    probes = probe_indices(N, 4)
    target = _refinement_from(cfg, [0.05, 0.3, 0.3, 0.3])
    seg0 = segment_of(N, probes, closed=True) == 0
    inner = seg0 & np.roll(seg0, 1) & np.roll(seg0, -1)
    outer = ~seg0 & np.roll(~seg0, 1) & np.roll(~seg0, -1)
    assert inner.sum() >= 10 and outer.sum() >= 30
    np.testing.assert_allclose(target[inner], 0.215, atol=1e-12)
    np.testing.assert_allclose(target[outer], 0.21, atol=1e-12)
    off = _refinement_from(dataclasses.replace(cfg, intact_step_mm=0.0), [0.05, 0.3, 0.3, 0.3])
    np.testing.assert_allclose(off, 0.21, atol=1e-12)


def test_the_intact_step_stops_at_the_priors_thickness_less_its_spread() -> None:
    # Unit: the path point. D_P 0.3 mm; from 0.2 mm the 15 um step stays above D_P (1 - cv)
    # at cv 0.1 (0.27 mm) and goes past it at cv 0.3 (0.21): Delta d_r there.
    cfg = StateAdaptiveConfig(
        n_probes=4,
        refine_step_mm=0.01,
        intact_step_mm=0.015,
        intact_within_prior=True,
        hanning_points=3,
    )
    within = _refinement_from(cfg, [0.05] * 4)
    np.testing.assert_allclose(within, 0.215, atol=1e-12)
    past = _refinement_from(dataclasses.replace(cfg, thickness_cv=0.3), [0.05] * 4)
    np.testing.assert_allclose(past, 0.21, atol=1e-12)


def test_an_intact_step_below_delta_d_r_is_refused() -> None:
    with pytest.raises(ValueError, match="intact_step_mm"):
        StateAdaptiveConfig(refine_step_mm=0.01, intact_step_mm=0.005)


class _SpreadThenEven(BoundaryPerceiver):
    """An active perceiver double: every location penetrated; Gamma_i spread (sigma_b 0.5)
    while any location has been probed only once, even (sigma_b 0) once all have twice."""

    needs_probes = True

    def __init__(self, even_after: int = 2) -> None:
        self.even_after = even_after

    def estimate(
        self, probes: Sequence[ProbeResponse], milling: Sequence[MillingSample]
    ) -> BoundaryEstimate:
        idx = np.array(probe_indices(N, 4))
        counts = [sum(p.path_index == i for p in probes) for i in idx]
        even = min(counts) >= self.even_after
        gamma = np.full(4, 0.95) if even else np.array([0.7, 0.95, 0.7, 0.95])
        return BoundaryEstimate(gamma, float(gamma.mean()), 0.0 if even else 0.5, idx)


@pytest.mark.parametrize("even_after", [2, 3])
def test_every_location_is_probed_once_more_before_stopping_for_the_operator(
    even_after: int,
) -> None:
    # Unit: one run. Every location penetrated at the first perception, but sigma_b holds
    # U_k over U_term: with reprobe_before_abort every location is probed once more. Even
    # then (even_after 2) the run terminates; still spread (3), it stops for the operator
    # after that one extra round.
    plan = _plan()
    rig = ShellRig(plan.surface_path.points.xyz, np.full(N, 0.25))
    cfg = StateAdaptiveConfig(
        n_probes=4,
        u_term=0.1,
        reprobe_before_abort=True,
        clearing_pass_mm=0.0,
        probe_depth_mm=0.03,
        probe_step_mm=0.002,
    )
    ctl = StateAdaptive(cfg)
    ctx = ctl.start(plan)
    ctx.enter(MillingState.PERC)
    ctl.step(ctx, rig, _SpreadThenEven(even_after), NullRecorder(NoConfig()))
    assert len(ctx.probes) == 8  # the first round, and once more
    assert sorted(p.path_index for p in ctx.probes) == sorted(probe_indices(N, 4) * 2)
    if even_after == 2:
        assert ctx.state is MillingState.TERM and ctx.fault is None
    else:
        assert ctx.state is MillingState.ABORTED
        assert ctx.fault is not None and "every location is penetrated" in ctx.fault
    assert not rig.spindle.running


@pytest.mark.parametrize("zero", [True, False])
def test_points_through_by_their_thrust_get_no_lag_when_so_configured(zero: bool) -> None:
    # Unit: the path point. Points 0-3 are through by their thrust; every point holds a lag
    # of 0.02 mm. With through_lag_zero their passes carry none; the rest keep theirs.
    ctl = StateAdaptive(StateAdaptiveConfig(n_probes=4, through_lag_zero=zero))
    ctx = ctl.start(_plan())
    ctx.gamma_by_index = {i: 0.0 for i in probe_indices(N, 4)}
    ctx.lag_mm = np.full(N, 0.02)
    ctx.through_points = np.arange(N) < 4
    lag = np.broadcast_to(ctl._pass_lag(ctx), (N,))
    np.testing.assert_allclose(lag[:4], 0.0 if zero else 0.02)
    np.testing.assert_allclose(lag[4:], 0.02)


@pytest.mark.parametrize("increments", [False, True])
def test_a_point_deeper_than_its_clamped_neighbours_advances_when_steps_are_smoothed(
    increments: bool,
) -> None:
    # Unit: the path point. Points 0-9 are clamped at 0.1 mm; point 10, intact, sits at 0.3
    # beside them. Smoothing the depth profile pulls its target below where it is, so it
    # stays; smoothing the steps moves it by their Hanning mean (3/4 of 0.02, window 3).
    n = 40
    start = np.full(n, 0.3)
    start[:10] = 0.1
    gamma = np.where(np.arange(n) < 10, 0.9, 0.0)
    t = refinement_target(start, gamma, 0.5, 0.02, 3, closed=False, increments=increments)
    np.testing.assert_allclose(t[:10], 0.1)
    np.testing.assert_allclose(t[20:], 0.32, atol=1e-12)
    w = np.hanning(5)[1:-1]
    if increments:
        np.testing.assert_allclose(t[10], 0.3 + 0.02 * (w[1] + w[2]) / w.sum(), atol=1e-12)
    else:
        assert t[10] == pytest.approx(0.3)  # stalled


@pytest.mark.parametrize("increments", [False, True])
def test_a_held_run_apart_does_not_hold_its_neighbours_up(increments: bool) -> None:
    # Unit: the path point. Points 0-9 are a held run at 0.1 mm; point 10, intact, at 0.3.
    # Seen by the smoothing, the run stalls point 10 (the test above); apart, point 10's
    # smoothing sees only its own side and takes the full step, and the run stays.
    n = 40
    start = np.full(n, 0.3)
    start[:10] = 0.1
    held = np.arange(n) < 10
    gamma = np.where(held, 1.0, 0.0)  # the controller marks a held run penetrated
    t = refinement_target(
        start, gamma, 0.5, 0.02, 3, closed=False, increments=increments, apart=held
    )
    np.testing.assert_allclose(t[:10], 0.1)
    np.testing.assert_allclose(t[10:], 0.32, atol=1e-12)
    # nothing apart: the same arithmetic as without the argument
    none = np.zeros(n, dtype=bool)
    np.testing.assert_array_equal(
        refinement_target(start, gamma, 0.5, 0.02, 3, False, increments, none),
        refinement_target(start, gamma, 0.5, 0.02, 3, False, increments),
    )
