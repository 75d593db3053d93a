"""The milling arm's kinematics and servo, from the one MJCF file ``arm.xml``.

Pinocchio builds its model from the same file MuJoCo loads (``pinocchio.buildModelFromMJCF``),
so the two cannot drift apart; a test checks that their forward kinematics agree to 1e-9.
Everything here is SI (metres, radians); the backend converts to the kernel's millimetres.

* ``Kinematics``: forward kinematics of the burr centre and damped-least-squares differential
  IK (Nakamura & Hanafusa 1986; Wampler 1986) for a fixed drill orientation, with joint
  limits respected by clamping and a null-space pull to a comfortable posture (Liegeois 1977).
* ``TransmissionError``: the strain-wave gears' transmission error, the arm's own position
  error: the link angle is the motor-side angle plus a small periodic error, and the joint
  encoders (motor side) do not see it.
* ``Servo``: the joint-space position servo. MuJoCo's position actuators (PD, gains in
  ``arm.xml``) run at the 1 kHz physics rate inside ``mujoco.mj_step(m, d, n)``; the commanded
  joint position carries the velocity feed-forward kv/kp * qdot_des, so the PD acts on both
  position and velocity error as a real joint position controller does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

from biomill_core.arrays import FloatArray
from biomill_core.errors import HardwareFault

ARM_XML: Path = Path(__file__).with_name("arm.xml")
BURR_SITE = "burr"
FT_SITE = "ft_site"
DRILL_BODY = "drill"
BURR_RADIUS_M = 0.0005
"""r_d = 0.5 mm, the paper's default burr radius."""

DRILL_TILT_DEG = 45.0
"""The drill axis leans this far from the vertical (about {R}'s y axis), so that the handpiece
clears both microscope cameras, which look straight down from 120 mm: a vertical 20 mm
handpiece over the burr would block both lines of sight and stand where the cameras are."""

TOOL_ROTATION_R: FloatArray = np.array(
    Rotation.from_euler("y", DRILL_TILT_DEG, degrees=True).as_matrix() @ np.diag([1.0, -1.0, -1.0])
)
"""The fixed orientation of {Tool} in {R}: the drill axis (tool z, out of the tool) points
down, -z of {R}, tilted by ``DRILL_TILT_DEG`` towards the robot base: z_tool = (-0.71, 0, -0.71)."""

READY_Q: FloatArray = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.0])
"""Franka's 'ready' posture (franka_ros / libfranka examples), feed axis centred."""

PHYSICS_DT_S = 0.001
"""1 kHz physics, the rate of the Panda's joint-level control loop (libfranka: 1 kHz)."""

GEAR_RATIO = 100.0
"""Strain-wave (harmonic drive) reduction of each hinge: 50-160 in Harmonic Drive's CSF/CSG
series, 100 typical of light arms of the VS-050 and Panda class (**modelling choice**)."""

TRANSMISSION_ERROR_RAD = 1.2e-4
"""Amplitude of each hinge's transmission error (rad at the output). Harmonic Drive's
catalogues bound the transmission accuracy (peak-to-peak over an output turn) at about
1-1.5 arc-minutes, i.e. an amplitude of at most ~1.5-2e-4 rad; the value here is the one number
fitted to Table IV's point-wise depth RMSE (``scripts/calibrate_line_load.py``, eggs
1000-1005), inside that bound. Details and the fit: docs/sim-world.md section 4."""

ROBOT_SEED = 0x5E050
"""The one simulated robot's gears: the phases of its transmission errors are fixed for every
rig, as one lab's robot is the same across specimens."""


@dataclass(frozen=True)
class IKSettings:
    """Damped least squares with joint-limit clamping and a null-space posture pull.

    ``damping``: lambda in dq = J^T (J J^T + lambda^2 I)^-1 e (m-rad mixed units; small,
    the workspace keeps the arm far from singularities). ``null_gain``: fraction of the
    distance to the comfortable posture removed per iteration in J's null space.
    ``limit_margin_rad``: clamping keeps this far inside every hinge's published range
    (the feed axis keeps ``limit_margin_m``). ``feed_weight``: the weight W of the prismatic
    feed in the weighted pseudo-inverse, (1 / 0.15 m)^2, so a millimetre of feed costs what a
    hinge with a 0.15 m lever pays for the same tip motion.
    """

    damping: float = 1e-4
    null_gain: float = 0.05
    limit_margin_rad: float = 0.05
    limit_margin_m: float = 0.0002
    feed_weight: float = 44.0
    max_iters: int = 100
    tol_m: float = 1e-9


