"""The MuJoCo backend: an 8-DoF milling arm, an F/T sensor, a stereo microscope, a spindle.

``MujocoBackend.connect(specimen, seed)`` draws the specimen's hidden truth from the seed
(``biomill_hardware.specimens.make_specimen``), builds its material state
(``biomill_hardware.material.Workpiece``), composes the scene (arm + stand + the microscope's
surface and cameras) and returns a ``MujocoRig``.

Coupling, once per control period (``control_dt_s``, physics at 1 kHz inside):

1. the commanded joint positions (differential IK through Pinocchio, see ``robot.py``) go to
   the position servos and MuJoCo advances ``control_dt_s / 0.001`` steps in one C call, with
   the burr force of the previous period applied to the drill body (``xfrc_applied``);
2. the burr centre's swept segment from MuJoCo goes to {Specimen} (``truth.pose.inverse()``);
   a spinning burr mills it (``Workpiece.mill``), a still one probes (``Workpiece.probe``);
3. the returned force, rotated to {R}, acts on the drill at the burr centre, so the F/T
   sensor between the feed carriage and the drill reads it and the servo yields to it.

Ground truth: the rig keeps the specimen's truth, material state and true camera model in a
private engine, never in a public attribute; evaluators reach them through ``truth_of``,
``workpiece_of`` and ``true_mi_to_r`` (plugins may not import ``biomill_hardware`` at all).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any, Protocol

import mujoco
import numpy as np
from annotated_types import Ge, Gt, Le

from biomill_core.arrays import FloatArray, IntArray
from biomill_core.component import ComponentSpec
from biomill_core.errors import HardwareFault, InputError
from biomill_core.frames import Link, Mi, R, Specimen, Tool
from biomill_core.geometry import Points, Transform
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import (
    Arm,
    Backend,
    Evaluator,
    ForceTorqueSensor,
    Recorder,
    Rig,
    Spindle,
    StereoCamera,
    Telemetry,
)
from biomill_core.sensing import CheckedCamera, staleness
from biomill_core.values import (
    BodyGeometry,
    MillingPlan,
    PoseTrack,
    RigTrace,
    StereoCalibration,
    StereoPair,
    TipTrace,
    Wrench,
)
from biomill_hardware.material import Workpiece, ft_noise
from biomill_hardware.material.drilling import DrillingWorkpiece
from biomill_hardware.mujoco import faults, visual
from biomill_hardware.mujoco.fixtures import add_fixtures
from biomill_hardware.mujoco.robot import (
    BURR_RADIUS_M,
    BURR_SITE,
    DRILL_BODY,
    FT_SITE,
    PHYSICS_DT_S,
    TOOL_ROTATION_R,
    Kinematics,
    Servo,
    TransmissionError,
)
from biomill_hardware.mujoco.scene import (
    WORKSPACE_CENTRE_R_MM,
    WORKSPACE_SIZE_MM,
    Extra,
    build_scene,
)
from biomill_hardware.mujoco.spindle import SpindleMotor
from biomill_hardware.specimens import make_specimen
from biomill_hardware.specimens.truth import SpecimenTruth
from biomill_plugins.trajectory.obstacles import fixtures

SPECIMENS = ("egg", "mouse", "cochlea")
FT_BUFFER = 1 << 16
"""Readings the F/T driver keeps: 65536 control periods (~11 min at 100 Hz)."""


@dataclass(frozen=True)
class MujocoConfig:
    """The simulated rig. No option makes the world easier: noise, compliance and the
    material model are always on.

    ``control_dt_s``: the period at which IK set-points, the burr-material interaction and
    the F/T reading are updated (physics runs at 1 kHz inside it). 10 ms (100 Hz): ten
    updates within the servo's time constant kv/kp = 0.1 s, and 5 um of burr travel per
    period at 0.5 mm/s, a quarter of a 20 um cell (the removal is exact over any segment).
    ``max_speed_mm_s``: fastest Cartesian speed ``follow`` accepts.
    ``retract_speed_mm_s``: speed of ``retract``.
    ``safe_clearance_mm``: ``retract`` lifts the burr this far above the workspace's top face.
    ``park_offset_mm``: where ``retract`` then parks the tool, from the workspace centre in
    (x, y) of {R}: out of the microscope's view.
    ``ik_spacing_mm``: IK is solved at path knots this far apart; joint set-points between
    knots are interpolated linearly (the Cartesian deviation this causes is below 1 nm).
    ``settle_s``: ``follow`` keeps servoing at the last point this long before returning.
    ``targets_dir``: a directory of mouse CT scans and landmark files in the maga2017 layout
    ("" = the shared maga2017 targets); ``scan``: which of its scans a mouse specimen is (a
    strain name, e.g. "A_J_"; "" = drawn from the seed).
    ``calibration_seed``: which lab calibration session the rig's stereo calibration is.
    ``ft_stale_s``: the F/T driver's staleness limit: no fresh reading within it is a fault
    (the real Net F/T driver's default, ``NetFtConfig.stale_s``; two periods at 100 Hz, so
    one lost packet is tolerated). ``faults``: faults to inject (``faults.py``: a list of
    tables, each with its ``kind``).
    """

    # Ranges (biomill_core.checks): no value may switch a safe stop off or hang it.
    control_dt_s: Annotated[float, Gt(0.0), Le(0.1)] = 0.01
    max_speed_mm_s: Annotated[float, Gt(0.0), Le(50.0)] = 20.0
    retract_speed_mm_s: Annotated[float, Gt(0.0), Le(50.0)] = 5.0
    # at least the burr's diameter above the workspace's top face
    safe_clearance_mm: Annotated[float, Ge(1.0), Le(50.0)] = 5.0
    park_offset_mm: Annotated[tuple[float, float], Ge(-100.0), Le(100.0)] = (0.0, -35.0)
    ik_spacing_mm: Annotated[float, Gt(0.0), Le(1.0)] = 0.05
    settle_s: Annotated[float, Ge(0.0), Le(5.0)] = 0.05
    targets_dir: str = ""
    scan: str = ""
    calibration_seed: int = 0
    ft_stale_s: Annotated[float, Gt(0.0), Le(0.1)] = 0.02
    faults: tuple[Any, ...] = ()  # tables parsed (and checked) into faults.Fault values

    def __post_init__(self) -> None:
        object.__setattr__(self, "faults", faults.parse_faults(self.faults))


class MaterialModel(Protocol):
    """What the rig needs of ``biomill_hardware.material.Workpiece`` (mm, N, {Specimen})."""

    def mill(self, p0_mm: FloatArray, p1_mm: FloatArray, radius_mm: float, spinning: bool) -> Any:
        """Sweep the burr p0 -> p1; the result carries the force (3,) N on the burr."""

    def probe(
        self, p_mm: FloatArray, radius_mm: float, compliance_mm_n: FloatArray | None = None
    ) -> FloatArray:
        """Force (3,) N on a still burr at ``p_mm`` (the unloaded position when the tool
        side's compliance (3, 3) mm/N is given: the material then solves the balance)."""


def _cut_force(result: Any) -> FloatArray:
    """The force (3,) N on the burr from a ``Workpiece.mill`` result (or a bare array)."""
    f = getattr(result, "force_n", result)
    out: FloatArray = np.asarray(f, dtype=np.float64).reshape(3)
    return out


class _Engine:
    """The physics of one rig: scene, servo, kinematics, material, spindle state, noise."""

    def __init__(
        self,
        config: MujocoConfig,
        truth: SpecimenTruth,
        material: MaterialModel,
        seed: int,
        extras: tuple[Extra, ...] = (),
    ) -> None:
        if config.control_dt_s < PHYSICS_DT_S or config.control_dt_s > 0.05:
            raise InputError("control_dt_s must lie in [0.001, 0.05] s")
        self.config = config
        self.truth = truth
        self.material = material
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6D6A]))
        self.scene = build_scene(extras)
        self.model, self.data = self.scene.model, self.scene.data
        self.kin = Kinematics()
        self.servo = Servo(self.model, self.data, TransmissionError.of_robot(self.kin.nq))
        self.nstep = max(1, round(config.control_dt_s / PHYSICS_DT_S))
        self.burr = self.model.site(BURR_SITE).id
        self.ft_site = self.model.site(FT_SITE).id
        self.drill = self.model.body(DRILL_BODY).id
        s_f = self.model.sensor("ft_force")
        s_t = self.model.sensor("ft_torque")
        self.f_adr = int(s_f.adr[0])
        self.t_adr = int(s_t.adr[0])
        pose = truth.pose.matrix
        self.r_sr = pose[:3, :3]  # {Specimen} -> {R} rotation
        self.t_sr = pose[:3, 3]
        self.z_clear_mm = float(np.max(truth.outer_z_mm)) + 0.01
        self.spinning = False
        self.force_r = np.zeros(3)
        self.torque_nmm = 0.0  # the spindle's load about the drill axis (drilling.py)
        self.surface_dirty = False
        self.closed = False
        # Start at the safe position above the workspace centre, at rest.
        safe = self.safe_point_mm(WORKSPACE_CENTRE_R_MM)
        self.q_cmd = self.kin.set_comfortable(safe / 1000.0)
        self.servo.hold(self.q_cmd)
        self.servo.run(200)
        self.bias = self._raw_ft()  # taring with the tool at rest, as a lab does
        # Cartesian compliance at the burr from the servo gains (mm/N), for contact balance.
        jac = self.kin.jacobian(self.q_cmd)[:3]
        self.compliance_mm_n: FloatArray = 1000.0 * jac @ np.diag(1.0 / self.servo.kp) @ jac.T
        self.moving: list[int] | None = None  # bodies a recording poses, found when asked
        self.last_wrench: Wrench | None = None
        self.last_wrench_time = -1.0
        # The F/T driver's buffer: time and raw reading of every control period (a ring).
        self.ft_buf = np.zeros((FT_BUFFER, 7))
        self.ft_count = 0
        # The robot controller's buffer, filled in the same period: the link angles, turned
        # into encoder readings and a burr position only when asked (the loop pays no FK).
        self.q_buf = np.zeros((FT_BUFFER, self.kin.nq))
        self.spin_buf = np.zeros(FT_BUFFER, dtype=np.bool_)  # the spindle, for recordings
        # The F/T driver's view: which periods brought a fresh reading, the newest one, and
        # the staleness it latched (kept, as a real driver's fault is, until reconnection).
        self.ft_ok = np.ones(FT_BUFFER, dtype=np.bool_)
        self.ft_last_t = float(self.data.time)
        self.ft_last_row = -1
        self.ft_fault: str | None = None
        self.hooks: list[Callable[[], None]] = []  # run every period: faults, the spindle
        # the F/T site relative to the burr centre, in the tool's axes (a rigid offset)
        self.site_in_tool = self.data.site_xmat[self.burr].reshape(3, 3).T @ (
            self.data.site_xpos[self.ft_site] - self.data.site_xpos[self.burr]
        )

    # ------------------------------------------------------------ geometry
    def burr_mm(self) -> FloatArray:
        out: FloatArray = np.array(self.data.site_xpos[self.burr]) * 1000.0
        return out

    def safe_point_mm(self, above: FloatArray) -> FloatArray:
        top = WORKSPACE_CENTRE_R_MM[2] + WORKSPACE_SIZE_MM[2] / 2.0
        return np.array([above[0], above[1], top + self.config.safe_clearance_mm])

    def park_point_mm(self) -> FloatArray:
        dx, dy = self.config.park_offset_mm
        centre = np.asarray(WORKSPACE_CENTRE_R_MM, dtype=np.float64)
        return self.safe_point_mm(centre + np.array([dx, dy, 0.0]))

    # ------------------------------------------------------------ stepping
    def _apply_force(self) -> None:
        f = self.force_r
        a = self.data.site_xpos[self.burr] - self.data.xipos[self.drill]
        x = self.data.xfrc_applied[self.drill]
        x[:3] = f
        x[3] = a[1] * f[2] - a[2] * f[1]  # moment of the burr force about the drill's CoM
        x[4] = a[2] * f[0] - a[0] * f[2]
        x[5] = a[0] * f[1] - a[1] * f[0]
        if self.torque_nmm:
            x[3:6] += -1e-3 * self.torque_nmm * self.data.site_xmat[self.burr].reshape(3, 3)[:, 2]

    def _interact(self, p0_r: FloatArray, p1_r: FloatArray) -> None:
        """Material response to the burr's sweep p0 -> p1 (mm, {R}); sets the burr force."""
        p0 = (p0_r - self.t_sr) @ self.r_sr
        p1 = (p1_r - self.t_sr) @ self.r_sr
        r_mm = BURR_RADIUS_M * 1000.0
        self.torque_nmm = 0.0
        if min(p0[2], p1[2]) - r_mm > self.z_clear_mm:
            self.force_r = np.zeros(3)
            return
        if self.spinning:
            cut = self.material.mill(p0, p1, r_mm, True)
            f_s = _cut_force(cut)
            self.torque_nmm = float(getattr(cut, "torque_nmm", 0.0))
            self.surface_dirty = True
        else:
            f_s = self._probe_equilibrium(p1, r_mm)
        if not math.isfinite(float(f_s[0] + f_s[1] + f_s[2])):  # a NaN or inf in any
            raise HardwareFault("material model returned a non-finite burr force")
        self.force_r = self.r_sr @ f_s

    def _probe_equilibrium(self, p_s: FloatArray, r_mm: float) -> FloatArray:
        """The probing force at the quasi-static balance of structure and arm ({Specimen}).

        p_free is where the burr would be had the held force been zero (the servo yields by
        C F); the material solves the balance with the arm's compliance C = J K^-1 J^T.
        """
        c_s = self.r_sr.T @ self.compliance_mm_n @ self.r_sr
        p_free = p_s - c_s @ (self.r_sr.T @ self.force_r)
        return _cut_force(self.material.probe(p_free, r_mm, c_s))

    def step(self, q_des: FloatArray, qd_des: FloatArray | None) -> None:
        """One control period: command, physics with the held burr force, interaction."""
        p0 = self.burr_mm()
        self.servo.command(q_des, qd_des)
        self._apply_force()
        self.servo.run(self.nstep)
        self._interact(p0, self.burr_mm())
        # the F/T driver's buffer (slice copies: np.r_ costs ~5 us, a tenth of the period)
        row = self.ft_buf[self.ft_count % FT_BUFFER]
        s = self.data.sensordata
        row[0] = self.data.time
        row[1:4] = s[self.f_adr : self.f_adr + 3]
        row[4:7] = s[self.t_adr : self.t_adr + 3]
        self.q_buf[self.ft_count % FT_BUFFER] = self.data.qpos[self.servo.qadr]
        self.spin_buf[self.ft_count % FT_BUFFER] = self.spinning
        i = self.ft_count % FT_BUFFER
        self.ft_ok[i] = True
        self.ft_count += 1
        try:
            for hook in self.hooks:
                hook()
        finally:
            self._watch_ft(i)

    def ft_lost(self) -> None:
        """The newest period's F/T packet never reached the driver (faults.py)."""
        self.ft_ok[(self.ft_count - 1) % FT_BUFFER] = False

    def _watch_ft(self, i: int) -> None:
        """The F/T driver's watch, every period (as the real rig's supervisor watches its
        sensor): the first staleness is latched; a read, a stream or a guarded move raises it."""
        if self.ft_ok[i]:
            self.ft_last_t, self.ft_last_row = float(self.ft_buf[i, 0]), i
        elif self.ft_fault is None:
            self.ft_fault = staleness(
                "F/T", float(self.data.time) - self.ft_last_t, self.config.ft_stale_s
            )

    def track(
        self,
        knots_mm: FloatArray,
        speed_mm_s: float,
        max_force_n: float = math.inf,
        stop_when: Callable[[], bool] | None = None,
    ) -> None:
        """Move the burr through ``knots_mm`` (K, 3) in {R} at ``speed_mm_s``; stop and raise
        ``HardwareFault`` where the tared F/T force first exceeds ``max_force_n``; stop and
        return (no settle: the caller acts at once) where ``stop_when()`` first holds."""
        cfg = self.config
        start = self.kin.burr_pose(self.q_cmd)[0] * 1000.0
        pts = np.vstack([start[None], knots_mm])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        keep = np.r_[True, seg > 1e-9]
        pts = pts[keep]
        if len(pts) >= 2:
            # IK knots: every path vertex plus points no more than ik_spacing_mm apart.
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            s_vert = np.r_[0.0, np.cumsum(seg)]
            s_knots = [np.array([0.0])]
            for i, length in enumerate(seg):
                n = max(1, int(np.ceil(length / cfg.ik_spacing_mm)))
                s_knots.append(s_vert[i] + length * np.arange(1, n + 1) / n)
            s_k = np.concatenate(s_knots)
            xyz = np.column_stack([np.interp(s_k, s_vert, pts[:, j]) for j in range(3)])
            q_knots = np.empty((len(s_k), self.kin.nq))
            q = self.q_cmd.copy()
            q_knots[0] = q
            for k in range(1, len(s_k)):
                target = xyz[k] / 1000.0
                for _ in range(3):
                    q, err = self.kin.ik_step(q, target)
                    if err < 1e-9:
                        break
                q_knots[k] = q
            p_end, _ = self.kin.burr_pose(q)
            if np.linalg.norm(p_end * 1000.0 - xyz[-1]) > 1e-3:
                raise HardwareFault(
                    f"IK cannot reach {np.round(xyz[-1], 3)} mm within the joint limits"
                )
            total = float(s_k[-1])
            n_ctl = max(1, int(np.ceil(total / (speed_mm_s * cfg.control_dt_s))))
            dt = cfg.control_dt_s
            s_t = np.minimum(speed_mm_s * dt * np.arange(1, n_ctl + 1), total)
            q_t = np.column_stack([np.interp(s_t, s_k, q_knots[:, j]) for j in range(self.kin.nq)])
            qd_t = np.gradient(q_t, dt, axis=0) if n_ctl > 1 else np.zeros_like(q_t)
            qd_t[-1] = 0.0
            for k in range(n_ctl):
                try:
                    self.step(q_t[k], qd_t[k])
                    if max_force_n < math.inf:
                        if self.ft_fault is not None:
                            raise HardwareFault(f"guarded move: {self.ft_fault}")
                        f = float(
                            np.linalg.norm(self.ft_buf[self.ft_last_row, 1:4] - self.bias[:3])
                        )
                        if f > max_force_n:
                            raise HardwareFault(
                                f"guarded move: force {f:.2f} N over the limit {max_force_n} N"
                            )
                    stop = stop_when is not None and stop_when()
                except HardwareFault:  # a guard or a device's fault: stop where it is
                    self.q_cmd = q_t[k].copy()
                    self.servo.command(self.q_cmd, None)
                    raise
                if stop:
                    self.q_cmd = q_t[k].copy()
                    self.servo.command(self.q_cmd, None)
                    return
            self.q_cmd = q_t[-1].copy()
        n_settle = round(cfg.settle_s / cfg.control_dt_s)
        for _ in range(n_settle):
            self.step(self.q_cmd, None)

    # ------------------------------------------------------------ sensing
    def _raw_ft(self) -> FloatArray:
        s = self.data.sensordata
        out: FloatArray = np.r_[s[self.f_adr : self.f_adr + 3], s[self.t_adr : self.t_adr + 3]]
        return out

    def wrench(self) -> Wrench:
        """The tared reading as the force and moment the environment exerts on the tool,
        in {Tool} axes, moment about the burr centre (N, N mm), with sensor noise."""
        now = float(self.data.time)
        if self.last_wrench is not None and now == self.last_wrench_time:
            return self.last_wrench
        if self.ft_fault is not None:
            raise HardwareFault(self.ft_fault)
        if self.ft_count and not self.ft_ok[(self.ft_count - 1) % FT_BUFFER]:
            # this period's packet was lost: the driver still holds the last fresh one
            w = self._wrenches(self.ft_buf[[self.ft_last_row]])[0]
            self.last_wrench, self.last_wrench_time = w, now
            return w
        raw = self._raw_ft()
        if not np.all(np.isfinite(raw)):
            raise HardwareFault("F/T stream: NaN in the reading")
        # MuJoCo's force/torque sensors give what the carriage exerts on the drill, in the
        # site frame, about the site. At rest that is minus the external load (after tare).
        f = -(raw[:3] - self.bias[:3])
        m_site = -(raw[3:] - self.bias[3:]) * 1000.0  # N m -> N mm
        # Site -> burr centre in the tool frame (both share axes): r = p_site - p_burr.
        site_in_tool = self.data.site_xmat[self.burr].reshape(3, 3).T @ (
            self.data.site_xpos[self.ft_site] - self.data.site_xpos[self.burr]
        )
        m_burr = m_site + np.cross(site_in_tool * 1000.0, f)
        # The world model's F/T noise (ATI Nano17 resolution; docs/sim-world.md).
        noise_f, noise_m = ft_noise(self.rng)
        f = f + noise_f
        m_burr = m_burr + noise_m
        w = Wrench(f, m_burr, now)
        self.last_wrench, self.last_wrench_time = w, now
        return w

    def _buffered_after(self, since_s: float) -> IntArray:
        """Ring-buffer rows of the control periods after ``since_s``, oldest first."""
        n = min(self.ft_count, FT_BUFFER)
        order: IntArray = np.arange(self.ft_count - n, self.ft_count) % FT_BUFFER
        out: IntArray = order[self.ft_buf[order, 0] > since_s + 1e-12]
        return out

    def stream(self, since_s: float) -> list[Wrench]:
        """The fresh buffered readings after ``since_s``, converted as ``wrench`` does (the
        site-to-burr offset is rigid, so the moment transfer needs no stored pose). Raises on
        the latched staleness and where the ring has overwritten readings after ``since_s``."""
        if self.ft_fault is not None:
            raise HardwareFault(f"F/T stream: {self.ft_fault}")
        if self.ft_count > FT_BUFFER:
            oldest = float(self.ft_buf[self.ft_count % FT_BUFFER, 0])
            if oldest > since_s + self.config.control_dt_s + 1e-9:
                raise HardwareFault(
                    f"F/T stream: the readings from t = {since_s:.3f} s to {oldest:.3f} s "
                    f"were overwritten (the driver keeps the last {FT_BUFFER})"
                )
        order = self._buffered_after(since_s)
        return self._wrenches(self.ft_buf[order[self.ft_ok[order]]])

    def _wrenches(self, rows: FloatArray) -> list[Wrench]:
        if not np.all(np.isfinite(rows)):
            raise HardwareFault("F/T stream: NaN in the buffered readings")
        f = -(rows[:, 1:4] - self.bias[:3])
        m = -(rows[:, 4:7] - self.bias[3:]) * 1000.0 + np.cross(self.site_in_tool * 1000.0, f)
        out = []
        for t, fi, mi in zip(rows[:, 0], f, m, strict=True):
            noise_f, noise_m = ft_noise(self.rng)
            out.append(Wrench(fi + noise_f, mi + noise_m, float(t)))
        return out

    def tip_stream(self, since_s: float) -> TipTrace:
        """The buffered burr positions after ``since_s`` from the encoders' angles."""
        order = self._buffered_after(since_s)
        # the gears' inverse on every row at once (the same elementwise floats as row by row;
        # row by row it was most of a pass's trace)
        q = self.servo.te.motor(self.q_buf[order])
        xyz = np.array([self.kin.burr_pose(qi)[0] * 1000.0 for qi in q]).reshape(-1, 3)
        return TipTrace(self.ft_buf[order, 0].copy(), Points(R, xyz))

    def trace(self, since_s: float, period_s: float) -> RigTrace:
        """The buffered periods after ``since_s``, one every ``period_s``, for a recording:
        tared F/T without noise (no draw from the run's generator), encoder poses."""
        order = self._buffered_after(since_s)
        step = max(1, round(period_s / self.config.control_dt_s))
        order = order[::step]
        rows = self.ft_buf[order]
        f = -(rows[:, 1:4] - self.bias[:3])
        m = -(rows[:, 4:7] - self.bias[3:]) * 1000.0 + np.cross(self.site_in_tool * 1000.0, f)
        if self.moving is None:
            self.moving = visual.moving_bodies(self.model)
        q = self.servo.te.motor(self.q_buf[order])
        body_r, tool_r = visual.pose_samples(self.model, self.servo.qadr, q, self.moving, self.burr)
        t = rows[:, 0].copy()
        bodies = {
            self.model.body(b).name: PoseTrack(Link, R, t, body_r[:, j])
            for j, b in enumerate(self.moving)
        }
        return RigTrace(t, f, m, self.spin_buf[order], PoseTrack(Tool, R, t, tool_r), bodies)


