"""The simulated arm: one MJCF for MuJoCo and Pinocchio, IK, servo, F/T, hidden truth."""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest

from biomill_core.frames import R, Specimen
from biomill_core.geometry import Points, Transform
from biomill_core.interfaces import Backend
from biomill_core.registry import Registry
from biomill_hardware.material import FT_NOISE_N, Workpiece
from biomill_hardware.mujoco.backend import (
    MujocoBackend,
    MujocoConfig,
    MujocoRig,
    truth_of,
    workpiece_of,
)
from biomill_hardware.mujoco.robot import (
    ARM_XML,
    TOOL_ROTATION_R,
    Kinematics,
    Servo,
    TransmissionError,
)
from biomill_hardware.mujoco.scene import WORKSPACE_CENTRE_R_MM, WORKSPACE_SIZE_MM, build_scene
from biomill_hardware.specimens import make_specimen
from biomill_hardware.specimens.truth import SpecimenTruth

ROOT = Path(__file__).resolve().parents[1]
CENTRE = tuple(float(c) for c in WORKSPACE_CENTRE_R_MM)


@pytest.fixture(scope="module")
def egg() -> SpecimenTruth:
    return make_specimen("egg", 3, holder_r_mm=CENTRE)  # type: ignore[arg-type]


class ConstantForce:
    """A stand-in material: a known constant force (N, {Specimen}) on the burr, no removal."""

    def __init__(self, force: np.ndarray) -> None:
        self.force = force

    def mill(self, p0_mm: Any, p1_mm: Any, radius_mm: float, spinning: bool) -> np.ndarray:
        return self.force

    def probe(self, p_mm: Any, radius_mm: float, compliance_mm_n: Any = None) -> np.ndarray:
        return self.force


def test_fk_mujoco_and_pinocchio_agree_to_1e9() -> None:
    m = mujoco.MjModel.from_xml_path(str(ARM_XML))
    d = mujoco.MjData(m)
    kin = Kinematics()
    rng = np.random.default_rng(0)
    for _ in range(25):
        q = rng.uniform(kin.lower, kin.upper)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        p, rot = kin.burr_pose(q)
        assert np.max(np.abs(p - d.site("burr").xpos)) < 1e-9
        assert np.max(np.abs(rot - d.site("burr").xmat.reshape(3, 3))) < 1e-9
        ft = kin.model.getFrameId("ft_site")
        assert np.max(np.abs(kin.data.oMf[ft].translation - d.site("ft_site").xpos)) < 1e-9


def test_ik_follows_a_cartesian_circle_within_joint_limits() -> None:
    kin = Kinematics()
    c = WORKSPACE_CENTRE_R_MM / 1000.0
    q = kin.set_comfortable(c)
    th = np.linspace(0.0, 2 * np.pi, 400)
    worst_pos, worst_rot = 0.0, 0.0
    for t in th:
        target = c + 0.003 * np.array([np.cos(t), np.sin(t), 0.0])
        for _ in range(3):
            q, _ = kin.ik_step(q, target)
        p, rot = kin.burr_pose(q)
        worst_pos = max(worst_pos, float(np.linalg.norm(p - target)))
        worst_rot = max(worst_rot, float(np.linalg.norm(rot - TOOL_ROTATION_R)))
        assert kin.within_limits(q)
    assert worst_pos < 1e-9  # 1 nm
    assert worst_rot < 1e-8


def test_ik_respects_joint_limits_when_a_target_needs_more_feed() -> None:
    kin = Kinematics()
    c = WORKSPACE_CENTRE_R_MM / 1000.0
    q = kin.set_comfortable(c)
    # Pull the feed axis hard to its end; the clamp holds it inside, the hinges do the task.
    kin.comfortable_q = q.copy()
    kin.comfortable_q[-1] = 0.05
    target = c + np.array([0.004, -0.006, -0.004])
    for _ in range(60):
        q, _ = kin.ik_step(q, target)
    assert kin.within_limits(q)
    assert q[-1] <= kin.upper[-1] - 0.0002 + 1e-12
    assert np.linalg.norm(kin.burr_pose(q)[0] - target) < 1e-8


