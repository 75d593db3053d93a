"""The lab's stereo calibration on the real camera: the checkerboard procedure of the
simulated microscope's ``lab_calibration`` (``findChessboardCornersSB``, ``calibrateCamera``
per camera with k3 fixed, ``stereoCalibrate`` with the intrinsics fixed), on captured pairs."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from biomill_core.errors import HardwareFault
from biomill_core.frames import CamRight, Mi
from biomill_core.geometry import Transform
from biomill_core.values import CameraIntrinsics, Image, StereoCalibration, StereoPair
from biomill_hardware.real.calibration_files import write_opencv
from biomill_hardware.real.camera import OpenCvStereo, OpenCvStereoConfig
from biomill_hardware.real.common import RigClock

MIN_PAIRS = 8  # as lab_calibration: fewer views leave the intrinsics poorly conditioned


@dataclass(frozen=True)
class Board:
    """``cols`` x ``rows`` inner corners of ``square_mm`` squares."""

    cols: int = 9
    rows: int = 6
    square_mm: float = 2.0

    def object_points(self) -> np.ndarray:
        grid = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2)
        pts = np.zeros((self.cols * self.rows, 3), np.float32)
        pts[:, :2] = grid * self.square_mm
        return pts


def find_corners(image: Image, board: Board) -> np.ndarray | None:
    px = image.pixels
    grey = px if px.ndim == 2 else cv2.cvtColor(px, cv2.COLOR_RGB2GRAY)
    ok, c = cv2.findChessboardCornersSB(
        grey, (board.cols, board.rows), flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    )
    return c.astype(np.float32) if ok else None


def calibrate_stereo(pairs: Sequence[StereoPair], board: Board) -> tuple[StereoCalibration, int]:
    """The calibration from the pairs in which both cameras see the whole board, and how
    many such pairs there were; ``HardwareFault`` below ``MIN_PAIRS``."""
    obj = board.object_points()
    found_l: list[np.ndarray] = []
    found_r: list[np.ndarray] = []
    for pair in pairs:
        cl, cr = find_corners(pair.left, board), find_corners(pair.right, board)
        if cl is not None and cr is not None:
            found_l.append(cl)
            found_r.append(cr)
    n = len(found_l)
    if n < MIN_PAIRS:
        raise HardwareFault(
            f"calibrate-camera: the {board.cols}x{board.rows} board was found in {n} of "
            f"{len(pairs)} pairs; need {MIN_PAIRS} (move the board through the view)"
        )
    w, h = pairs[0].left.size
    objs = [obj] * n
    flags = cv2.CALIB_FIX_K3
    _, k_l, d_l, _, _ = cv2.calibrateCamera(objs, found_l, (w, h), None, None, flags=flags)
    _, k_r, d_r, _, _ = cv2.calibrateCamera(objs, found_r, (w, h), None, None, flags=flags)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-9)
    rms, k_l, d_l, k_r, d_r, rot, trans, _, _ = cv2.stereoCalibrate(
        objs, found_l, found_r, k_l, d_l, k_r, d_r, (w, h),
        flags=cv2.CALIB_FIX_INTRINSIC, criteria=crit,
    )  # fmt: skip
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = np.asarray(trans).ravel()
    f64 = np.float64
    cal = StereoCalibration(
        CameraIntrinsics(np.asarray(k_l, f64), np.asarray(d_l, f64).ravel()[:5], w, h),
        CameraIntrinsics(np.asarray(k_r, f64), np.asarray(d_r, f64).ravel()[:5], w, h),
        Transform(Mi, CamRight, m),
        float(rms),
    )
    return cal, n


def calibrate_camera(
    config: OpenCvStereoConfig,
    out: Path,
    board: Board,
    pairs: int,
    interval_s: float,
    echo: Callable[[str], None],
) -> StereoCalibration:
    """Capture ``pairs`` pairs ``interval_s`` apart (the lab moves the board between them),
    calibrate, and write FileStorage YAML to ``out`` (the rig file's ``calibration``)."""
    cam = OpenCvStereo(config, RigClock())
    cam.connect(calibrated=False)
    taken: list[StereoPair] = []
    try:
        for i in range(pairs):
            pair = cam.raw_pair()
            taken.append(pair)
            seen = find_corners(pair.left, board) is not None
            echo(f"pair {i + 1}/{pairs}: board {'found' if seen else 'not found'} in the left view")
            time.sleep(interval_s)
    finally:
        cam.close()
    cal, used = calibrate_stereo(taken, board)
    write_opencv(out, cal)
    echo(f"{used} pairs used, stereo RMS {cal.reprojection_px:.3f} px, written to {out}")
    return cal