_HIDDEN: weakref.WeakKeyDictionary[MujocoRig, _Engine] = weakref.WeakKeyDictionary()


class MujocoArm(Arm):
    def __init__(self, engine: _Engine) -> None:
        self._engine = engine

    def tip(self) -> Points[R]:
        return Points(R, self.pose().matrix[:3, 3][None])

    def pose(self) -> Transform[Tool, R]:
        """From the joint encoders, as a robot controller reports it: it includes the servo's
        yielding but not the gears' transmission error (``Servo.encoder_q``)."""
        e = self._engine
        p, rot = e.kin.burr_pose(e.servo.encoder_q)
        m = np.eye(4)
        m[:3, :3] = rot
        m[:3, 3] = p * 1000.0
        return Transform(Tool, R, m)

    def follow(
        self,
        path: Points[R],
        speed_mm_s: float,
        max_force_n: float = math.inf,
        stop_when: Callable[[], bool] | None = None,
    ) -> None:
        e = self._engine
        if e.closed:
            raise HardwareFault("the rig is closed")
        if path.frame is not R:
            raise InputError(f"follow: path must be in {{R}}, got {{{path.frame.symbol}}}")
        if not (0.0 < speed_mm_s <= e.config.max_speed_mm_s) or not np.isfinite(speed_mm_s):
            raise InputError(
                f"follow: speed must lie in (0, {e.config.max_speed_mm_s}] mm/s, got {speed_mm_s}"
            )
        xyz = np.asarray(path.xyz, dtype=np.float64)
        if len(xyz) == 0:
            return
        if not np.all(np.isfinite(xyz)):
            raise InputError("follow: path has non-finite points")
        if not max_force_n > 0.0:
            raise InputError(f"follow: max_force_n must be > 0, got {max_force_n}")
        e.track(xyz, float(speed_mm_s), float(max_force_n), stop_when)

    def step_through(
        self, path: Points[R], speed_mm_s: float, axis: FloatArray, stop_above_n: float
    ) -> tuple[FloatArray, FloatArray]:
        """A guarded move in steps, as a robot controller runs a move-until-contact: to each
        point of ``path`` in turn (each a whole ``follow``, its settle included), then the
        F/T force along the unit ``axis`` in {R}; stops after the first reading above
        ``stop_above_n``. Returns the readings (N) and their rig times (s). Motion, readings
        and noise draws are those of ``follow`` then ``read`` at each point, bit for bit
        (``plugins/probing.py`` uses it; tests/test_perception.py checks it), without the
        plugin's round trip (a ``Transform`` and a ``Wrench`` built per step)."""
        e = self._engine
        forces, times = [], []
        for p in np.asarray(path.xyz, dtype=np.float64):
            self.follow(Points(R, p[None]), speed_mm_s)
            w = e.wrench()
            # the force in {R} as ``pose().matrix`` rotates it (the same 4 x 4 layout)
            m = np.eye(4)
            m[:3, :3] = e.kin.burr_pose(e.servo.encoder_q)[1]
            f = float((m[:3, :3] @ w.force_n) @ axis)
            forces.append(f)
            times.append(float(e.data.time))
            if f > stop_above_n:
                break
        return np.array(forces), np.array(times)

    def retract(self) -> None:
        """Back out along the drill axis, up to the safe height, then aside to the park
        point, out of the microscope's view (a lab images the specimen without the tool)."""
        e = self._engine
        if e.closed:
            raise HardwareFault("the rig is closed")
        tip = e.kin.burr_pose(e.q_cmd)[0] * 1000.0
        safe = e.safe_point_mm(tip)
        park = e.park_point_mm()
        if np.linalg.norm(tip - park) < 1e-3:
            return
        knots = []
        if tip[2] < safe[2]:
            back = tip - TOOL_ROTATION_R[:, 2] * 1.0
            knots += [back, np.array([back[0], back[1], max(back[2], safe[2])])]
        knots.append(park)
        e.track(np.array(knots), e.config.retract_speed_mm_s)

    def stream(self, since_s: float) -> TipTrace:
        return self._engine.tip_stream(since_s)


