"""The CasADi trajectory optimiser: its kinematics against Pinocchio, its plans, its refusals."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from biomill_core.errors import InputError
from biomill_core.frames import Mi, Pri, R
from biomill_core.geometry import Directions, Points, Transform
from biomill_core.values import DepthProfile, MillingPath, SurfaceMap, TaskConstraint
from biomill_hardware.mujoco.scene import WORKSPACE_CENTRE_R_MM
from biomill_plugins.trajectory.kinematics import CasadiArm
from biomill_plugins.trajectory.nlp import (
    CasadiNlp,
    CasadiNlpConfig,
    OptimisedPlan,
    cutting_force,
)
from biomill_plugins.trajectory.obstacles import Obstacle, fixtures
from biomill_plugins.trajectory.open_loop import OpenLoopConfig, OpenLoopSpline

EGG_RADIUS_MM = 21.0  # a hen egg's radius of curvature at its window site (sim-world.md)


def _inputs(
    centre_mm: np.ndarray, radius_mm: float = 1.0, depth_mm: float = 0.3
) -> tuple[TaskConstraint, Transform[Pri, Mi], SurfaceMap[Mi], Transform[Mi, R]]:
    """A circle of ``radius_mm`` on a spherical cap whose top lies at ``centre_mm`` in {R}."""
    a = np.linspace(0.0, 2.0 * np.pi, 120, endpoint=False)
    xy = np.c_[radius_mm * np.cos(a), radius_mm * np.sin(a)]
    contour = MillingPath(
        Points(Pri, np.c_[xy, np.zeros(len(xy))]),
        Directions(Pri, np.tile([0.0, 0.0, 1.0], (len(xy), 1))),
        True,
    )
    constraint = TaskConstraint(contour, DepthProfile(np.full(len(xy), depth_mm)))
    g = np.linspace(-radius_mm - 2.0, radius_mm + 2.0, 61)
    x, y = np.meshgrid(g, g)
    z = -(x**2 + y**2) / (2.0 * EGG_RADIUS_MM)
    n = np.c_[x.ravel() / EGG_RADIUS_MM, y.ravel() / EGG_RADIUS_MM, np.ones(x.size)]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    surface = SurfaceMap(Points(Mi, np.c_[x.ravel(), y.ravel(), z.ravel()]), Directions(Mi, n))
    m = np.eye(4)
    m[:3, 3] = centre_mm
    return constraint, Transform(Pri, Mi, np.eye(4)), surface, Transform(Mi, R, m)


FAST = CasadiNlpConfig(layers=2, knot_spacing_mm=0.3)


def test_casadi_kinematics_match_pinocchio_to_1e9() -> None:
    arm = CasadiArm()
    data = arm.model.createData()
    rng = np.random.default_rng(7)
    frames = ["burr", "drill", "link2", "link4", "link7", "feed_carriage"]
    worst = 0.0
    for _ in range(25):
        q = rng.uniform(arm.lower, arm.upper)
        pin.framesForwardKinematics(arm.model, data, q)
        for name in frames:
            p, rot = arm.evaluate(name, q)
            ref = data.oMf[arm.model.getFrameId(name)]
            worst = max(worst, float(np.max(np.abs(p - ref.translation))))
            worst = max(worst, float(np.max(np.abs(rot - ref.rotation))))
    assert worst < 1e-9


def test_plan_follows_the_layers_and_keeps_the_limits() -> None:
    inputs = _inputs(WORKSPACE_CENTRE_R_MM)
    nlp = CasadiNlp(FAST)
    plan = nlp.plan(*inputs)
    assert isinstance(plan, OptimisedPlan) and plan.tau_feed_mm_s is not None
    assert plan.report is not None and plan.report.status.startswith("Solve")
    assert np.all(plan.tau_feed_mm_s <= FAST.feed_max_mm_s + 1e-6)
    # without compensation the knots sit on the open-loop layers (same Sec. IV-E layers)
    raw = CasadiNlp(CasadiNlpConfig(layers=2, knot_spacing_mm=0.3, compensate=False))
    plan_raw = raw.plan(*inputs)
    ref = OpenLoopSpline(OpenLoopConfig(layers=2)).plan(*inputs)
    assert plan_raw.layer_depths_mm is not None and ref.layer_depths_mm is not None
    assert np.allclose(plan_raw.layer_depths_mm, ref.layer_depths_mm)
    final = plan_raw.tau_open.xyz[plan_raw.tau_layer == 2]
    final = final[np.linalg.norm(final - final[-1], axis=1) > 0.3]  # not the plunge
    ref_final = ref.tau_open.xyz[ref.tau_layer == 2]
    w = np.linspace(0.0, 1.0, 10, endpoint=False)[None, :, None]
    dense = (ref_final[:-1, None] * (1 - w) + ref_final[1:, None] * w).reshape(-1, 3)
    gap = np.min(np.linalg.norm(final[:, None] - dense[None], axis=2), axis=1)
    assert np.max(gap) < 0.008  # the 5 um lateral and depth tolerances: sqrt(2) x 5 um
    # with compensation the command sits deeper than the layer by the predicted yield
    comp = plan.tau_open.xyz[plan.tau_layer == 2][:, 2].mean()
    assert comp < final[:, 2].mean() - 0.002


def test_force_bound_refuses_a_too_deep_layer() -> None:
    # 2 p chord: 2 x 2.5 N/mm x sqrt(2 x 0.5 x 0.1 - 0.1^2) mm = 1.5 N
    assert cutting_force(np.array([0.1]), 0.5)[0] == pytest.approx(1.5, rel=1e-9)
    # one layer of 0.2 mm (0.3 - 0.05 margin - 0.05 safety): 2 p sqrt(0.2 - 0.04) = 2.0 N
    nlp = CasadiNlp(CasadiNlpConfig(layers=1, knot_spacing_mm=0.3, max_cut_force_n=1.5))
    with pytest.raises(InputError, match="cutting-force bound: layer 1"):
        nlp.plan(*_inputs(WORKSPACE_CENTRE_R_MM))


def test_nan_and_empty_surfaces_are_refused() -> None:
    c, t1, _, t2 = _inputs(WORKSPACE_CENTRE_R_MM)
    empty = SurfaceMap(Points(Mi, np.zeros((0, 3))), Directions(Mi, np.zeros((0, 3))))
    with pytest.raises(InputError, match="surface map has 0 points"):
        CasadiNlp(FAST).plan(c, t1, empty, t2)
    with pytest.raises(InputError):
        bad = np.zeros((5, 3))
        bad[2, 0] = np.nan
        SurfaceMap(Points(Mi, bad), Directions(Mi, np.tile([0.0, 0.0, 1.0], (5, 1))))


def test_a_contour_off_the_workspace_is_refused_as_unreachable() -> None:
    far = WORKSPACE_CENTRE_R_MM + np.array([900.0, 0.0, 0.0])
    with pytest.raises(InputError, match="unreachable plan"):
        CasadiNlp(FAST).plan(*_inputs(far))


def test_a_plan_through_the_ear_bar_is_refused() -> None:
    ear = next(o for o in fixtures("mouse") if o.name == "ear_bar_right")
    tip = ear.centre_mm - ear.rotation[:, 2] * ear.size[1]
    nlp = CasadiNlp(CasadiNlpConfig(layers=2, knot_spacing_mm=0.3, fixtures="mouse"))
    with pytest.raises(InputError, match=r"collision: c_\w+ against ear_bar_right at sample \d+"):
        nlp.plan(*_inputs(tip + np.array([1.0, 0.0, 0.3])))


def test_a_plan_through_the_objective_is_refused() -> None:
    lens = fixtures("egg")[0]
    below = lens.centre_mm - lens.rotation[:, 2] * lens.size[1] - np.array([0.0, 0.0, 3.0])
    nlp = CasadiNlp(CasadiNlpConfig(layers=2, knot_spacing_mm=0.3, fixtures="egg"))
    with pytest.raises(InputError, match=r"collision: c_\w+ against objective at sample \d+"):
        nlp.plan(*_inputs(below))


def test_the_default_mouse_and_egg_plans_clear_their_fixtures() -> None:
    for kind in ("mouse", "egg"):
        nlp = CasadiNlp(CasadiNlpConfig(layers=2, knot_spacing_mm=0.3, fixtures=kind))
        nlp.plan(*_inputs(WORKSPACE_CENTRE_R_MM, radius_mm=1.5))


def test_an_obstacle_at_the_elbow_is_avoided_in_the_null_space() -> None:
    # a box 2 mm into the elbow's capsule (c_link4a, radius 55 mm) from the side, where the
    # arm's own IK posture puts it: only the redundant joints can clear it
    from biomill_plugins.trajectory.collision import CollisionWorld

    nlp0 = CasadiNlp(FAST)
    plan0 = nlp0.plan(*_inputs(WORKSPACE_CENTRE_R_MM))
    q = nlp0._start_posture(plan0.tau_open.xyz[0])  # the planner's own start posture
    world = CollisionWorld(())
    world.place(q)
    elbow = next(s for s in world.shapes if s.name == "c_link4a")
    _, centre = world.shape_pose(elbow)
    where = centre * 1000.0 + np.array([0.0, 63.0, 0.0])
    box = Obstacle("lamp_arm", "box", (10.0, 10.0, 10.0), where, np.eye(3))
    assert CollisionWorld((box,)).clearances(q, within_mm=0.0)  # it does collide there
    nlp = CasadiNlp(FAST, extra_obstacles=(box,))
    plan = nlp.plan(*_inputs(WORKSPACE_CENTRE_R_MM))
    assert len(plan.tau_open) > 100
    assert isinstance(plan, OptimisedPlan)
    report = plan.report
    assert report is not None and report.collision_rows > 0
    assert report.min_clearance_mm >= FAST.collision_margin_mm - 1e-3


def test_joint_acceleration_ratio_is_the_central_difference_over_the_limit() -> None:
    from biomill_plugins.trajectory.kinematics import ACCELERATION_LIMIT
    from biomill_plugins.trajectory.nlp import joint_acceleration_ratio

    t = np.full(4, 0.5)
    q = np.zeros((5, 8))
    q[:, 1] = 0.5 * 3.0 * (np.arange(5) * 0.5) ** 2  # joint 2 at a constant 3 rad/s^2
    ratio = joint_acceleration_ratio(q, t)
    assert ratio.shape == (8, 3)
    assert np.allclose(ratio[1], 3.0 / ACCELERATION_LIMIT[1])
    assert np.allclose(np.delete(ratio, 1, axis=0), 0.0)


def test_the_planners_rig_constants_are_the_simulated_rigs() -> None:
    from biomill_hardware.mujoco.robot import DRILL_TILT_DEG, READY_Q, TOOL_ROTATION_R
    from biomill_plugins.trajectory import nlp

    assert CasadiNlpConfig().drill_tilt_deg == DRILL_TILT_DEG
    assert np.allclose(nlp.tool_rotation(DRILL_TILT_DEG), TOOL_ROTATION_R, atol=1e-15)
    assert np.array_equal(nlp.READY_Q, READY_Q)
