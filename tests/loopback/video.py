"""A stereo camera as files VideoCapture reads: a checkerboard seen by two pinhole cameras
(homographies of the board plane), written as image sequences ``left_%04d.png`` and
``right_%04d.png``, or any frames as a side-by-side sequence."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from biomill_hardware.real.calibrate import Board

SIZE = (320, 240)
K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
RIGHT_R = Rotation.from_euler("y", -2.0, degrees=True).as_matrix()
RIGHT_T = np.array([-5.0, 0.0, 0.0])  # mm: the right camera 5 mm to the left camera's right
PX_PER_MM = 20


def _texture(board: Board) -> tuple[np.ndarray, np.ndarray]:
    """The board's image and the map from its pixels to board millimetres (corner 0 at 0)."""
    sq = board.square_mm
    margin = sq
    w_mm, h_mm = (board.cols + 1) * sq + 2 * margin, (board.rows + 1) * sq + 2 * margin
    img = np.full((int(h_mm * PX_PER_MM), int(w_mm * PX_PER_MM)), 255, np.uint8)
    for i in range(board.cols + 1):
        for j in range(board.rows + 1):
            if (i + j) % 2 == 0:
                x0, y0 = int((margin + i * sq) * PX_PER_MM), int((margin + j * sq) * PX_PER_MM)
                img[y0 : y0 + int(sq * PX_PER_MM), x0 : x0 + int(sq * PX_PER_MM)] = 0
    off = margin + sq  # the first inner corner
    to_mm = np.array([[1 / PX_PER_MM, 0, -off], [0, 1 / PX_PER_MM, -off], [0, 0, 1]])
    return img, to_mm


def board_views(board: Board, n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    tex, to_mm = _texture(board)
    views = []
    for _ in range(n):
        rot = Rotation.from_euler("xyz", rng.uniform(-25, 25, 3), degrees=True).as_matrix()
        t = np.array([rng.uniform(-12, -4), rng.uniform(-8, -3), rng.uniform(75, 95)])
        pair = []
        for r_c, t_c in ((np.eye(3), np.zeros(3)), (RIGHT_R, RIGHT_T)):
            r, tt = r_c @ rot, r_c @ t + t_c
            h = K @ np.column_stack([r[:, 0], r[:, 1], tt]) @ to_mm
            img = cv2.warpPerspective(tex, h, SIZE, flags=cv2.INTER_AREA, borderValue=160)
            pair.append(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
        views.append((pair[0], pair[1]))
    return views


def write_pairs(folder: Path, views: list[tuple[np.ndarray, np.ndarray]]) -> tuple[str, str]:
    folder.mkdir(parents=True, exist_ok=True)
    for i, (left, right) in enumerate(views):
        cv2.imwrite(str(folder / f"left_{i:04d}.png"), left)
        cv2.imwrite(str(folder / f"right_{i:04d}.png"), right)
    return str(folder / "left_%04d.png"), str(folder / "right_%04d.png")


def write_side_by_side(folder: Path, views: list[tuple[np.ndarray, np.ndarray]]) -> str:
    folder.mkdir(parents=True, exist_ok=True)
    for i, (left, right) in enumerate(views):
        cv2.imwrite(str(folder / f"sbs_{i:04d}.png"), np.hstack([left, right]))
    return str(folder / "sbs_%04d.png")