def test_servo_tracks_a_line_at_feed_speed(egg: SpecimenTruth) -> None:
    rig = MujocoRig(MujocoConfig(), egg, 0, material=ConstantForce(np.zeros(3)), microscope=False)
    eng = rig._engine
    eng.servo.te = TransmissionError(np.zeros(eng.kin.nq), np.zeros(eng.kin.nq))  # servo alone
    eng.servo.hold(eng.q_cmd)
    seen: list[np.ndarray] = []
    orig = eng._interact

    def spy(p0: np.ndarray, p1: np.ndarray) -> None:
        seen.append(p1.copy())
        orig(p0, p1)

    eng._interact = spy  # type: ignore[method-assign,assignment]
    start = rig.arm.tip().xyz[0]
    end = start + np.array([4.0, 3.0, 0.0])
    rig.arm.follow(Points(R, end[None]), 1.0)
    pts = np.array(seen)
    d = end - start
    u = d / np.linalg.norm(d)
    rel = pts - start
    off_line = np.linalg.norm(rel - (rel @ u)[:, None] * u, axis=1)
    assert off_line.max() < 0.005  # 5 um across the path while moving at 1 mm/s
    assert np.linalg.norm(rig.arm.tip().xyz[0] - end) < 0.005
    rig.close()


def test_gear_error_moves_the_burr_the_encoders_do_not_see(egg: SpecimenTruth) -> None:
    rig = MujocoRig(MujocoConfig(), egg, 0, material=ConstantForce(np.zeros(3)), microscope=False)
    eng = rig._engine
    te = eng.servo.te
    q = eng.servo.encoder_q
    np.testing.assert_allclose(te.link(te.motor(eng.servo.q)), eng.servo.q, atol=1e-12)
    reported = rig.arm.tip().xyz[0]
    np.testing.assert_allclose(reported, eng.kin.burr_pose(q)[0] * 1000.0, atol=1e-9)
    true = eng.burr_mm()
    # bounded by sum |J_j| a_j (first order), and not zero: the gears' error is on
    jac = eng.kin.jacobian(q)[:3] * 1000.0
    bound = float(np.linalg.norm(jac, axis=0) @ te.amplitude_rad)
    gap = float(np.linalg.norm(true - reported))
    assert 1e-4 < gap < bound * 1.01
    # it varies along a path: 5 mm away the gap differs (the error is not a fixed offset)
    rig.arm.follow(Points(R, (reported + np.array([4.0, 3.0, 0.0]))[None]), 1.0)
    gap2 = eng.burr_mm() - rig.arm.tip().xyz[0]
    assert float(np.linalg.norm(gap2 - (true - reported))) > 0.005
    rig.close()