class MujocoForceTorque(ForceTorqueSensor):
    def __init__(self, engine: _Engine) -> None:
        self._engine = engine

    def read(self) -> Wrench:
        return self._engine.wrench()

    def stream(self, since_s: float) -> list[Wrench]:
        return self._engine.stream(since_s)


class MujocoCamera(StereoCamera):
    """The microscope part's rendered cameras; the calibration is the lab's, never the truth."""

    def __init__(self, engine: _Engine, handles: Any, calibration_seed: int) -> None:
        self._engine = engine
        self._handles = handles
        self._calibration_seed = calibration_seed
        self._calibration: StereoCalibration | None = None

    def capture(self) -> StereoPair:
        from biomill_hardware.mujoco import microscope

        e = self._engine
        if self._handles is None:
            raise HardwareFault("this scene has no microscope")
        if e.surface_dirty:
            top = getattr(e.material, "top_z_mm", None)
            if top is not None:
                microscope.update_surface(e.model, self._handles, np.asarray(top), e.truth)
            e.surface_dirty = False
        mujoco.mj_forward(e.model, e.data)
        pair: StereoPair = microscope.render_pair(e.model, e.data, self._handles, e.rng)
        return pair

    def calibration(self) -> StereoCalibration:
        from biomill_hardware.mujoco import microscope

        if self._calibration is None:
            self._calibration = microscope.lab_calibration(self._calibration_seed)
        return self._calibration


