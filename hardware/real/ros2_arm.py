"""A ROS 2 arm through rosbridge (roslibpy): Cartesian targets to the rig's ros2_control
controller, the tool pose and the joint states back. Topics and types come from the rig file.

The controller must take a ``geometry_msgs/msg/PoseStamped`` target of the burr centre in
the base frame (a Cartesian motion or servo controller) and publish the burr centre's pose
(a TF-to-pose relay); both in metres, as ROS has them. A lost connection is a fault, not
retried: a reconnect in the middle of a path is not a safe place to resume."""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from annotated_types import Ge, Le
from scipy.spatial.transform import Rotation

from biomill_core.arrays import FloatArray
from biomill_core.errors import HardwareFault
from biomill_hardware.real.arm_stream import ArmMotion, StreamingArm
from biomill_hardware.real.common import RigClock, tcp_reachable

M_PER_MM = 1e-3


@dataclass(frozen=True)
class Ros2ArmConfig(ArmMotion):
    host: str = "127.0.0.1"
    port: Annotated[int, Ge(1), Le(65535)] = 9090
    base_frame: str = "base_link"
    pose_topic: str = "/tool_pose"
    pose_type: str = "geometry_msgs/msg/PoseStamped"
    target_topic: str = "/target_pose"
    target_type: str = "geometry_msgs/msg/PoseStamped"
    joint_states_topic: str = "/joint_states"
    joint_states_type: str = "sensor_msgs/msg/JointState"

    def probe(self) -> str | None:
        return tcp_reachable(self.host, self.port, self.connect_timeout_s)


def pose_message(xyz_mm: FloatArray, rotation: FloatArray, frame: str) -> dict[str, Any]:
    x, y, z = (float(v) * M_PER_MM for v in xyz_mm)
    qx, qy, qz, qw = (float(v) for v in Rotation.from_matrix(rotation).as_quat())
    return {
        "header": {"frame_id": frame, "stamp": {"sec": 0, "nanosec": 0}},
        "pose": {
            "position": {"x": x, "y": y, "z": z},
            "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
        },
    }


def _numbers(table: Any, keys: str) -> FloatArray | None:
    """The finite numbers under ``keys`` of a JSON object, or None."""
    if not isinstance(table, dict):
        return None
    out = []
    for k in keys:
        v = table.get(k)
        if isinstance(v, bool) or not isinstance(v, int | float):
            return None
        try:
            out.append(float(v))
        except OverflowError:
            return None
    arr = np.array(out)
    return arr if np.all(np.isfinite(arr)) else None


def parse_pose(msg: Any) -> tuple[FloatArray, FloatArray] | None:
    """The burr centre (mm) and tool axes from a PoseStamped message, or None if malformed."""
    pose = msg.get("pose") if isinstance(msg, dict) else None
    if not isinstance(pose, dict):
        return None
    p = _numbers(pose.get("position"), "xyz")
    q = _numbers(pose.get("orientation"), "xyzw")
    if p is None or q is None or np.max(np.abs(np.r_[p, q])) > 1e6:
        return None
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-3:
        return None
    rot: FloatArray = Rotation.from_quat(q / norm).as_matrix()
    return p / M_PER_MM, rot


class Ros2Arm(StreamingArm):
    def __init__(self, config: Ros2ArmConfig, clock: RigClock) -> None:
        super().__init__(config, clock)
        self.config = config
        self._ros: Any = None
        self._target_topic: Any = None
        self._topics: list[Any] = []
        self.joint_state: dict[str, float] = {}
        self._closing = threading.Event()

    def connect(self) -> None:
        import roslibpy  # the real extra
        from roslibpy.comm.comm_asyncio import AsyncioRosBridgeClientFactory

        c = self.config
        AsyncioRosBridgeClientFactory.set_max_retries(0)  # a lost bridge is a fault
        self._ros = roslibpy.Ros(c.host, c.port, transport="asyncio")
        try:
            self._ros.run(timeout=c.connect_timeout_s)
        except Exception as exc:
            self._ros = None
            raise HardwareFault(f"arm: no rosbridge at {c.host}:{c.port} ({exc})") from None
        self._ros.on("close", self._on_close)
        pose = roslibpy.Topic(self._ros, c.pose_topic, c.pose_type)
        pose.subscribe(self._on_pose_msg)
        joints = roslibpy.Topic(self._ros, c.joint_states_topic, c.joint_states_type)
        joints.subscribe(self._on_joints)
        self._target_topic = roslibpy.Topic(self._ros, c.target_topic, c.target_type)
        self._target_topic.advertise()
        self._topics = [pose, joints, self._target_topic]
        try:
            self.wait_for_pose()
        except HardwareFault:
            self.close()
            raise HardwareFault(
                f"arm: no {c.pose_type} on {c.pose_topic} within {c.connect_timeout_s} s"
            ) from None

    def _on_close(self, *_: Any) -> None:
        if not self._closing.is_set():
            self._latch(f"arm: rosbridge at {self.config.host}:{self.config.port} disconnected")

    def _on_pose_msg(self, msg: Any) -> None:
        got = parse_pose(msg)
        if got is None:
            self._latch(f"arm: malformed pose on {self.config.pose_topic}")
            return
        self._on_pose(*got)

    def _on_joints(self, msg: Any) -> None:
        try:
            names = [str(n) for n in msg["name"]]
            pos = [float(v) for v in msg["position"]]
        except (KeyError, TypeError, ValueError):
            return  # joint states are recorded, never steered on
        self.joint_state = dict(zip(names, pos, strict=False))

    def _send(self, xyz_mm: FloatArray, rotation: FloatArray) -> None:
        import roslibpy

        if self._target_topic is None or not self._ros.is_connected:
            self._latch("arm: rosbridge not connected")
            raise HardwareFault(self.fault() or "arm: rosbridge not connected")
        self._target_topic.publish(
            roslibpy.Message(pose_message(xyz_mm, rotation, self.config.base_frame))
        )

    def _stop_controller(self) -> None:
        got = self.latest()
        if got is None or self._target_topic is None or self._ros is None:
            return
        if self._ros.is_connected:  # hold where it is
            self._send(got[1], self.pose().matrix[:3, :3])

    def close(self) -> None:
        self._closing.set()
        self._halt.set()
        if self._ros is None:
            return
        with contextlib.suppress(Exception):  # the bridge may be gone already
            for t in self._topics:
                t.unadvertise() if t is self._target_topic else t.unsubscribe()
            self._ros.close(timeout=1.0)
        self._ros = None

    def self_check(self) -> str:
        why = self.fault()
        if why is not None:
            raise HardwareFault(why)
        tip = self.tip().xyz[0]
        return f"pose on {self.config.pose_topic}, burr at {np.round(tip, 3).tolist()} mm"
