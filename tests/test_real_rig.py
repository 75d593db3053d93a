"""The real backend through every loopback peer: the rig file refused before anything
moves, the self-checks, and each fault ending in the supervisor's safe state (the arm
halted, the spindle off, the why recorded in the log file)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from loopback.rig import Peers, loopback_rig

from biomill_core.errors import ConfigError, HardwareFault, InputError
from biomill_core.frames import R
from biomill_core.geometry import Points
from biomill_hardware.real.backend import RealBackend, RealConfig, RealRig, connect_rig
from biomill_hardware.real.rig_file import load_rig

ARRIVE_MM = 0.05 + 1e-9  # a move ends within the arm's arrive_tol_mm of its target


def _connect(peers: Peers) -> RealRig:
    return connect_rig(load_rig(peers.rig_toml))


def _safe(rig: RealRig, peers: Peers, kind: str) -> None:
    """The supervisor's safe state after a breach of ``kind``."""
    assert rig.supervisor.safe.wait(10.0)
    assert rig.supervisor.tripped is not None and rig.supervisor.tripped.kind == kind
    assert not peers.spindle.running
    assert [c for c in peers.spindle.commands if c != "?"][-1] == "M5"
    logged = [json.loads(line) for line in peers.log.read_text().splitlines()]
    assert any(e["kind"] == kind for e in logged)  # the record is kept, line by line
    with pytest.raises(HardwareFault):
        rig.spindle.set_running(True)
    with pytest.raises(HardwareFault):
        rig.arm.follow(rig.arm.tip(), 1.0)


def _tool_down(rig: RealRig) -> None:
    rig.arm.follow(Points(R, np.array([[0.0, 0.0, 8.0]])), 10.0)
    rig.spindle.set_running(True)


# ---------------------------------------------------------------- the rig file


BAD_RIG_FILES = [
    ('driver = "ros2"\n', "", r"\[arm\] names no driver; valid: ros2, ur_rtde"),
    ('driver = "ros2"', 'driver = "moveit"', "unknown arm driver 'moveit'; valid: ros2, ur_rtde"),
    ("stale_s", "stale_ms", r"\[force_torque\] .*unknown key 'stale_ms'; valid: driver, host"),
    ('specimen = "egg"', 'specimen = "egg"\nrobot = 1', "unknown key 'robot'; valid: specimen"),
    ("safe_z_mm = 14.0\n", "", "safe_z_mm is required"),
    ("max_force_n = 3.0\n", "", "max_force_n is required"),
    ("port = ", "port = -", "port must be >= 1"),
]


@pytest.mark.parametrize(("old", "new", "message"), BAD_RIG_FILES)
def test_a_bad_rig_file_is_one_line_naming_the_valid_choices(
    tmp_path: Path, old: str, new: str, message: str
) -> None:
    with loopback_rig(tmp_path, frames=2) as peers:
        text = peers.rig_toml.read_text()
        assert old in text
        peers.rig_toml.write_text(text.replace(old, new, 1))
        with pytest.raises(ConfigError, match=message):
            load_rig(peers.rig_toml)
        assert peers.bridge.received == 0 and peers.spindle.commands == []


def test_an_unreachable_address_is_refused_before_anything_connects(tmp_path: Path) -> None:
    with loopback_rig(tmp_path, frames=2) as peers:
        text = peers.rig_toml.read_text()
        peers.rig_toml.write_text(text.replace(f"port = {peers.bridge.port}", "port = 1"))
        with pytest.raises(ConfigError, match=r"\[arm\]: nothing answers at 127.0.0.1:1"):
            _connect(peers)
        peers.rig_toml.write_text(text.replace(peers.spindle.path, "/dev/ttyNOPE"))
        with pytest.raises(ConfigError, match=r"\[spindle\].*does not exist; serial ports here"):
            _connect(peers)
        assert peers.rdt.client is None and peers.spindle.commands == []


def test_the_backend_refuses_a_rig_without_the_task_specimen(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="needs a rig file"):
        RealBackend(RealConfig())
    with pytest.raises(ConfigError, match=r"rig file .* does not exist"):
        RealBackend(RealConfig(str(tmp_path / "none.toml")))
    mounted = "has a 'egg' mounted; the task needs 'mouse'"
    with loopback_rig(tmp_path, frames=2) as peers, pytest.raises(InputError, match=mounted):
        RealBackend(RealConfig(str(peers.rig_toml))).connect("mouse", 0)


def test_a_failed_self_check_closes_everything_and_nothing_moves(tmp_path: Path) -> None:
    with loopback_rig(tmp_path, frames=2) as peers:
        peers.spindle.running = True  # a controller left spinning
        with pytest.raises(
            HardwareFault, match=r"self-check failed at \[spindle\].*nothing has moved"
        ):
            _connect(peers)
        assert peers.bridge.received == 0


