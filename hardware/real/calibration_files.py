"""A lab's stereo calibration from OpenCV FileStorage YAML or a pair of ROS camera_info
files, and back to FileStorage YAML. Lengths in the files must be millimetres.

FileStorage (as ``stereoCalibrate`` leaves it): ``K1 D1 K2 D2`` (or ``M1 M2``), ``R T``
(right from left), ``image_width image_height``, optionally ``rms``. ROS camera_info (the
camera_calibration_parsers layout): ``camera_matrix``, ``distortion_coefficients``,
``rectification_matrix``, ``projection_matrix``; the right camera's projection carries the
baseline, ``P[0, 3] = -f B``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from biomill_core.arrays import FloatArray
from biomill_core.errors import InputError
from biomill_core.frames import CamRight, Mi
from biomill_core.geometry import Transform
from biomill_core.values import CameraIntrinsics, StereoCalibration


def _open(path: Path) -> Any:
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"calibration file {str(path)!r} cannot be read ({exc})") from None
    except UnicodeDecodeError:
        raise InputError(f"calibration file {str(path)!r} is not text (YAML)") from None
    if not text.lstrip().startswith("%YAML"):
        text = "%YAML:1.0\n---\n" + text  # ROS writes plain YAML; FileStorage wants the tag
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except cv2.error as exc:
        raise InputError(f"calibration file {str(path)!r} is not YAML ({exc.err})") from None
    if not fs.isOpened():
        raise InputError(f"calibration file {str(path)!r} is not YAML")
    return fs


def _values(fs: Any, names: tuple[str, ...], where: Path) -> tuple[str, FloatArray]:
    """A node's numbers, from an OpenCV matrix or a ROS ``{rows, cols, data}`` table."""
    for name in names:
        node = fs.getNode(name)
        if node.empty():
            continue
        seq = node
        if node.isMap() and not node.getNode("data").empty():
            seq = node.getNode("data")
        if seq.isSeq():
            values = np.array([seq.at(i).real() for i in range(seq.size())], dtype=np.float64)
        else:
            try:
                mat = node.mat()
            except cv2.error:
                mat = None
            values = np.asarray(mat if mat is not None else [], dtype=np.float64).ravel()
        if not np.all(np.isfinite(values)):
            raise InputError(f"calibration file {str(where)!r}: {name} is not finite")
        return name, values
    raise InputError(f"calibration file {str(where)!r} has no {' or '.join(names)}")


def _matrix(fs: Any, names: tuple[str, ...], shape: tuple[int, ...], where: Path) -> FloatArray:
    name, values = _values(fs, names, where)
    need = int(np.prod(shape))
    if values.size != need:
        raise InputError(
            f"calibration file {str(where)!r}: {name} has {values.size} values, need {need}"
        )
    return values.reshape(shape)


def _dist5(fs: Any, name: str, where: Path) -> FloatArray:
    """OpenCV's 5-term distortion (k1 k2 p1 p2 k3); 4 terms leave k3 at 0."""
    _, d = _values(fs, (name,), where)
    if d.size not in (4, 5, 8, 12, 14):
        raise InputError(f"calibration file {str(where)!r}: {name} has {d.size} terms")
    out = np.zeros(5)
    out[: min(5, d.size)] = d[:5]
    return out


def _size(fs: Any, where: Path) -> tuple[int, int]:
    w, h = fs.getNode("image_width"), fs.getNode("image_height")
    if w.empty() or h.empty() or w.real() < 1 or h.real() < 1:
        raise InputError(f"calibration file {str(where)!r} needs image_width and image_height")
    return int(w.real()), int(h.real())


def read_opencv(path: Path) -> StereoCalibration:
    fs = _open(path)
    w, h = _size(fs, path)
    k1 = _matrix(fs, ("K1", "M1"), (3, 3), path)
    k2 = _matrix(fs, ("K2", "M2"), (3, 3), path)
    d1, d2 = _dist5(fs, "D1", path), _dist5(fs, "D2", path)
    m = np.eye(4)
    m[:3, :3] = _matrix(fs, ("R",), (3, 3), path)
    m[:3, 3] = _matrix(fs, ("T",), (3,), path)
    rms_node = fs.getNode("rms")
    rms = float(rms_node.real()) if not rms_node.empty() else float("nan")
    return StereoCalibration(
        CameraIntrinsics(k1, d1, w, h),
        CameraIntrinsics(k2, d2, w, h),
        Transform(Mi, CamRight, m),
        rms if np.isfinite(rms) else 0.0,
    )


def read_camera_info(left: Path, right: Path) -> StereoCalibration:
    cams = []
    for path in (left, right):
        fs = _open(path)
        w, h = _size(fs, path)
        k = _matrix(fs, ("camera_matrix",), (3, 3), path)
        d = _dist5(fs, "distortion_coefficients", path)
        rect = _matrix(fs, ("rectification_matrix",), (3, 3), path)
        proj = _matrix(fs, ("projection_matrix",), (3, 4), path)
        cams.append((CameraIntrinsics(k, d, w, h), rect, proj))
    (kl, rl, _), (kr, rr, pr) = cams
    baseline = -pr[0, 3] / pr[0, 0]
    m = np.eye(4)
    m[:3, :3] = rr.T @ rl  # left -> rectified -> right
    m[:3, 3] = -rr.T @ np.array([baseline, 0.0, 0.0])
    return StereoCalibration(kl, kr, Transform(Mi, CamRight, m), 0.0)


def write_opencv(path: Path, cal: StereoCalibration) -> None:
    tmp = path.with_name(f".{path.name}.tmp.yaml")
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", cal.left.width)
    fs.write("image_height", cal.left.height)
    fs.write("K1", np.asarray(cal.left.k))
    fs.write("D1", np.asarray(cal.left.dist))
    fs.write("K2", np.asarray(cal.right.k))
    fs.write("D2", np.asarray(cal.right.dist))
    fs.write("R", np.asarray(cal.right_from_left.matrix[:3, :3]))
    fs.write("T", np.asarray(cal.right_from_left.matrix[:3, 3]))
    fs.write("rms", float(cal.reprojection_px))
    fs.release()
    tmp.replace(path)  # atomic: no half-written calibration
