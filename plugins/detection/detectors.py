"""Tool-tip detectors: the drill's burr centre in one microscope image (paper Sec. IV-D).

"The tip" is the centre of the spherical burr: the point the Arm reports (``Arm.tip``), which
the calibrators pair with the triangulated detections. A sphere's centre projects inside its
silhouette from any view, also where the neck hides part of the burr.

learned_tip: the paper's choice, a small U-Net-like heatmap regressor in two stages (coarse on
the frame reduced 8x, fine on a full-resolution crop around the coarse peak;
``biomill_plugins.detection.tipnet``), trained by ``scripts/train_tip_detector.py`` on frames
rendered in the simulated world. Confidence: the fine heatmap's peak.

classical_tip: no learning. The burr's gold colour against bone, eggshell, metal and the
background (the score 2G - R - B), the largest plausible blob, and a RANSAC circle fit to its
outline; the part of the outline the neck covers is a chord, not an arc, and falls out as
outliers. Confidence: the fraction of the outline on the circle and the blob's contrast.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from biomill_core.arrays import FloatArray
from biomill_core.component import ComponentSpec
from biomill_core.errors import ConfigError, InputError
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import ToolTipDetector
from biomill_core.paths import cache_dir, load_weights_file
from biomill_core.values import Image, ToolTipDetection

if TYPE_CHECKING:
    from biomill_plugins.detection.tipnet import TinyUNet

WEIGHTS_NAME = "tip_unet.pt"


def _rgb(image: Image) -> np.ndarray:
    px = np.asarray(image.pixels)
    if px.ndim != 3:
        raise InputError("tool-tip detection needs an RGB image (H, W, 3), got a grey one")
    return px


def weights_path(configured: str) -> Path:
    """``configured``, else the weights shipped in the package, else the cache's."""
    if configured:
        p = Path(configured)
        if not p.is_file():
            raise ConfigError(f"learned_tip: weights file {configured!r} does not exist")
        return p
    for p in (
        Path(__file__).parent / "weights" / WEIGHTS_NAME,
        cache_dir("detection") / WEIGHTS_NAME,
    ):
        if p.is_file():
            return p
    raise ConfigError(
        "learned_tip: no trained weights found (package weights/ or cache_dir('detection')); "
        "build them with: MUJOCO_GL=egl python scripts/train_tip_detector.py"
    )


@dataclass(frozen=True)
class LearnedConfig:
    """``weights``: a weights file ('' = the packaged ones, else the cache's);
    ``min_coarse``: below this coarse peak the tool is taken as not in view (None)."""

    weights: str = ""
    min_coarse: float = 0.25


class LearnedTip(ToolTipDetector):
    """Two-stage heatmap U-Net (coarse frame, fine crop)."""

    def __init__(self, config: LearnedConfig) -> None:

        from biomill_plugins.detection.tipnet import TinyUNet

        self.config = config
        # The weights are part of the configuration: loaded once, here (components are
        # sealed after construction).
        state = load_weights_file(
            weights_path(config.weights),
            "learned_tip",
            "`.venv/bin/python scripts/train_tip_detector.py`",
        )
        nets = []
        for key in ("coarse", "fine"):
            net = TinyUNet()
            net.load_state_dict(state[key])
            net.eval()
            nets.append(net)
        self._nets: tuple[TinyUNet, TinyUNet] = (nets[0], nets[1])

    def detect(self, image: Image) -> ToolTipDetection | None:
        import torch

        from biomill_plugins.detection import tipnet

        rgb = _rgb(image)
        coarse, fine = self._nets
        s = tipnet.COARSE_SCALE
        with torch.no_grad():
            p_c = torch.sigmoid(coarse(tipnet.to_tensor(tipnet.reduce(rgb))))[0].numpy()
            uc, vc, peak_c = tipnet.decode(p_c, 1)
            if peak_c < self.config.min_coarse:
                return None
            u0 = round(s * uc + (s - 1) / 2.0) - tipnet.CROP // 2
            v0 = round(s * vc + (s - 1) / 2.0) - tipnet.CROP // 2
            patch = tipnet.crop(rgb, u0, v0)
            p_f = torch.sigmoid(fine(tipnet.to_tensor(patch)))[0].numpy()
        uf, vf, peak_f = tipnet.decode(p_f, 3)
        return ToolTipDetection((u0 + uf, v0 + vf), float(np.clip(peak_f, 0.0, 1.0)))


