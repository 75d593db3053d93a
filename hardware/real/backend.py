"""The ``real`` backend: a lab's rig composed from its rig file, under the supervisor.

``connect`` validates the rig file and probes every address before opening anything,
connects each driver and runs its self-check; only when all pass is the supervisor armed and
the rig handed to the run. Any failure closes what was opened and nothing has moved.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from biomill_core.arrays import FloatArray, IntArray
from biomill_core.component import ComponentSpec
from biomill_core.errors import BiomillError, ConfigError, HardwareFault, InputError
from biomill_core.frames import R, Tool
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import (
    Arm,
    Backend,
    ForceTorqueSensor,
    Rig,
    Spindle,
    StereoCamera,
    Telemetry,
)
from biomill_core.values import (
    BodyGeometry,
    PoseTrack,
    RigTrace,
    StereoCalibration,
    StereoPair,
    Wrench,
)
from biomill_hardware.real.arm_stream import StreamingArm
from biomill_hardware.real.camera import OpenCvStereo
from biomill_hardware.real.common import RigClock
from biomill_hardware.real.netft import NetFtSensor
from biomill_hardware.real.rig_file import Driver, RigFile, describe_drivers, load_rig, probe
from biomill_hardware.real.ros2_arm import Ros2Arm
from biomill_hardware.real.spindle_serial import SerialSpindle
from biomill_hardware.real.supervisor import Supervisor
from biomill_hardware.real.ur_rtde_arm import UrRtdeArm

FACTORIES: dict[tuple[str, str], Any] = {
    ("force_torque", "netft"): NetFtSensor,
    ("camera", "opencv"): OpenCvStereo,
    ("arm", "ros2"): Ros2Arm,
    ("arm", "ur_rtde"): UrRtdeArm,
    ("spindle", "serial"): SerialSpindle,
}
CONNECT_ORDER = ("force_torque", "spindle", "camera", "arm")


def open_driver(d: Driver, clock: RigClock) -> Any:
    factory = FACTORIES[(d.role, d.name)]
    return factory(d.config) if d.role == "spindle" else factory(d.config, clock)


class _BeatingForceTorque(ForceTorqueSensor):
    """The F/T as the run sees it: every read is a heartbeat of the control loop."""

    def __init__(self, sensor: NetFtSensor, supervisor: Supervisor) -> None:
        self._sensor, self._supervisor = sensor, supervisor

    def read(self) -> Wrench:
        self._supervisor.beat()
        return self._sensor.read()

    def stream(self, since_s: float) -> list[Wrench]:
        self._supervisor.beat()
        return self._sensor.stream(since_s)


class _SupervisedSpindle(Spindle):
    def __init__(self, spindle: SerialSpindle, supervisor: Supervisor) -> None:
        self._spindle, self._supervisor = spindle, supervisor

    def set_running(self, on: bool) -> None:
        self._supervisor.set_spindle(on)

    @property
    def running(self) -> bool:
        return self._spindle.running


class _SupervisedCamera(StereoCamera):
    """A camera that stops delivering frames trips the supervisor: the run cannot see."""

    def __init__(self, camera: OpenCvStereo, supervisor: Supervisor) -> None:
        self._camera, self._supervisor = camera, supervisor

    def capture(self) -> StereoPair:
        self._supervisor.beat()
        try:
            return self._camera.capture()
        except HardwareFault as exc:
            self._supervisor.trip("camera", str(exc))
            raise

    def calibration(self) -> StereoCalibration:
        return self._camera.calibration()


class RealRig(Rig, Telemetry):
    """The connected drivers under the supervisor. After a trip the arm is halted for good:
    ``retract`` then raises, and the tool stays where the supervisor's back-off put it."""

    def __init__(self, rig: RigFile, drivers: dict[str, Any], clock: RigClock) -> None:
        self.rig_file = rig
        self.drivers = drivers
        self._clock = clock
        self._arm = cast(StreamingArm, drivers["arm"])
        self.supervisor = Supervisor(
            rig.supervisor, drivers["force_torque"], self._arm, drivers["spindle"], clock
        )
        self._arm.guard = self.supervisor.guard
        self._ft = _BeatingForceTorque(drivers["force_torque"], self.supervisor)
        self._spindle = _SupervisedSpindle(drivers["spindle"], self.supervisor)
        self._camera = _SupervisedCamera(drivers["camera"], self.supervisor)
        self._closed = False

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
        return self._clock.now()

    def geometry(self) -> tuple[BodyGeometry, ...]:
        return ()  # a lab's rig has no model here: the recording shows the tool alone

    def trace(self, since_s: float, period_s: float) -> RigTrace:
        """The F/T records after ``since_s``, one every ``period_s``, with the tool pose and
        the spindle's state at each (the latest reported before it)."""
        t, f, m = cast(NetFtSensor, self.drivers["force_torque"]).buffered(since_s)
        keep = _every(t, period_s)
        t, f, m = t[keep], f[keep], m[keep]
        tips = self._arm.stream(-np.inf)
        if len(tips.time_s) == 0:
            t, f, m = t[:0], f[:0], m[:0]
        j = np.clip(np.searchsorted(tips.time_s, t, side="right") - 1, 0, None)
        mats = np.tile(np.eye(4), (len(t), 1, 1))
        if len(t):  # the tool keeps its orientation (Arm); its position as reported
            mats[:] = self._arm.pose().matrix
            mats[:, :3, 3] = tips.points.xyz[j]
        changes = self.supervisor.spindle_changes
        times = np.array([c[0] for c in changes])
        states = np.array([c[1] for c in changes], dtype=np.bool_)
        spin = states[np.searchsorted(times, t, side="right") - 1]
        return RigTrace(t, f, m, spin, PoseTrack(Tool, R, t, mats), {})

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.supervisor.stop()
        with contextlib.suppress(Exception):  # the supervisor has tried already on a trip
            self.drivers["spindle"].set_running(False)
        close_all(self.drivers)