class Kinematics:
    """Pinocchio model of ``arm.xml``: burr-centre FK, Jacobian and differential IK."""

    def __init__(self, xml_path: Path = ARM_XML, settings: IKSettings | None = None) -> None:
        self.settings = settings or IKSettings()
        self.model = pin.buildModelFromMJCF(str(xml_path))
        self.data = self.model.createData()
        self.nq: int = int(self.model.nq)
        self.burr_frame: int = int(self.model.getFrameId(BURR_SITE))
        lo = np.array(self.model.lowerPositionLimit, dtype=np.float64)
        hi = np.array(self.model.upperPositionLimit, dtype=np.float64)
        self.lower: FloatArray = lo
        self.upper: FloatArray = hi
        margin = np.full(self.nq, self.settings.limit_margin_rad)
        margin[-1] = self.settings.limit_margin_m
        self._lo_safe = lo + margin
        self._hi_safe = hi - margin
        self.comfortable_q: FloatArray = READY_Q.copy()
        w = np.ones(self.nq)
        w[-1] = self.settings.feed_weight
        self._w_inv: FloatArray = 1.0 / w
        self._diag6 = np.diag_indices(6)

    def burr_pose(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Burr centre (3,) m and the tool rotation (3, 3) in {R} at joint positions ``q``."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=np.float64))
        placement = self.data.oMf[self.burr_frame]
        return np.array(placement.translation), np.array(placement.rotation)

    def jacobian(self, q: FloatArray) -> FloatArray:
        """(6, nq) burr-frame Jacobian, linear rows first, in {R}-aligned axes."""
        jac: FloatArray = np.array(
            pin.computeFrameJacobian(
                self.model, self.data, q, self.burr_frame, pin.LOCAL_WORLD_ALIGNED
            )
        )
        return jac

    def within_limits(self, q: FloatArray) -> bool:
        return bool(np.all(q >= self.lower) and np.all(q <= self.upper))

    def ik_step(
        self,
        q: FloatArray,
        target_m: FloatArray,
        rotation: FloatArray = TOOL_ROTATION_R,
        locked: tuple[int, ...] = (),
    ) -> tuple[FloatArray, float]:
        """One weighted DLS iteration towards the burr at ``target_m`` with tool ``rotation``.

        dq = W^-1 J^T (J W^-1 J^T + lambda^2 I)^-1 e + (I - J^+ J) k0 (q_comf - q).
        A joint whose step would leave its (margin-shrunk) range is saturated at the bound
        and its column removed, and the rest re-solved for the remaining error (the clamping
        loop of Baerlocher & Boulic 2004), so limits hold without stalling the task.
        Joints in ``locked`` do not move. Returns the new joint positions and the pose
        error's norm before the step.
        """
        s = self.settings
        q_base = np.array(q, dtype=np.float64)
        # computeFrameJacobian also places the frame (data.oMf), so one call gives both
        jac: FloatArray = np.asarray(
            pin.computeFrameJacobian(
                self.model, self.data, q_base, self.burr_frame, pin.LOCAL_WORLD_ALIGNED
            )
        )
        placement = self.data.oMf[self.burr_frame]
        err = np.empty(6)
        err[:3] = target_m - placement.translation
        err[3:] = pin.log3(rotation @ placement.rotation.T)
        e_rem = err.copy()
        active = np.ones(self.nq, dtype=bool)
        if locked:
            active[list(locked)] = False
        all_active = not locked  # the common case: masking by all-ones is skipped (exact)
        q_try = q_base
        rhs = np.empty((6, 2))
        for _ in range(self.nq + 1):
            ja = jac if all_active else jac * active
            jw = ja * self._w_inv
            a = jw @ ja.T
            a[self._diag6] += s.damping**2
            pull = s.null_gain * (self.comfortable_q - q_base)
            if not all_active:
                pull *= active
            # one factorisation for both right-hand sides: the task error and the pull's
            # task-space image (removed so the pull acts in J's null space only)
            rhs[:, 0] = e_rem
            rhs[:, 1] = ja @ pull
            sol = np.linalg.solve(a, rhs)
            dq = jw.T @ (sol[:, 0] - sol[:, 1]) + pull
            q_try = q_base + dq
            bad = active & ((q_try < self._lo_safe) | (q_try > self._hi_safe))
            if not bad.any():
                break
            bound = np.clip(q_try[bad], self._lo_safe[bad], self._hi_safe[bad])
            e_rem = e_rem - jac[:, bad] @ (bound - q_base[bad])
            q_base = q_base.copy()
            q_base[bad] = bound
            active &= ~bad
            all_active = False
        q_new: FloatArray = np.minimum(np.maximum(q_try, self._lo_safe), self._hi_safe)
        return q_new, math.sqrt(float(err @ err))

    def solve(
        self,
        target_m: FloatArray,
        q0: FloatArray,
        rotation: FloatArray = TOOL_ROTATION_R,
        iters: int | None = None,
        locked: tuple[int, ...] = (),
    ) -> FloatArray:
        """Iterate ``ik_step`` from ``q0`` until the position error is below ``tol_m``.

        Raises ``HardwareFault`` when the target is out of reach within the joint limits.
        """
        q = np.array(q0, dtype=np.float64)
        n = iters or self.settings.max_iters
        for _ in range(n):
            q, _ = self.ik_step(q, target_m, rotation, locked)
            p, rot = self.burr_pose(q)
            e_pos = float(np.linalg.norm(target_m - p))
            e_rot = float(np.linalg.norm(pin.log3(rotation @ rot.T)))
            if e_pos < self.settings.tol_m and e_rot < 1e-8:
                return q
        if e_pos > 1e-6 or e_rot > 1e-5:
            raise HardwareFault(
                f"IK: burr target {np.round(target_m * 1e3, 3)} mm is out of reach "
                f"(residual {e_pos * 1e3:.4f} mm, {np.degrees(e_rot):.4f} deg)"
            )
        return q

    def set_comfortable(self, target_m: FloatArray) -> FloatArray:
        """Make the posture reaching ``target_m`` from the ready pose the null-space goal.

        The feed axis is held at the centre of its stroke, so the arm keeps +-5 mm of feed.
        """
        self.comfortable_q = READY_Q.copy()
        q = self.solve(target_m, READY_Q, iters=400, locked=(self.nq - 1,))
        self.comfortable_q = q.copy()
        return q


@dataclass(frozen=True)
class TransmissionError:
    """delta(q) = a sin(2 N q + phi) per hinge: the dominant strain-wave gear error, twice per
    wave-generator (motor) turn, N the reduction (Tuttle & Seering 1996; Ghorbel et al. 1998).
    ``link(q_m) = q_m + delta(q_m)`` is where the link is when the motor side is at ``q_m``;
    ``motor(q_l)`` inverts it (|d delta / dq| = 2 N a << 1, so a fixed point converges)."""

    amplitude_rad: FloatArray
    phase_rad: FloatArray
    ratio: float = GEAR_RATIO

    @classmethod
    def of_robot(cls, nq: int) -> TransmissionError:
        """The simulated robot's gears (``TRANSMISSION_ERROR_RAD`` read at call time, so the
        calibration script can try values)."""
        rng = np.random.default_rng(ROBOT_SEED)
        a = np.full(nq, TRANSMISSION_ERROR_RAD)
        a[-1] = 0.0  # the prismatic feed: a ball screw's lead error over 10 mm is ~1 um
        return cls(a, rng.uniform(0.0, 2.0 * math.pi, nq))

    def delta(self, q: FloatArray) -> FloatArray:
        out: FloatArray = self.amplitude_rad * np.sin(2.0 * self.ratio * q + self.phase_rad)
        return out

    def link(self, q_motor: FloatArray) -> FloatArray:
        return q_motor + self.delta(q_motor)

    def motor(self, q_link: FloatArray) -> FloatArray:
        q = q_link - self.delta(q_link)
        for _ in range(3):
            q = q_link - self.delta(q)
        return q


def _unobserved_stages(model: mujoco.MjModel) -> int:
    """MuJoCo disable flags for stages that cannot change the dynamics of ``model``: the
    sensor stage when every sensor is memoryless (no delay, interval, history or plugin: its
    output is a pure function of the state, and MuJoCo never feeds it back), and the
    collision stage when no geom pair can collide (every contype & conaffinity is 0, no
    explicit pairs, no flex) so it could only ever find zero contacts."""
    flags = 0
    stateless = (
        model.nsensor > 0
        and model.nplugin == 0
        and not np.any(model.sensor_delay)
        and not np.any(model.sensor_interval)
        and not np.any(model.sensor_history)
    )
    if stateless:
        flags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    ct = int(np.bitwise_or.reduce(model.geom_contype)) if model.ngeom else 0
    ca = int(np.bitwise_or.reduce(model.geom_conaffinity)) if model.ngeom else 0
    if model.npair == 0 and model.nflex == 0 and (ct & ca) == 0:
        flags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    return flags


ARM_JOINTS: tuple[str, ...] = (*(f"joint{i}" for i in range(1, 8)), "feed")
ARM_ACTUATORS: tuple[str, ...] = (*(f"servo{i}" for i in range(1, 8)), "servo_feed")


class Servo:
    """Joint position servo on a compiled MuJoCo model holding the arm (from ``arm.xml``).

    Joints and actuators are looked up by name, so a scene may add other bodies.
    ``command(q_des, qd_des)`` sets the position actuators' targets; ``run(n)`` advances the
    physics ``n`` steps of 1 ms in one C call (Python stays out of the 1 kHz loop).
    Joint positions given and read (``q_des``, ``hold``, ``encoder_q``) are the motor-side
    (encoder) angles; ``te`` maps them to the link angles the physics integrates (``q``).
    """

    def __init__(
        self, model: mujoco.MjModel, data: mujoco.MjData, te: TransmissionError | None = None
    ) -> None:
        self.model = model
        self.data = data
        jid = [model.joint(n).id for n in ARM_JOINTS]
        aid = np.array([model.actuator(n).id for n in ARM_ACTUATORS])
        self.qadr = np.array(model.jnt_qposadr[jid], dtype=np.intp)
        self.vadr = np.array(model.jnt_dofadr[jid], dtype=np.intp)
        self.aid = aid
        self.nq = len(ARM_JOINTS)
        self.kp: FloatArray = np.array(model.actuator_gainprm[aid, 0], dtype=np.float64)
        self.kv: FloatArray = -np.array(model.actuator_biasprm[aid, 2], dtype=np.float64)
        self._ctrl_lo = np.array(model.actuator_ctrlrange[aid, 0], dtype=np.float64)
        self._ctrl_hi = np.array(model.actuator_ctrlrange[aid, 1], dtype=np.float64)
        if abs(model.opt.timestep - PHYSICS_DT_S) > 1e-12:
            raise HardwareFault(f"physics must run at 1 kHz, model has dt={model.opt.timestep}")
        self._ff: FloatArray = self.kv / self.kp
        self.te = te or TransmissionError(np.zeros(self.nq), np.zeros(self.nq))
        self._inner_flags = _unobserved_stages(model)

    def _step_inner(self, nstep: int) -> None:
        opt = self.model.opt
        flags = int(opt.disableflags)
        opt.disableflags = flags | self._inner_flags
        try:
            mujoco.mj_step(self.model, self.data, nstep)
        finally:
            opt.disableflags = flags

    def hold(self, q: FloatArray) -> None:
        """Place the arm at rest with its encoders at ``q`` and command it to stay there."""
        q_link = self.te.link(q)
        self.data.qpos[self.qadr] = q_link
        self.data.qvel[self.vadr] = 0.0
        self.data.ctrl[self.aid] = q_link
        mujoco.mj_forward(self.model, self.data)

    def command(self, q_des: FloatArray, qd_des: FloatArray | None = None) -> None:
        """Target encoder angles ``q_des``; with ``qd_des`` the target carries the
        feed-forward kv/kp*qd."""
        q_link = self.te.link(q_des)
        target = q_link if qd_des is None else q_link + self._ff * qd_des
        self.data.ctrl[self.aid] = np.minimum(np.maximum(target, self._ctrl_lo), self._ctrl_hi)

    def run(self, nstep: int) -> None:
        """Advance ``nstep`` physics steps. Only the last step's sensor reading is ever read,
        so the steps before it skip the stages nothing observes (``_unobserved_stages``); the
        trajectory is bit-for-bit that of plain ``mj_step(m, d, nstep)``."""
        if nstep > 1 and self._inner_flags:
            self._step_inner(nstep - 1)
            mujoco.mj_step(self.model, self.data, 1)
        else:
            mujoco.mj_step(self.model, self.data, nstep)
        if not math.isfinite(float(self.data.qpos.sum())):  # a NaN or inf anywhere
            raise HardwareFault("physics diverged: non-finite joint positions")

    @property
    def q(self) -> FloatArray:
        """The link angles (physics; what a link-side encoder would read)."""
        out: FloatArray = np.array(self.data.qpos[self.qadr])
        return out

    @property
    def encoder_q(self) -> FloatArray:
        """The motor-side encoders' reading: the link angles without the gears' error."""
        return self.te.motor(self.q)