# ---------------------------------------------------------------- the supervisor's safe state


def test_a_healthy_rig_runs_the_spindle_and_moves(tmp_path: Path) -> None:
    with loopback_rig(tmp_path, frames=4) as peers:
        rig = _connect(peers)
        try:
            assert rig.supervisor.armed and rig.supervisor.tripped is None
            _tool_down(rig)
            assert peers.spindle.running and peers.spindle.rpm == 20000
            time.sleep(0.06)  # on for three recording periods
            assert rig.camera.capture().left.size == (320, 240)
            rig.spindle.set_running(False)
            time.sleep(0.06)
            trace = rig.trace(-1.0, 0.02)  # what a recording logs of the run
            assert len(trace) > 5 and trace.spindle.any() and not trace.spindle[-1]
            assert np.all(np.diff(trace.time_s) >= 0.02 - 1e-9)
            tip = trace.tool.matrices[-1, :3, 3]
            np.testing.assert_allclose(tip, [0.0, 0.0, 8.0], atol=ARRIVE_MM)
            rig.arm.retract()
            np.testing.assert_allclose(rig.arm.tip().xyz[0], [0.0, -5.0, 15.0], atol=ARRIVE_MM)
            assert rig.supervisor.tripped is None
        finally:
            rig.close()


def test_a_force_over_the_limit_trips_and_backs_off_along_the_tool_axis(tmp_path: Path) -> None:
    with loopback_rig(tmp_path, frames=2) as peers:
        rig = _connect(peers)
        try:
            _tool_down(rig)
            peers.rdt.source = lambda: np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])
            _safe(rig, peers, "force")
            time.sleep(0.3)
            # the tool's z points down in {R}: backing off 2 mm raises it to 10 mm
            np.testing.assert_allclose(rig.arm.tip().xyz[0], [0.0, 0.0, 10.0], atol=ARRIVE_MM)
        finally:
            rig.close()


@pytest.mark.parametrize("fault", ["drop", "nan", "truncate", "duplicate", "late", "silent"])
def test_every_rdt_stream_fault_ends_in_the_safe_state(tmp_path: Path, fault: str) -> None:
    with loopback_rig(tmp_path, frames=2) as peers:
        rig = _connect(peers)
        try:
            _tool_down(rig)
            if fault == "silent":
                peers.rdt.silent = True
            elif fault == "late":  # every record held back: the stream arrives too late
                peers.rdt.period = 1.0
            else:  # a sustained run of the fault, not one packet (those are tolerated)
                peers.rdt.inject(fault, 100_000)
            _safe(rig, peers, "ft")
        finally:
            rig.close()


def test_a_spindle_that_does_not_answer_trips(tmp_path: Path) -> None:
    with loopback_rig(tmp_path, frames=2) as peers:
        rig = _connect(peers)
        try:
            peers.spindle.mute = True
            with pytest.raises(HardwareFault, match="did not answer"):
                rig.spindle.set_running(True)
            _safe(rig, peers, "spindle")
            assert rig.spindle.running  # unconfirmed; the off was sent
        finally:
            rig.close()


def test_a_camera_that_stops_trips(tmp_path: Path) -> None:
    with loopback_rig(tmp_path, frames=2) as peers:
        rig = _connect(peers)  # the self-check took the first pair
        try:
            _tool_down(rig)
            rig.camera.capture()
            with pytest.raises(HardwareFault, match="stopped delivering"):
                rig.camera.capture()
            _safe(rig, peers, "camera")
        finally:
            rig.close()


def test_a_rosbridge_that_disconnects_mid_path_trips_without_backing_off(tmp_path: Path) -> None:
    with loopback_rig(tmp_path, frames=2) as peers:
        rig = _connect(peers)
        try:
            _tool_down(rig)
            peers.bridge.drop_after = peers.bridge.received + 10
            with pytest.raises(HardwareFault):
                rig.arm.follow(Points(R, np.array([[4.0, 0.0, 8.0]])), 10.0)
            _safe(rig, peers, "arm")
            assert "not backing off" in rig.supervisor.events[-1].message
        finally:
            rig.close()


def test_workspace_speed_and_heartbeat_breaches_trip(tmp_path: Path) -> None:
    for kind in ("workspace", "speed", "heartbeat"):
        folder = tmp_path / kind
        folder.mkdir()
        limits = {"heartbeat_s": 0.2} if kind == "heartbeat" else {}
        with loopback_rig(folder, frames=2, **limits) as peers:
            rig = _connect(peers)
            try:
                _tool_down(rig)
                if kind == "workspace":
                    peers.arm.xyz = np.array([0.0, 0.0, -1.0])  # below the box
                elif kind == "speed":
                    peers.arm.xyz = peers.arm.xyz + np.array([0.0, 5.0, 0.0])  # 5 mm at once
                _safe(rig, peers, kind)
            finally:
                rig.close()
