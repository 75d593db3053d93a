"""The MuJoCo world behind the wire: the simulated rig feeds the loopback peers (its arm
behind the rosbridge peer, its wrench behind the RDT server, its spindle behind the pty) and
its microscope renders the frames the camera's image sequence holds."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import cv2
import numpy as np

from biomill_core.frames import R
from biomill_core.geometry import Points
from biomill_hardware.mujoco.backend import MujocoBackend, MujocoConfig, MujocoRig
from biomill_hardware.mujoco.microscope import lab_calibration
from biomill_hardware.real.calibration_files import write_opencv

FOLLOW_SPEED_MM_S = 20.0  # a streamed target (<= 0.2 mm at 100 Hz) is one control period


class World:
    def __init__(self, seed: int = 0) -> None:
        # each tick of the peer: the latest target, then one period held (the servo settles)
        backend = MujocoBackend(MujocoConfig(settle_s=0.01))
        rig = backend.connect("egg", seed)
        assert isinstance(rig, MujocoRig)
        self.rig = rig
        self.lock = threading.Lock()
        self.start = rig.arm.tip().xyz[0].copy()
        self.park = self._park_point()
        self.target: np.ndarray | None = None
        self._sample()

    def _park_point(self) -> np.ndarray:
        with self.lock:
            self.rig.arm.retract()
            park = self.rig.arm.tip().xyz[0].copy()
        return park

    # the rosbridge peer's arm: the pose of the latest period (never waits for a render)
    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.latest_pose
        return m[:3, 3].copy(), m[:3, :3].copy()

    def command(self, xyz_mm: np.ndarray) -> None:
        self.target = xyz_mm

    def tick(self) -> None:
        """One control period of the world, towards the latest target (the peer's clock)."""
        if not self.lock.acquire(blocking=False):
            return  # the microscope is rendering: the world stands still meanwhile
        try:
            target = self.target if self.target is not None else self.rig.arm.tip().xyz[0]
            self.rig.arm.follow(Points(R, target[None]), FOLLOW_SPEED_MM_S)
            self._sample()
        finally:
            self.lock.release()

    # the RDT server's source: the reading of the latest period, as a sensor samples
    def wrench(self) -> np.ndarray:
        return self.latest

    def _sample(self) -> None:
        """What the peers serve until the next period: the wrench and the tool pose."""
        w = self.rig.force_torque.read()
        self.latest = np.r_[w.force_n, w.torque_nmm]
        self.latest_pose = self.rig.arm.pose().matrix

    # the pty's spindle
    def spindle(self, on: bool) -> None:
        with self.lock:
            self.rig.spindle.set_running(on)

    def render_pair(self, folder: Path, k: int) -> None:
        """The microscope's view now as pair ``k`` of the sequences, right then left, each
        renamed into place (a reader never sees half a file)."""
        with self.lock:
            pair = self.rig.camera.capture()
        for side, img in (("right", pair.right), ("left", pair.left)):
            tmp = folder / f".{side}.tmp.png"
            cv2.imwrite(str(tmp), cv2.cvtColor(np.asarray(img.pixels), cv2.COLOR_RGB2BGR))
            os.replace(tmp, folder / f"{side}_{k:04d}.png")

    def calibration_file(self, folder: Path) -> Path:
        yaml = folder / "stereo.yaml"
        write_opencv(yaml, lab_calibration(0))
        return yaml

    def go_home(self) -> None:
        with self.lock:
            self.rig.arm.follow(Points(R, self.start[None]), FOLLOW_SPEED_MM_S)
            self._sample()