class MujocoSpindle(Spindle):
    def __init__(self, engine: _Engine) -> None:
        self._engine = engine

    def set_running(self, on: bool) -> None:
        self._engine.spinning = bool(on)

    @property
    def running(self) -> bool:
        return self._engine.spinning


class MujocoRig(Rig, Telemetry):
    """One specimen in the MuJoCo world. Build it through ``MujocoBackend.connect``.

    ``material`` and ``microscope`` are injectable for tests; by default the world part's
    ``Workpiece(truth)`` and the microscope part's cameras are used.
    """

    def __init__(
        self,
        config: MujocoConfig,
        truth: SpecimenTruth,
        seed: int,
        *,
        material: MaterialModel | None = None,
        microscope: bool = True,
    ) -> None:
        if material is None:
            # the cochlea is drilled along an axis (its cap's mechanics, drilling.py)
            material = (
                DrillingWorkpiece(truth, control_dt_s=config.control_dt_s)
                if truth.kind == "cochlea"
                else Workpiece(truth)
            )
        handles_box: list[Any] = []
        # the rig's objective and the specimen's holder: contact-free, unrendered geoms
        # (fixtures.py), so the physics and the images are those of a scene without them
        fixture_set = fixtures(truth.kind)
        extras: tuple[Extra, ...] = (lambda spec: add_fixtures(spec, fixture_set),)
        if microscope:
            from biomill_hardware.mujoco import microscope as mscs

            def add(spec: mujoco.MjSpec) -> Any:
                h = mscs.add_microscope(spec, truth)
                handles_box.append(h)
                return h

            extras = (*extras, add)
        engine = _Engine(config, truth, material, seed, extras)
        handles = handles_box[0] if handles_box else None
        self._arm = MujocoArm(engine)
        self._ft = MujocoForceTorque(engine)
        motor = SpindleMotor(engine)
        engine.hooks.append(motor.period)  # the stall the spindle's controller senses
        camera = faults.install(
            engine,
            MujocoCamera(engine, handles, config.calibration_seed),
            motor,
            config.faults,
            seed,
        )
        # every pair checked as a driver does: black, one frame twice, frozen
        self._camera = CheckedCamera(camera, self.now_s)
        self._spindle = MujocoSpindle(engine)
        self._engine = engine
        self._handles = handles
        _HIDDEN[self] = engine

    @property
    def arm(self) -> Arm:
        return self._arm

    @property
    def force_torque(self) -> ForceTorqueSensor:
        return self._ft

    @property
    def camera(self) -> StereoCamera:
        return self._camera

    @property
    def spindle(self) -> Spindle:
        return self._spindle

    def now_s(self) -> float:
        return float(self._engine.data.time)

    def geometry(self) -> tuple[BodyGeometry, ...]:
        return visual.geometry(self._engine.model, self._engine.data)

    def trace(self, since_s: float, period_s: float) -> RigTrace:
        return self._engine.trace(since_s, period_s)

    def close(self) -> None:
        e = self._engine
        if e.closed:
            return
        e.spinning = False
        e.closed = True
        if self._handles is not None and hasattr(self._handles, "close"):
            self._handles.close()