def test_ft_sensor_reads_a_known_applied_wrench(egg: SpecimenTruth) -> None:
    f_spec = np.array([0.3, -0.2, 1.0])
    rig = MujocoRig(MujocoConfig(), egg, 1, material=ConstantForce(f_spec), microscope=False)
    g = egg.grid
    x, y = g.axes()
    site = np.array([x[g.nx // 2], y[g.ny // 2], egg.outer_z_mm[g.ny // 2, g.nx // 2] + 0.3])
    near = egg.pose.apply(Points(Specimen, site[None]))
    rig.arm.follow(near, 2.0)
    reads = []
    for _ in range(40):
        rig.arm.follow(near, 2.0)  # holds position for settle_s, advancing time
        w = rig.force_torque.read()
        reads.append(np.r_[w.force_n, w.torque_nmm])
    mean = np.mean(reads, axis=0)
    tool = rig.arm.pose()
    expected_tool = tool.matrix[:3, :3].T @ (egg.pose.matrix[:3, :3] @ f_spec)
    assert np.max(np.abs(mean[:3] - expected_tool)) < 0.005
    assert np.max(np.abs(mean[3:])) < 0.05  # a point force at the burr: no moment about it
    assert np.std(np.array(reads)[:, 0]) == pytest.approx(FT_NOISE_N, rel=0.5)
    # and the servo yielded to it: the burr moved along the force, away from the command
    cmd = rig._engine.kin.burr_pose(rig._engine.q_cmd)[0] * 1000.0
    push = egg.pose.matrix[:3, :3] @ f_spec
    # by the servo's compliance J K^-1 J^T: a few um for 1.1 N on a VS-050-class stiff arm
    moved = (rig.arm.tip().xyz[0] - cmd) @ push
    expected = push @ rig._engine.compliance_mm_n @ push
    assert moved > 0.002 and moved == pytest.approx(expected, rel=0.3)
    rig.close()


def _loaded_rig_above_the_site(egg: SpecimenTruth, f_spec: np.ndarray) -> tuple[MujocoRig, Any]:
    """A rig whose stand-in material pushes the burr with ``f_spec``, its burr 0.3 mm above
    the window site's centre."""
    g = egg.grid
    x, y = g.axes()
    site = np.array([x[g.nx // 2], y[g.ny // 2], egg.outer_z_mm[g.ny // 2, g.nx // 2] + 0.3])
    far = egg.pose.apply(Points(Specimen, site[None]))
    rig = MujocoRig(MujocoConfig(), egg, 5, material=ConstantForce(f_spec), microscope=False)
    rig.arm.follow(far, 2.0)
    return rig, far


def test_ft_stream_and_guarded_move(egg: SpecimenTruth) -> None:
    """The driver's buffer holds one reading per control period, converted as ``read`` is;
    a guarded move stops at the first reading over its limit and raises."""
    from biomill_core.errors import HardwareFault

    f_spec = np.array([0.0, 0.0, 1.0])
    rig, far = _loaded_rig_above_the_site(egg, f_spec)
    t0 = rig.now_s()
    rig.arm.follow(Points(R, far.xyz + np.array([[1.0, 0.0, 0.0]])), 2.0)  # 0.5 s + settle
    got = rig.force_torque.stream(t0)
    times = np.array([w.time_s for w in got])
    assert len(got) == round((rig.now_s() - t0) / 0.01) and np.all(np.diff(times) > 0)
    assert times[0] > t0 and times[-1] == pytest.approx(rig.now_s())
    now = rig.force_torque.read()  # the same raw reading as the last buffered one
    assert now.time_s == got[-1].time_s
    assert np.max(np.abs(now.force_n - got[-1].force_n)) < 10 * FT_NOISE_N  # noise only
    assert np.max(np.abs(now.torque_nmm - got[-1].torque_nmm)) < 0.2
    assert np.linalg.norm(got[-1].force_n) == pytest.approx(1.0, abs=0.1)
    with pytest.raises(HardwareFault, match="guarded move"):
        rig.arm.follow(far, 2.0, max_force_n=0.5)  # 1 N on the tool from the first period
    assert float(np.linalg.norm(rig.arm.tip().xyz[0] - far.xyz[0])) > 0.9  # it stopped
    rig.close()


def test_a_watched_move_stops_where_its_condition_first_holds(egg: SpecimenTruth) -> None:
    """``stop_when`` is asked once per control period; the arm stops in the period it first
    answers True and ``follow`` returns at once, without a fault."""
    rig, far = _loaded_rig_above_the_site(egg, np.zeros(3))
    start, t0 = rig.arm.tip().xyz[0], rig.now_s()
    asked = [0]

    def stop() -> bool:
        asked[0] += 1
        return asked[0] == 10

    rig.arm.follow(Points(R, far.xyz + np.array([[1.0, 0.0, 0.0]])), 2.0, stop_when=stop)
    assert asked[0] == 10 and rig.now_s() - t0 == pytest.approx(0.10, abs=1e-9)
    moved = float(np.linalg.norm(rig.arm.tip().xyz[0] - start))
    assert 0.1 < moved < 0.3  # 10 periods of 0.02 mm of the 1 mm move, and the servo's lag
    rig.close()


def test_encoder_stream_reports_the_servo_yield(egg: SpecimenTruth) -> None:
    """The controller's buffer holds the encoders' burr position at every F/T reading's time;
    under a steady load it sits off the commanded line by the servo's compliance x force."""
    f_spec = np.array([0.0, 0.0, 1.0])
    rig, far = _loaded_rig_above_the_site(egg, f_spec)
    t0 = rig.now_s()
    rig.arm.follow(Points(R, far.xyz + np.array([[1.0, 0.0, 0.0]])), 2.0)
    trace = rig.arm.stream(t0)
    ft_times = np.array([w.time_s for w in rig.force_torque.stream(t0)])
    np.testing.assert_array_equal(trace.time_s, ft_times)
    np.testing.assert_allclose(trace.points.xyz[-1], rig.arm.tip().xyz[0], atol=1e-9)
    # once the servo has settled under the load (a few time constants of 0.1 s), every
    # sample is off the commanded line along the push by C F
    push = egg.pose.matrix[:3, :3] @ f_spec
    expected = push @ rig._engine.compliance_mm_n @ push
    settled = trace.time_s > t0 + 0.3
    s_t = np.minimum(2.0 * (trace.time_s[settled] - t0), 1.0)
    commanded = far.xyz[0] + s_t[:, None] * np.array([1.0, 0.0, 0.0])
    off = (trace.points.xyz[settled] - commanded) @ push
    assert settled.sum() > 10
    np.testing.assert_allclose(off, expected, rtol=0.3)
    assert len(rig.arm.stream(rig.now_s()).time_s) == 0  # nothing after now
    rig.close()


def test_ft_nan_is_a_hardware_fault(egg: SpecimenTruth) -> None:
    from biomill_core.errors import HardwareFault

    rig = MujocoRig(MujocoConfig(), egg, 2, material=ConstantForce(np.zeros(3)), microscope=False)
    rig._engine.data.sensordata[:] = np.nan
    rig._engine.last_wrench = None
    with pytest.raises(HardwareFault):
        rig.force_torque.read()
    rig.close()


def _public_values(obj: object, depth: int, seen: set[int]) -> list[object]:
    """Everything reachable through public (non-underscore) attributes and properties."""
    if depth < 0 or id(obj) in seen or isinstance(obj, (str, bytes, int, float, bool)):
        return []
    seen.add(id(obj))
    out: list[object] = [obj]
    for name in dir(obj):
        if name.startswith("_"):
            continue
        try:
            value = getattr(obj, name)
        except Exception:
            continue
        if callable(value) and not isinstance(value, type):
            continue
        out += _public_values(value, depth - 1, seen)
    return out


def test_ground_truth_is_not_reachable_through_the_rig(egg: SpecimenTruth) -> None:
    from biomill_hardware.mujoco.microscope import MicroscopeHandles

    rig = MujocoRig(MujocoConfig(), egg, 4)
    found = _public_values(rig, 5, set())
    assert any(isinstance(v, type(rig.arm)) for v in found)  # the walk does walk
    leaks = [v for v in found if isinstance(v, (SpecimenTruth, Workpiece, MicroscopeHandles))]
    assert leaks == []
    for v in found:
        if isinstance(v, Transform):
            assert Specimen not in (v.source, v.target)
    # ... while evaluators get it
    assert truth_of(rig) is egg
    assert isinstance(workpiece_of(rig), Workpiece)
    rig.close()


def test_no_plugin_or_task_imports_the_simulator() -> None:
    """Plugins under test never see the truth. Experiments are the evaluators that score
    them, so plugins/experiments/ alone may import the simulator."""
    offenders = []
    evaluators = ROOT / "plugins" / "experiments"
    for folder in ("plugins", "tasks"):
        for path in (ROOT / folder).rglob("*.py"):
            if evaluators in path.parents:
                continue
            tree = ast.parse(path.read_text(), filename=str(path))
            for node in ast.walk(tree):
                names: list[str] = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module:
                    names = [node.module]
                offenders += [
                    f"{path}: {n}" for n in names if n.split(".")[0] == "biomill_hardware"
                ]
    assert offenders == []


def test_backend_registers_as_mujoco() -> None:
    backend = Registry.load().get(Backend, "mujoco")
    assert isinstance(backend, MujocoBackend)
    assert isinstance(backend.config, MujocoConfig)


def test_connect_egg_puts_the_window_site_in_the_workspace() -> None:
    rig = MujocoBackend(MujocoConfig()).connect("egg", 5)
    truth = truth_of(rig)
    g = truth.grid
    x, y = g.axes()
    site = np.array([x[g.nx // 2], y[g.ny // 2], truth.outer_z_mm[g.ny // 2, g.nx // 2]])
    site_r = truth.pose.apply(Points(Specimen, site[None])).xyz[0]
    assert np.all(np.abs(site_r - WORKSPACE_CENTRE_R_MM) <= WORKSPACE_SIZE_MM / 2)
    tip = rig.arm.tip().xyz[0]
    assert tip[2] > site_r[2] + 5.0  # starts clear above the specimen
    assert rig.now_s() > 0.0
    assert not rig.spindle.running
    rig.spindle.set_running(True)
    assert rig.spindle.running
    rig.close()


def test_scene_compiles_with_an_extra() -> None:
    added: list[str] = []

    def extra(spec: mujoco.MjSpec) -> str:
        spec.worldbody.add_site(name="probe_marker", pos=[0.45, 0.0, 0.15])
        added.append("x")
        return "ok"

    scene = build_scene([extra])
    assert scene.extras == ["ok"]
    assert scene.model.site("probe_marker").id >= 0
    Servo(scene.model, scene.data)  # the arm's joints are found by name
