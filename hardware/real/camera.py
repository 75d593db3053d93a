"""The stereo camera through OpenCV: two ``VideoCapture`` sources, or one side-by-side one.

``software`` sync grabs both back to back and refuses a pair whose grabs lie more than
``max_skew_s`` apart; ``hardware`` sync trusts the cameras' shared trigger. A pair is stamped
with the rig time of its grab. Every grab is bounded by ``read_timeout_s`` (a camera that
stops delivering frames is a fault, not a hang). The calibration is the lab's, from OpenCV
FileStorage YAML or two ROS camera_info files."""

from __future__ import annotations

import concurrent.futures
import glob
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import cv2
import numpy as np
from annotated_types import Ge, Gt, Le

from biomill_core.errors import ConfigError, HardwareFault
from biomill_core.interfaces import StereoCamera
from biomill_core.values import Image, StereoCalibration, StereoPair
from biomill_hardware.real.calibration_files import read_camera_info, read_opencv
from biomill_hardware.real.common import RigClock


@dataclass(frozen=True)
class OpenCvStereoConfig:
    """``left`` / ``right``: a device index ("0"), a device path, a video file, an image
    sequence ("left_%04d.png") or a stream URL; ``right = ""``: ``left`` is one side-by-side
    device (left half, right half). ``calibration``: FileStorage YAML; or
    ``camera_info_left`` and ``camera_info_right``. ``flush_frames``: frames each source
    has buffered, dropped before every pair, so that a pair is taken after the request."""

    left: str = "0"
    right: str = ""
    sync: Literal["hardware", "software"] = "software"
    max_skew_s: Annotated[float, Gt(0.0), Le(0.1)] = 0.005
    width: Annotated[int, Ge(0), Le(16384)] = 0
    height: Annotated[int, Ge(0), Le(16384)] = 0
    read_timeout_s: Annotated[float, Gt(0.0), Le(10.0)] = 1.0
    flush_frames: Annotated[int, Ge(0), Le(10)] = 0
    calibration: str = ""
    camera_info_left: str = ""
    camera_info_right: str = ""

    def probe(self) -> str | None:
        for src in (self.left, self.right):
            if not src or src.isdigit() or "://" in src:
                continue
            if "%" in src:
                if not glob.glob(src.split("%", 1)[0] + "*"):
                    return f"camera: no images match {src!r}"
            elif not os.path.exists(src):
                return f"camera: {src!r} does not exist"
        return None

    def load_calibration(self) -> StereoCalibration:
        if self.calibration and not (self.camera_info_left or self.camera_info_right):
            return read_opencv(Path(self.calibration))
        if self.camera_info_left and self.camera_info_right and not self.calibration:
            return read_camera_info(Path(self.camera_info_left), Path(self.camera_info_right))
        raise ConfigError(
            "camera: give the lab's calibration as calibration = FileStorage YAML, or as both "
            "camera_info_left and camera_info_right (not both forms)"
        )


def _open(source: str, width: int, height: int) -> Any:
    if source.isdigit():
        cap = cv2.VideoCapture(int(source))
    elif "%" in source:  # OpenCV's own sequence reader reads each file as it is grabbed
        cap = cv2.VideoCapture(source, cv2.CAP_IMAGES)
    else:
        cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        raise HardwareFault(f"camera: cannot open {source!r}")
    if width and height:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
    return cap


class OpenCvStereo(StereoCamera):
    def __init__(self, config: OpenCvStereoConfig, clock: RigClock) -> None:
        self.config = config
        self._clock = clock
        self._caps: list[Any] = []
        self._calibration: StereoCalibration | None = None
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="camera")
        self._dead: str | None = None

    def connect(self, calibrated: bool = True) -> None:
        c = self.config
        if calibrated:
            self._calibration = c.load_calibration()
        sources = [c.left] if not c.right else [c.left, c.right]
        for src in sources:
            self._caps.append(_open(src, c.width, c.height))

    def close(self) -> None:
        for cap in self._caps:
            cap.release()
        self._caps = []
        self._pool.shutdown(wait=False, cancel_futures=True)

    def _grab(self, cap: Any, which: str) -> float:
        """One frame, retried until ``read_timeout_s`` (a sequence not yet written, a
        device between frames); a grab that hangs past it marks the camera dead."""
        limit = self.config.read_timeout_s
        why = f"camera: the {which} camera stopped delivering frames (none within {limit} s)"
        deadline = time.monotonic() + limit
        while True:
            fut = self._pool.submit(cap.grab)
            try:
                ok = fut.result(timeout=max(0.0, deadline - time.monotonic()))
            except concurrent.futures.TimeoutError:
                if not fut.done():
                    self._dead = why
                raise HardwareFault(why) from None
            if ok:
                return self._clock.now()
            if time.monotonic() > deadline:
                raise HardwareFault(why)
            time.sleep(0.005)

    def _retrieve(self, cap: Any, which: str) -> np.ndarray:
        ok, frame = cap.retrieve()
        if not ok or frame is None or frame.ndim != 3 or frame.dtype != np.uint8:
            raise HardwareFault(f"camera: the {which} camera returned no usable frame")
        rgb: np.ndarray = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        return rgb

    def raw_pair(self) -> StereoPair:
        """One pair as the cameras give it, whatever the calibration says (for calibrating)."""
        if self._dead is not None:
            raise HardwareFault(self._dead)
        if not self._caps:
            raise HardwareFault("camera: not connected")
        for _ in range(self.config.flush_frames):  # frames buffered before the request
            for cap in self._caps:
                self._grab(cap, "buffered")
        if len(self._caps) == 1:
            t = self._grab(self._caps[0], "side-by-side")
            frame = self._retrieve(self._caps[0], "side-by-side")
            half = frame.shape[1] // 2
            left, right = frame[:, :half], frame[:, half : 2 * half]
        else:
            t = self._grab(self._caps[0], "left")
            t_r = self._grab(self._caps[1], "right")
            if self.config.sync == "software" and t_r - t > self.config.max_skew_s:
                raise HardwareFault(
                    f"camera: the pair's grabs lie {(t_r - t) * 1000:.1f} ms apart (limit "
                    f"{self.config.max_skew_s * 1000:.1f} ms)"
                )
            left = self._retrieve(self._caps[0], "left")
            right = self._retrieve(self._caps[1], "right")
        return StereoPair(Image(np.ascontiguousarray(left)), Image(np.ascontiguousarray(right)), t)

    def capture(self) -> StereoPair:
        pair = self.raw_pair()
        cal = self.calibration()
        if pair.left.size != (cal.left.width, cal.left.height):
            w, h = pair.left.size
            raise HardwareFault(
                f"camera: frames are {w}x{h}, the calibration's {cal.left.width}x{cal.left.height}"
            )
        return pair

    def calibration(self) -> StereoCalibration:
        if self._calibration is None:
            self._calibration = self.config.load_calibration()
        return self._calibration

    def self_check(self) -> str:
        pair = self.capture()
        w, h = pair.left.size
        return f"one pair {w}x{h}"