def _every(t: FloatArray, period_s: float) -> IntArray:
    """Indices of ``t`` (sorted) at least ``period_s`` apart, the first kept."""
    keep: list[int] = []
    last = -np.inf
    for i, ti in enumerate(t):
        if ti - last >= period_s - 1e-9:
            keep.append(i)
            last = ti
    return np.array(keep, dtype=np.int64)


def close_all(drivers: dict[str, Any]) -> None:
    for role in reversed(CONNECT_ORDER):
        d = drivers.get(role)
        if d is not None:
            with contextlib.suppress(Exception):
                d.close()


def connect_rig(rig: RigFile) -> RealRig:
    """Probe, connect and self-check every driver, tare the F/T, arm the supervisor."""
    probe(rig)
    clock = RigClock()
    drivers: dict[str, Any] = {}
    role = CONNECT_ORDER[0]
    try:
        for role in CONNECT_ORDER:
            d = open_driver(rig.drivers[role], clock)
            drivers[role] = d
            d.connect()
            d.self_check()
        role = "force_torque"
        drivers[role].tare()
    except BiomillError as exc:
        close_all(drivers)
        raise HardwareFault(
            f"rig self-check failed at [{role}]: {exc}; nothing has moved"
        ) from None
    real = RealRig(rig, drivers, clock)
    real.supervisor.armed = True
    real.supervisor.start()
    return real


@dataclass(frozen=True)
class RealConfig:
    """``rig``: the lab's rig file (``biomill run ... --rig rig.toml``)."""

    rig: str = ""


class RealBackend(Backend):
    """Built with its rig file read, validated and its addresses probed, so a bad one is
    refused with the run's other configuration mistakes, before the run starts."""

    def __init__(self, config: RealConfig) -> None:
        if not config.rig:
            raise ConfigError("backend 'real' needs a rig file: --rig rig.toml (docs/hardware.md)")
        self.config = config
        try:
            self.rig = load_rig(Path(config.rig))
        except InputError as exc:  # a missing file is a usage mistake here
            raise ConfigError(str(exc).replace("config file", "rig file")) from None
        probe(self.rig)

    def connect(self, specimen: str, seed: int) -> Rig:
        """The rig as mounted: ``seed`` names nothing on a real rig (it is recorded)."""
        rig = self.rig
        if rig.specimen != specimen:
            raise InputError(
                f"rig file {self.config.rig!r} has a {rig.specimen!r} mounted; the task "
                f"needs {specimen!r}"
            )
        return connect_rig(rig)


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            Backend,
            "real",
            RealBackend,
            RealConfig,
            f"A lab's rig from its rig.toml, under a safety supervisor; {describe_drivers()}.",
        )
    ]
