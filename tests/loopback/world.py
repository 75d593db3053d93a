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
        self.latest = self._read_wrench()

    def _park_point(self) -> np.ndarray:
        with self.lock:
            self.rig.arm.retract()
            park = self.rig.arm.tip().xyz[0].copy()
        return park

    # the rosbridge peer's arm
    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            m = self.rig.arm.pose().matrix
        return m[:3, 3].copy(), m[:3, :3].copy()

    def command(self, xyz_mm: np.ndarray) -> None:
        self.target = xyz_mm

    def tick(self) -> None:
        """One control period of the world, towards the latest target (the peer's clock)."""
        target = self.target
        if target is None:
            target = self.rig.arm.tip().xyz[0]
        with self.lock:
            self.rig.arm.follow(Points(R, target[None]), FOLLOW_SPEED_MM_S)
            self.latest = self._read_wrench()

    # the RDT server's source: the reading of the latest period, as a sensor samples
    def wrench(self) -> np.ndarray:
        return self.latest

    def _read_wrench(self) -> np.ndarray:
        w = self.rig.force_torque.read()
        return np.r_[w.force_n, w.torque_nmm]

    # the pty's spindle
    def spindle(self, on: bool) -> None:
        with self.lock:
            self.rig.spindle.set_running(on)

    def render_sequence(self, folder: Path, frames: int) -> tuple[str, str, Path]:
        """The microscope's view with the tool parked, as ``frames`` pairs (links to one
        render: the specimen does not change until milling), and the lab's calibration."""
        folder.mkdir(parents=True, exist_ok=True)
        with self.lock:
            pair = self.rig.camera.capture()
            cal = lab_calibration(0)
        for side, img in (("left", pair.left), ("right", pair.right)):
            first = folder / f"{side}_0000.png"
            cv2.imwrite(str(first), cv2.cvtColor(np.asarray(img.pixels), cv2.COLOR_RGB2BGR))
            for i in range(1, frames):
                os.symlink(first.name, folder / f"{side}_{i:04d}.png")
        yaml = folder / "stereo.yaml"
        write_opencv(yaml, cal)
        return str(folder / "left_%04d.png"), str(folder / "right_%04d.png"), yaml

    def go_home(self) -> None:
        with self.lock:
            self.rig.arm.follow(Points(R, self.start[None]), FOLLOW_SPEED_MM_S)
