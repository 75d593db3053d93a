"""A Universal Robots arm through RTDE (``ur-rtde``): ``servoL`` targets of the TCP, which
the lab sets to the burr centre on the controller, and the actual TCP pose polled back.

Poses are UR's: metres and a rotation vector in the base frame."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from annotated_types import Ge, Gt, Le
from scipy.spatial.transform import Rotation

from biomill_core.arrays import FloatArray
from biomill_core.errors import HardwareFault
from biomill_hardware.real.arm_stream import ArmMotion, StreamingArm
from biomill_hardware.real.common import RigClock, tcp_reachable

RTDE_PORT = 30004


@dataclass(frozen=True)
class UrRtdeArmConfig(ArmMotion):
    """``servo_lookahead_s`` and ``servo_gain``: servoL's smoothing (UR's ranges)."""

    host: str = "192.168.1.10"
    servo_lookahead_s: Annotated[float, Ge(0.03), Le(0.2)] = 0.1
    servo_gain: Annotated[float, Ge(100.0), Le(2000.0)] = 300.0
    acceleration_m_s2: Annotated[float, Gt(0.0), Le(1.0)] = 0.1

    def probe(self) -> str | None:
        return tcp_reachable(self.host, RTDE_PORT, self.connect_timeout_s)


def ur_pose(xyz_mm: FloatArray, rotation: FloatArray) -> list[float]:
    rv = Rotation.from_matrix(rotation).as_rotvec()
    return [*(float(v) / 1000.0 for v in xyz_mm), *(float(v) for v in rv)]


def from_ur_pose(pose: Any) -> tuple[FloatArray, FloatArray] | None:
    try:
        p = np.asarray(pose, dtype=np.float64).reshape(6)
    except (TypeError, ValueError, OverflowError):
        return None
    if not np.all(np.isfinite(p)):
        return None
    rot: FloatArray = Rotation.from_rotvec(p[3:]).as_matrix()
    return p[:3] * 1000.0, rot


class UrRtdeArm(StreamingArm):
    def __init__(self, config: UrRtdeArmConfig, clock: RigClock) -> None:
        super().__init__(config, clock)
        self.config = config
        self._control: Any = None
        self._receive: Any = None
        self._stop_poll = threading.Event()
        self._poller: threading.Thread | None = None

    def connect(self) -> None:
        import rtde_control  # the real extra
        import rtde_receive

        c = self.config
        try:
            self._receive = rtde_receive.RTDEReceiveInterface(c.host)
            self._control = rtde_control.RTDEControlInterface(c.host)
        except RuntimeError as exc:
            self.close()
            raise HardwareFault(f"arm: no UR controller at {c.host}:{RTDE_PORT} ({exc})") from None
        self._poller = threading.Thread(target=self._poll, name="ur-rtde-pose", daemon=True)
        self._poller.start()
        try:
            self.wait_for_pose()
        except HardwareFault:
            self.close()
            raise

    def _poll(self) -> None:
        period = 1.0 / self.config.rate_hz
        while not self._stop_poll.wait(period):
            try:
                if not self._receive.isConnected():
                    self._latch(f"arm: RTDE connection to {self.config.host} lost")
                    return
                got = from_ur_pose(self._receive.getActualTCPPose())
            except RuntimeError as exc:
                self._latch(f"arm: RTDE read failed ({exc})")
                return
            if got is None:
                self._latch("arm: malformed TCP pose from RTDE")
                return
            self._on_pose(*got)

    def _send(self, xyz_mm: FloatArray, rotation: FloatArray) -> None:
        c = self.config
        speed = c.max_speed_mm_s / 1000.0
        ok = self._control.servoL(
            ur_pose(xyz_mm, rotation),
            speed,
            c.acceleration_m_s2,
            1.0 / c.rate_hz,
            c.servo_lookahead_s,
            c.servo_gain,
        )
        if ok is False:
            self._latch("arm: the UR controller refused servoL")
            raise HardwareFault(self.fault() or "arm: servoL refused")

    def _stop_controller(self) -> None:
        if self._control is not None:
            self._control.servoStop()

    def close(self) -> None:
        self._halt.set()
        self._stop_poll.set()
        if self._poller is not None:
            self._poller.join(timeout=1.0)
        for iface in (self._control, self._receive):
            if iface is not None:
                iface.disconnect()
        self._control = self._receive = None

    def self_check(self) -> str:
        why = self.fault()
        if why is not None:
            raise HardwareFault(why)
        return f"RTDE at {self.config.host}, TCP at {np.round(self.tip().xyz[0], 3).tolist()} mm"