@dataclass(frozen=True)
class ClassicalConfig:
    """Gold score 2G - R - B above ``score_threshold`` (DN) after a ``smooth_px`` Gaussian;
    blobs of ``min_area_px``-``max_area_px``; circle radius ``min_radius_px``-
    ``max_radius_px`` (the 0.5 mm burr is ~18 px at the working distance); RANSAC with
    ``inlier_px`` tolerance; ``full_contrast`` DN of mean blob score counts as full contrast."""

    score_threshold: float = 20.0
    smooth_px: float = 1.5
    min_area_px: int = 60
    max_area_px: int = 4000
    min_radius_px: float = 7.0
    max_radius_px: float = 35.0
    inlier_px: float = 1.2
    iterations: int = 150
    full_contrast: float = 35.0
    seed: int = 0


def fit_circle(pts: FloatArray) -> tuple[FloatArray, float]:
    """Algebraic least-squares circle (Kasa 1976): centre (2,) and radius."""
    a = np.c_[2 * pts, np.ones(len(pts))]
    b = (pts**2).sum(1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    c = sol[:2]
    return c, float(np.sqrt(max(sol[2] + c @ c, 0.0)))


class ClassicalTip(ToolTipDetector):
    """Colour segmentation of the burr and a robust circle fit to its outline."""

    def __init__(self, config: ClassicalConfig) -> None:
        self.config = config

    def detect(self, image: Image) -> ToolTipDetection | None:
        c = self.config
        rgb = _rgb(image).astype(np.float32)
        raw = 2.0 * rgb[..., 1] - rgb[..., 0] - rgb[..., 2]
        score = np.asarray(cv2.GaussianBlur(raw, (0, 0), c.smooth_px), dtype=np.float32)
        mask = (score > c.score_threshold).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        best: tuple[float, FloatArray, float] | None = None
        rng = np.random.default_rng(c.seed)
        for k in range(1, n):
            area = int(stats[k, cv2.CC_STAT_AREA])
            if not c.min_area_px <= area <= c.max_area_px:
                continue
            x, y, w, h = (int(stats[k, i]) for i in range(4))
            sub = (labels[y : y + h, x : x + w] == k).astype(np.uint8)
            contours, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            pts = np.concatenate([ct.reshape(-1, 2) for ct in contours]).astype(np.float64)
            pts += np.array([x, y])
            if len(pts) < 12:
                continue
            fit = self._ransac(pts, rng)
            if fit is None:
                continue
            centre, radius, frac = fit
            contrast = float(np.clip(score[labels == k].mean() / c.full_contrast, 0.0, 1.0))
            conf = float(np.clip((frac - 0.3) / 0.4, 0.0, 1.0)) * contrast
            if best is None or conf > best[0]:
                best = (conf, centre, radius)
        if best is None:
            return None
        conf, centre, _ = best
        return ToolTipDetection((float(centre[0]), float(centre[1])), conf)

    def _ransac(
        self, pts: FloatArray, rng: np.random.Generator
    ) -> tuple[FloatArray, float, float] | None:
        c = self.config
        best_in: np.ndarray | None = None
        for _ in range(c.iterations):
            tri = pts[rng.choice(len(pts), 3, replace=False)]
            centre, r = fit_circle(tri)
            if not c.min_radius_px <= r <= c.max_radius_px:
                continue
            inl = np.abs(np.linalg.norm(pts - centre, axis=1) - r) < c.inlier_px
            if best_in is None or inl.sum() > best_in.sum():
                best_in = inl
        if best_in is None or best_in.sum() < 8:
            return None
        centre, r = fit_circle(pts[best_in])
        if not c.min_radius_px <= r <= c.max_radius_px:
            return None
        # Pixel-boundary contour points lie half a pixel outside the blob on average; the
        # centre is unaffected, so only the radius would carry that bias.
        return centre, r, float(best_in.mean())


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            ToolTipDetector,
            "learned_tip",
            LearnedTip,
            LearnedConfig,
            "U-Net-like heatmap regressor (coarse frame + fine crop), trained on sim renders.",
        ),
        ComponentSpec(
            ToolTipDetector,
            "classical_tip",
            ClassicalTip,
            ClassicalConfig,
            "Burr colour segmentation and a RANSAC circle fit to its outline (no learning).",
        ),
    ]
