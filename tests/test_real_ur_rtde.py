"""The ur_rtde arm at its Python boundary (no UR controller runs here: a fake rtde_control
and rtde_receive), and the real ur-rtde refusing a connection."""

from __future__ import annotations

import sys
import time
import types
from typing import Any

import numpy as np
import pytest

from biomill_core.errors import HardwareFault
from biomill_core.frames import R
from biomill_core.geometry import Points
from biomill_hardware.real.common import RigClock
from biomill_hardware.real.ur_rtde_arm import UrRtdeArm, UrRtdeArmConfig

ARRIVE_MM = 0.05 + 1e-9  # a move ends within the arm's arrive_tol_mm of its target


class FakeUr:
    """One controller: servoL moves the TCP there at once; ``connected`` can drop."""

    def __init__(self) -> None:
        self.pose = [0.0, 0.0, 0.01, np.pi, 0.0, 0.0]  # 10 mm up, tool z down
        self.connected = True
        self.calls: list[tuple[str, Any]] = []

    def modules(self) -> dict[str, types.ModuleType]:
        ur = self

        class Receive:
            def __init__(self, host: str) -> None:
                ur.calls.append(("receive", host))

            def isConnected(self) -> bool:
                return ur.connected

            def getActualTCPPose(self) -> list[float]:
                return list(ur.pose)

            def disconnect(self) -> None:
                ur.calls.append(("disconnect", None))

        class Control:
            def __init__(self, host: str) -> None:
                ur.calls.append(("control", host))

            def servoL(self, pose: list[float], *args: float) -> bool:
                ur.calls.append(("servoL", (pose, args)))
                ur.pose = list(pose)
                return True

            def servoStop(self) -> None:
                ur.calls.append(("servoStop", None))

            def disconnect(self) -> None:
                ur.calls.append(("disconnect", None))

        rc = types.ModuleType("rtde_control")
        rc.RTDEControlInterface = Control  # type: ignore[attr-defined]
        rr = types.ModuleType("rtde_receive")
        rr.RTDEReceiveInterface = Receive  # type: ignore[attr-defined]
        return {"rtde_control": rc, "rtde_receive": rr}


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> FakeUr:
    ur = FakeUr()
    for name, mod in ur.modules().items():
        monkeypatch.setitem(sys.modules, name, mod)
    return ur


def _arm() -> UrRtdeArm:
    cfg = UrRtdeArmConfig(
        host="ur.test", park_mm=(0.0, -2.0, 12.0), safe_z_mm=11.0, retract_speed_mm_s=20.0
    )
    arm = UrRtdeArm(cfg, RigClock())
    arm.connect()
    return arm


def test_servol_targets_in_metres_and_the_tcp_pose_back_in_mm(fake: FakeUr) -> None:
    arm = _arm()
    try:
        assert "TCP at" in arm.self_check()
        np.testing.assert_allclose(arm.pose().matrix[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)
        arm.follow(Points(R, np.array([[0.5, 0.0, 10.0]])), 5.0)
        servo = [a for k, a in fake.calls if k == "servoL"]
        assert len(servo) >= 10
        pose, args = servo[-1]
        np.testing.assert_allclose(pose[:3], [0.0005, 0.0, 0.01], atol=1e-12)
        np.testing.assert_allclose(np.abs(pose[3:]), [np.pi, 0.0, 0.0], atol=1e-9)
        assert args[2] == pytest.approx(0.01)  # one period at 100 Hz
        arm.retract()
        np.testing.assert_allclose(arm.tip().xyz[0], [0.0, -2.0, 12.0], atol=ARRIVE_MM)
        arm.halt()
        assert ("servoStop", None) in fake.calls
    finally:
        arm.close()


def test_a_lost_rtde_connection_stops_the_move(fake: FakeUr) -> None:
    arm = _arm()
    try:
        fake.connected = False
        time.sleep(0.05)
        with pytest.raises(HardwareFault, match="RTDE connection"):
            arm.follow(Points(R, np.array([[0.5, 0.0, 10.0]])), 5.0)
    finally:
        arm.close()


def test_the_real_ur_rtde_refuses_a_controller_that_is_not_there() -> None:
    pytest.importorskip("rtde_control")
    cfg = UrRtdeArmConfig(host="127.0.0.1", connect_timeout_s=0.5)
    assert "nothing answers" in (cfg.probe() or "")
    t0 = time.monotonic()
    with pytest.raises(HardwareFault, match="no UR controller"):
        UrRtdeArm(cfg, RigClock()).connect()
    assert time.monotonic() - t0 < 2.0
