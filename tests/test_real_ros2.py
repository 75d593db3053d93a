"""The ros2 arm driver against a rosbridge peer on 127.0.0.1."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from loopback.rosbridge_peer import PointArm, RosbridgePeer

from biomill_core.errors import HardwareFault
from biomill_core.frames import R
from biomill_core.geometry import Points
from biomill_hardware.real.common import RigClock
from biomill_hardware.real.ros2_arm import Ros2Arm, Ros2ArmConfig, parse_pose

ARRIVE_MM = 0.05 + 1e-9  # a move ends within the arm's arrive_tol_mm of its target


def _arm(peer: RosbridgePeer, **kw: object) -> Ros2Arm:
    cfg = Ros2ArmConfig(
        port=peer.port, park_mm=(0.0, -5.0, 12.0), safe_z_mm=11.0, retract_speed_mm_s=20.0, **kw
    )  # type: ignore[arg-type]
    arm = Ros2Arm(cfg, RigClock())
    arm.connect()
    return arm


def test_follow_streams_targets_and_retract_parks() -> None:
    world = PointArm()
    with RosbridgePeer(world) as peer:
        arm = _arm(peer)
        try:
            assert "burr at" in arm.self_check()
            path = Points(R, np.array([[0.0, 0.0, 10.0], [1.0, 0.0, 10.0], [1.0, 0.5, 9.5]]))
            t0 = arm.latest()[0]  # type: ignore[index]
            arm.follow(path, 5.0)
            np.testing.assert_allclose(arm.tip().xyz[0], [1.0, 0.5, 9.5], atol=ARRIVE_MM)
            assert len(world.targets) >= 30  # 1.7 mm at 5 mm/s, 100 Hz
            steps = np.linalg.norm(np.diff(np.array(world.targets), axis=0), axis=1)
            assert steps.max() <= 5.0 / 100.0 + 1e-9
            np.testing.assert_allclose(arm.pose().matrix[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)
            assert len(arm.stream(t0).time_s) > 10
            arm.retract()
            np.testing.assert_allclose(arm.tip().xyz[0], [0.0, -5.0, 12.0], atol=ARRIVE_MM)
            assert arm.joint_state == {"j1": 0.0}
        finally:
            arm.close()


def test_a_watched_move_stops_where_its_condition_first_holds() -> None:
    """The host asks ``stop_when`` before each streamed target; the move ends at the last
    target sent, without a fault."""
    world = PointArm()
    with RosbridgePeer(world) as peer:
        arm = _arm(peer)
        try:
            arm.follow(Points(R, np.array([[0.0, 0.0, 10.0]])), 5.0)
            sent = len(world.targets)
            asked = [0]

            def stop() -> bool:
                asked[0] += 1
                return asked[0] == 11

            arm.follow(Points(R, np.array([[2.0, 0.0, 10.0]])), 5.0, stop_when=stop)
            assert asked[0] == 11
            time.sleep(0.3)  # the peer may not have taken the last target when follow returns
            assert len(world.targets) - sent == 10
            np.testing.assert_allclose(world.xyz, [0.5, 0.0, 10.0], atol=1e-9)
        finally:
            arm.close()


def test_a_bridge_that_disconnects_mid_path_stops_the_move() -> None:
    with RosbridgePeer(PointArm()) as peer:
        arm = _arm(peer)
        try:
            peer.drop_after = 20
            path = Points(R, np.array([[3.0, 0.0, 10.0]]))
            t0 = time.monotonic()
            with pytest.raises(HardwareFault, match=r"disconnected|no tool pose|not connected"):
                arm.follow(path, 5.0)
            assert time.monotonic() - t0 < 1.0  # not the 0.6 s path plus a timeout
            assert arm.fault() is not None
        finally:
            arm.close()


def test_a_silent_pose_topic_is_a_fault_within_its_timeout() -> None:
    with RosbridgePeer(PointArm()) as peer:
        arm = _arm(peer, pose_timeout_s=0.1)
        try:
            peer.silent = True
            time.sleep(0.2)
            with pytest.raises(HardwareFault, match="no tool pose"):
                arm.follow(Points(R, np.array([[0.5, 0.0, 10.0]])), 5.0)
        finally:
            arm.close()


def test_no_bridge_is_refused_within_the_timeout() -> None:
    with RosbridgePeer(PointArm()) as peer:
        port = peer.port
    cfg = Ros2ArmConfig(port=port, connect_timeout_s=0.5)
    assert "nothing answers" in (cfg.probe() or "")
    t0 = time.monotonic()
    with pytest.raises(HardwareFault, match="no rosbridge"):
        Ros2Arm(cfg, RigClock()).connect()
    assert time.monotonic() - t0 < 2.0


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=5)
    ),
    max_leaves=20,
)
POSE_KEYS = st.fixed_dictionaries(
    {"x": JSON | st.floats(), "y": st.floats(), "z": st.floats(), "w": JSON | st.floats()}
)


@settings(max_examples=300, deadline=None)
@given(
    JSON
    | st.fixed_dictionaries(
        {"pose": st.fixed_dictionaries({"position": POSE_KEYS, "orientation": POSE_KEYS})}
    )
)
@example(
    {
        "pose": {
            "position": {"x": 10**400, "y": 0, "z": 0},
            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
        }
    }
)
@example(
    {
        "pose": {
            "position": {"x": True, "y": 0, "z": 0},
            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
        }
    }
)
def test_any_message_on_the_pose_topic_parses_to_a_pose_or_to_nothing(msg: object) -> None:
    got = parse_pose(msg)
    if got is not None:
        xyz, rot = got
        assert np.all(np.isfinite(xyz)) and np.allclose(rot @ rot.T, np.eye(3), atol=1e-9)