class MujocoBackend(Backend, Evaluator):
    """The simulated rig: ``connect`` draws a specimen from the seed and builds its world."""

    def __init__(self, config: MujocoConfig) -> None:
        self.config = config

    def evaluate(self, rig: Rig, plan: MillingPlan | None) -> dict[str, Any]:
        """The outcome from the hidden truth: the flap inside the planned surface path."""
        engine = _engine_of(rig)
        if plan is None:
            contour_xy = np.zeros((0, 2))
        else:
            p_s = (plan.surface_path.points.xyz - engine.t_sr) @ engine.r_sr
            contour_xy = p_s[:, :2]
        if len(contour_xy) < 3:
            return {"outcome": "incomplete", "reason": "no milling plan was made"}
        if not isinstance(engine.material, Workpiece):
            raise InputError("this rig's material is a stand-in and cannot be evaluated")
        ev = engine.material.evaluate(contour_xy, sim_time_s=float(engine.data.time))
        return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in asdict(ev).items()}

    def record_truth(self, rig: Rig, recorder: Recorder) -> None:
        """The truth beside the estimates: the microscope's true T_{Mi->R}, the specimen's
        pose T_{Spec->R} and its outer surface, the burr where it really is."""
        engine = _engine_of(rig)
        truth = engine.truth
        if rig._handles is not None:  # type: ignore[attr-defined]
            recorder.frame("truth/mi", true_mi_to_r(rig))
        recorder.frame("truth/specimen", truth.pose)
        # the outer surface as milled so far, coloured by the share of the shell removed
        x, y = truth.grid.axes()
        stride = max(1, round(0.1 / truth.grid.cell_mm))  # 0.1 mm: a groove is ~1 mm wide
        top = np.asarray(getattr(engine.material, "top_z_mm", truth.outer_z_mm))
        sl = (slice(None, None, stride), slice(None, None, stride))
        xx, yy = np.meshgrid(x[sl[1]], y[sl[0]])
        full = (truth.outer_z_mm - truth.inner_z_mm)[sl]
        removed = (truth.outer_z_mm - top)[sl] / np.maximum(full, 1e-6)
        xyz = np.column_stack([xx.ravel(), yy.ravel(), top[sl].ravel()])
        recorder.points(
            "truth/specimen/outer", Points(Specimen, xyz), values=removed.ravel().tolist()
        )
        recorder.points("truth/burr", true_burr(rig))

    def connect(self, specimen: str, seed: int) -> Rig:
        if specimen not in SPECIMENS:
            raise InputError(f"unknown specimen {specimen!r}; valid: {', '.join(SPECIMENS)}")
        targets = Path(self.config.targets_dir) if self.config.targets_dir else None
        centre = (float(c) for c in WORKSPACE_CENTRE_R_MM)
        truth = make_specimen(
            specimen,  # type: ignore[arg-type]
            seed,
            targets_dir=targets,
            scan=self.config.scan or None,
            holder_r_mm=tuple(centre),  # type: ignore[arg-type]
        )
        return MujocoRig(self.config, truth, seed)


