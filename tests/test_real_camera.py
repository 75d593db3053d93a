"""The OpenCV stereo camera fed from image sequences VideoCapture reads, the lab's
calibration files, and the checkerboard calibration on captured pairs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from loopback.video import RIGHT_T, K, board_views, write_pairs, write_side_by_side

from biomill_core.errors import ConfigError, HardwareFault, InputError
from biomill_hardware.real.calibrate import Board, calibrate_camera
from biomill_hardware.real.calibration_files import read_camera_info, read_opencv
from biomill_hardware.real.camera import OpenCvStereo, OpenCvStereoConfig
from biomill_hardware.real.common import RigClock


def test_calibrate_camera_on_captured_pairs_and_read_it_back(tmp_path: Path) -> None:
    left, right = write_pairs(tmp_path / "cal", board_views(Board(), 10))
    out = tmp_path / "stereo.yaml"
    lines: list[str] = []
    cal = calibrate_camera(
        OpenCvStereoConfig(left=left, right=right, sync="hardware"),
        out,
        Board(),
        10,
        0.0,
        lines.append,
    )
    assert "10 pairs used" in lines[-1]
    assert cal.reprojection_px < 0.5
    np.testing.assert_allclose(cal.left.k[0, 0], K[0, 0], rtol=0.05)
    np.testing.assert_allclose(cal.right_from_left.matrix[0, 3], RIGHT_T[0], atol=0.3)
    back = read_opencv(out)
    np.testing.assert_allclose(back.left.k, cal.left.k)
    np.testing.assert_allclose(back.right_from_left.matrix, cal.right_from_left.matrix)
    # the rig's camera with that calibration: pairs of its size, stamped in order
    files = OpenCvStereoConfig(left=left, right=right, sync="hardware", calibration=str(out))
    cam = OpenCvStereo(files, RigClock())
    cam.connect()
    try:
        a, b = cam.capture(), cam.capture()
        assert a.left.size == (320, 240) and b.time_s > a.time_s
    finally:
        cam.close()


def test_software_sync_refuses_a_pair_grabbed_too_far_apart(tmp_path: Path) -> None:
    left, right = write_pairs(tmp_path / "f", board_views(Board(), 1))
    yaml = tmp_path / "c.yaml"
    _write_stereo_yaml(yaml)
    cfg = OpenCvStereoConfig(left=left, right=right, calibration=str(yaml), max_skew_s=1e-9)
    cam = OpenCvStereo(cfg, RigClock())
    cam.connect()
    try:
        with pytest.raises(HardwareFault, match=r"grabs lie .* apart"):
            cam.capture()
    finally:
        cam.close()


def test_a_camera_that_stops_delivering_frames_is_a_fault(tmp_path: Path) -> None:
    views = board_views(Board(), 2)
    sbs = write_side_by_side(tmp_path / "sbs", views)
    yaml = tmp_path / "c.yaml"
    _write_stereo_yaml(yaml)
    cfg = OpenCvStereoConfig(left=sbs, calibration=str(yaml), read_timeout_s=0.2)
    cam = OpenCvStereo(cfg, RigClock())
    cam.connect()
    try:
        pair = cam.capture()
        np.testing.assert_array_equal(pair.left.pixels, views[0][0][:, :, ::-1])
        np.testing.assert_array_equal(pair.right.pixels, views[0][1][:, :, ::-1])
        cam.capture()
        with pytest.raises(HardwareFault, match="stopped delivering frames"):
            cam.capture()
    finally:
        cam.close()


def test_ros_camera_info_pair_gives_right_from_left(tmp_path: Path) -> None:
    b = 5.0
    for side, tx in (("left", 0.0), ("right", -400.0 * b)):
        (tmp_path / f"{side}.yaml").write_text(
            "image_width: 320\nimage_height: 240\ncamera_name: " + side + "\n"
            "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [400, 0, 160, 0, 400, 120, 0, 0, 1]\n"
            "distortion_model: plumb_bob\n"
            "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.1, 0, 0, 0, 0]\n"
            "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
            f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: [400, 0, 160, {tx}, 0, 400, 120,"
            " 0, 0, 0, 1, 0]\n"
        )
    cal = read_camera_info(tmp_path / "left.yaml", tmp_path / "right.yaml")
    np.testing.assert_allclose(cal.right_from_left.matrix[:3, 3], [-b, 0.0, 0.0])
    assert cal.left.dist[0] == pytest.approx(0.1) and cal.right.width == 320


def test_bad_calibration_input_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="camera_info_left and camera_info_right"):
        OpenCvStereoConfig(left="x.png").load_calibration()
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_width: 320\nimage_height: 240\nK1: [1, 2]\n")
    with pytest.raises(InputError, match="K1 has 2 values, need 9"):
        read_opencv(bad)
    assert "does not exist" in (OpenCvStereoConfig(left=str(tmp_path / "no.avi")).probe() or "")


def _write_stereo_yaml(path: Path) -> None:
    def mat(name: str, rows: int, data: str) -> str:
        cols = len(data.split(",")) // rows
        return (
            f"{name}: !!opencv-matrix\n  rows: {rows}\n  cols: {cols}\n  dt: d\n  data: [{data}]\n"
        )

    k = "400, 0, 160, 0, 400, 120, 0, 0, 1"
    path.write_text(
        "%YAML:1.0\n---\nimage_width: 320\nimage_height: 240\n"
        + mat("K1", 3, k)
        + mat("D1", 1, "0, 0, 0, 0, 0")
        + mat("K2", 3, k)
        + mat("D2", 1, "0, 0, 0, 0")
        + mat("R", 3, "1, 0, 0, 0, 1, 0, 0, 0, 1")
        + mat("T", 3, "-5, 0, 0")
    )
