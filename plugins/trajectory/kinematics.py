"""The arm's forward kinematics written symbolically in CasADi from the Pinocchio model.

``pinocchio.casadi`` is absent from the PyPI wheel of ``pin``, so the chain is rebuilt here
from the model's own numbers: for every joint its placement in the parent joint's frame
(``model.jointPlacements``) and its motion (a rotation about, or a translation along, the
joint's axis), and for every frame its placement on its parent joint. Pinocchio reads the
same ``arm.xml`` MuJoCo simulates, so the three cannot drift apart; a test checks the CasADi
chain against Pinocchio's ``framesForwardKinematics`` to 1e-9 at random configurations.
Everything is SI (metres, radians), as Pinocchio is.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np
import pinocchio as pin

from biomill_core.arrays import FloatArray

ARM_XML: Path = Path(str(resources.files("biomill_hardware.mujoco").joinpath("arm.xml")))
"""The arm's robot description, the one MJCF file the simulated world also loads. A planner
reads its robot's description as a lab's reads its URDF; it imports nothing of the
simulator (tests/test_sim_robot.py checks that no plugin does)."""

# Joint kinds Pinocchio's MJCF parser produces for arm.xml: revolute and prismatic about an
# axis of the joint frame. Anything else is refused rather than guessed.
_REVOLUTE = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}
_PRISMATIC = {"JointModelPX": 0, "JointModelPY": 1, "JointModelPZ": 2}

# Franka Emika's published joint velocity and acceleration limits (FCI documentation,
# "Robot and interface specifications": qdot_max 2.175 rad/s for joints 1-4, 2.61 for 5-7;
# qddot_max 15, 7.5, 10, 12.5, 15, 20, 20 rad/s^2). arm.xml carries only the position ranges.
# The feed axis: a ball-screw micro stage of this stroke, 20 mm/s and 0.5 m/s^2
# (modelling choice; the feed is not part of the published Panda).
VELOCITY_LIMIT: FloatArray = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61, 0.02])
ACCELERATION_LIMIT: FloatArray = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0, 0.5])


def _rot(axis: int, angle: ca.SX) -> ca.SX:
    c, s = ca.cos(angle), ca.sin(angle)
    if axis == 0:
        return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))
    if axis == 1:
        return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


@dataclass(frozen=True)
class Pose:
    """A frame's placement in {R} as CasADi expressions: rotation (3, 3) and origin (3,)."""

    rotation: ca.SX
    translation: ca.SX


class CasadiArm:
    """Symbolic forward kinematics of the arm in ``xml_path`` (default ``arm.xml``)."""

    def __init__(self, xml_path: Path = ARM_XML) -> None:
        self.model = pin.buildModelFromMJCF(str(xml_path))
        self.nq: int = int(self.model.nq)
        self.lower: FloatArray = np.array(self.model.lowerPositionLimit, dtype=np.float64)
        self.upper: FloatArray = np.array(self.model.upperPositionLimit, dtype=np.float64)
        self.q = ca.SX.sym("q", self.nq)
        self._joint_pose = self._chain(self.q)
        self._functions: dict[str, ca.Function] = {}

    def _chain(self, q: ca.SX) -> list[Pose]:
        """oMi of every joint i (index 0: the universe) as expressions of ``q``."""
        m = self.model
        out = [Pose(ca.SX.eye(3), ca.SX.zeros(3))]
        for i in range(1, m.njoints):
            kind = m.joints[i].shortname()
            iq = int(m.idx_qs[i])
            place = m.jointPlacements[i]
            parent = out[int(m.parents[i])]
            rot = parent.rotation @ ca.SX(np.asarray(place.rotation))
            trans = parent.translation + parent.rotation @ ca.SX(np.asarray(place.translation))
            if kind in _REVOLUTE:
                rot = rot @ _rot(_REVOLUTE[kind], q[iq])
            elif kind in _PRISMATIC:
                trans = trans + rot[:, _PRISMATIC[kind]] * q[iq]
            else:
                raise NotImplementedError(f"joint {m.names[i]!r}: {kind} is not supported")
            out.append(Pose(rot, trans))
        return out

    def frame_pose(self, name: str) -> Pose:
        """The placement of Pinocchio frame ``name`` (a body, a site) in {R}."""
        if not self.model.existFrame(name):
            raise KeyError(f"no frame {name!r} in the arm model")
        f = self.model.frames[self.model.getFrameId(name)]
        joint = self._joint_pose[int(f.parentJoint)]
        rot = joint.rotation @ ca.SX(np.asarray(f.placement.rotation))
        trans = joint.translation + joint.rotation @ ca.SX(np.asarray(f.placement.translation))
        return Pose(rot, trans)

    def function(self, name: str) -> ca.Function:
        """``f(q) -> (p (3,), R (3, 3))`` of frame ``name``, built once."""
        if name not in self._functions:
            pose = self.frame_pose(name)
            self._functions[name] = ca.Function(
                f"fk_{name}", [self.q], [pose.translation, pose.rotation], ["q"], ["p", "R"]
            )
        return self._functions[name]

    def evaluate(self, name: str, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Numeric placement of frame ``name`` at ``q``: origin (3,) m, rotation (3, 3)."""
        p, r = self.function(name)(np.asarray(q, dtype=np.float64))
        return np.array(p, dtype=np.float64).reshape(3), np.array(r, dtype=np.float64)