# ---------------------------------------------------------------- for evaluators only


def _engine_of(rig: Rig) -> _Engine:
    engine = _HIDDEN.get(rig) if isinstance(rig, MujocoRig) else None
    if engine is None:
        raise InputError("not a MuJoCo rig")
    return engine


def truth_of(rig: Rig) -> SpecimenTruth:
    """The specimen's hidden truth (evaluators and physics only; never give it to a plugin)."""
    return _engine_of(rig).truth


def true_burr(rig: Rig) -> Points[R]:
    """Where the burr centre really is: ``Arm.tip()`` plus the gears' transmission error that
    the encoders do not see (docs/sim-robot.md); evaluators only."""
    return Points(R, _engine_of(rig).burr_mm()[None])


def workpiece_of(rig: Rig) -> Any:
    """The material state (removal so far, outcome evaluation); evaluators only."""
    return _engine_of(rig).material


def true_mi_to_r(rig: Rig) -> Transform[Mi, R]:
    """The true T_{Mi->R} of the rig's microscope (from the microscope part); evaluators only."""
    from biomill_hardware.mujoco import microscope

    handles = rig._handles if isinstance(rig, MujocoRig) else None
    if handles is None:
        raise InputError("this rig has no microscope")
    model = microscope.true_camera_model(handles)
    if model.mi_to_r is None:
        raise InputError("the microscope is not mounted")
    return model.mi_to_r


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            Backend,
            "mujoco",
            MujocoBackend,
            MujocoConfig,
            "MuJoCo world: 8-DoF arm, F/T sensor, stereo microscope, material model.",
        )
    ]
