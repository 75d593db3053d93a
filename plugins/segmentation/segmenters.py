"""Segmenters of the left microscope image into the prior's classes (paper Sec. IV-C).

``learned_unet``: a small U-Net in torch (the paper uses Mask2Former; four levels of two 3x3
convolutions, 12-64 channels, about 0.19 M parameters, so it trains and runs on two CPU
cores). It works
at half the sensor's resolution (56 um per pixel at the working distance; the 0.25 mm suture
bands are 4-5 px wide there) and its logits are upsampled bilinearly to full resolution.
Its weights are built by ``scripts/train_segmenter.py`` from images rendered of simulated
specimens of the shared scans (never committed: they derive from the GPL-3.0 maga2017 data)
into ``cache_dir("segmentation")``; loading checks the weights' class scheme against the
prior's and refuses a mismatch (``InputError``). The weights' metadata lists the scans held
out of training (``training_split``).

``classical``: no learning. Sutures are dark, thin ridges in the bone's speckle: a
black-top-hat at a scale just above the suture's width, smoothed along each of 12 directions
with an oriented line filter, gives a ridge map; the bone is the textured, bright region. The
sagittal suture is the strongest near-vertical line through the bone (Hough-like search over
the ridge map), the coronal and lambdoid sutures the strongest transverse ridges anterior and
posterior of its middle; regions follow from the three lines (left/right of the midline,
frontal anterior of the coronal, parietal between, interparietal posterior of the lambdoid).
It assumes the microscope's usual view, anterior up in the image; a view turned by more than
about 30 deg breaks it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from biomill_core.component import ComponentSpec
from biomill_core.errors import InputError
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Segmenter
from biomill_core.paths import cache_dir, load_weights_file
from biomill_core.values import Image, LabelMask, LabelScheme

WEIGHTS_VERSION = 1
WEIGHTS_NAME = f"learned_unet-v{WEIGHTS_VERSION}.pt"
DOWNSAMPLE = 2
MEAN = (0.45, 0.43, 0.41)
STD = (0.25, 0.25, 0.25)


def default_weights_path() -> Path:
    return cache_dir("segmentation") / WEIGHTS_NAME


# ---------------------------------------------------------------- the network


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class SmallUNet(nn.Module):
    """A four-level U-Net: ``widths`` channels per level, skip connections, 1x1 head."""

    def __init__(self, classes: int, widths: tuple[int, ...] = (12, 24, 48, 64)) -> None:
        super().__init__()
        self.widths = widths
        self.down = nn.ModuleList()
        cin = 3
        for w in widths:
            self.down.append(_block(cin, w))
            cin = w
        self.up = nn.ModuleList()
        self.fuse = nn.ModuleList()
        for w_hi, w_lo in zip(widths[::-1][:-1], widths[::-1][1:], strict=True):
            self.up.append(nn.ConvTranspose2d(w_hi, w_lo, 2, stride=2))
            self.fuse.append(_block(2 * w_lo, w_lo))
        self.head = nn.Conv2d(widths[0], classes, 1)

    @property
    def stride(self) -> int:
        return int(2 ** (len(self.widths) - 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, blk in enumerate(self.down):
            if i:
                x = F.max_pool2d(x, 2)
            x = blk(x)
            skips.append(x)
        for up, fuse, skip in zip(self.up, self.fuse, skips[::-1][1:], strict=True):
            x = fuse(torch.cat([up(x), skip], dim=1))
        out: torch.Tensor = self.head(x)
        return out


def to_input(rgb: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 (already at the network's resolution) -> (1, 3, H, W) normalised."""
    x = torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0)
    x = (x - torch.tensor(MEAN)) / torch.tensor(STD)
    return x.permute(2, 0, 1).unsqueeze(0)


def half_resolution(rgb: np.ndarray) -> np.ndarray:
    h, w = rgb.shape[:2]
    out: np.ndarray = cv2.resize(
        rgb, (w // DOWNSAMPLE, h // DOWNSAMPLE), interpolation=cv2.INTER_AREA
    )
    return out


def predict_logits(model: SmallUNet, rgb_small: np.ndarray) -> torch.Tensor:
    """Logits (1, C, h, w) of a half-resolution image, padded to the network's stride."""
    h, w = rgb_small.shape[:2]
    s = model.stride
    ph, pw = (-h) % s, (-w) % s
    x = to_input(rgb_small)
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph), mode="replicate")
    with torch.no_grad():
        out: torch.Tensor = model(x)[:, :, :h, :w]
    return out


# ---------------------------------------------------------------- learned_unet


@dataclass(frozen=True)
class LearnedUnetConfig:
    """``weights``: the weights file ("" = ``cache_dir("segmentation")/learned_unet-v1.pt``,
    built by ``scripts/train_segmenter.py``); ``threads``: torch CPU threads."""

    weights: str = ""
    threads: int = 2


def load_weights(path: Path) -> tuple[SmallUNet, dict[str, Any]]:
    """The network and its metadata (scheme, training split, seed, training figures)."""
    if not path.is_file():
        raise InputError(
            f"learned_unet: no weights at {str(path)!r}; build them with "
            "`.venv/bin/python scripts/train_segmenter.py` (renders the shared scans and "
            "trains for about 15 min on 2 CPU cores)"
        )
    blob = load_weights_file(path, "learned_unet", "`.venv/bin/python scripts/train_segmenter.py`")
    meta: dict[str, Any] = json.loads(blob["meta"])
    model = SmallUNet(len(meta["scheme"]), tuple(meta["widths"]))
    model.load_state_dict(blob["state"])
    model.eval()
    return model, meta


class LearnedUnet(Segmenter):
    """A small U-Net trained on rendered specimens of the shared scans."""

    def __init__(self, config: LearnedUnetConfig) -> None:
        if config.threads < 1:
            raise InputError(f"learned_unet: threads must be >= 1, got {config.threads}")
        self.config = config
        self._path = Path(config.weights) if config.weights else default_weights_path()
        self._cache: dict[str, Any] = {}  # the loaded network: built once, not run state

    def _model(self) -> tuple[SmallUNet, dict[str, Any]]:
        if "model" not in self._cache:
            self._cache["model"], self._cache["meta"] = load_weights(self._path)
        return self._cache["model"], self._cache["meta"]

    def training_split(self) -> dict[str, list[str]]:
        """The scans the weights were trained on and those held out of training."""
        _, meta = self._model()
        return {"training": list(meta["training_scans"]), "held_out": list(meta["held_out"])}

    def segment(self, image: Image, scheme: LabelScheme) -> LabelMask:
        model, meta = self._model()
        if tuple(meta["scheme"]) != scheme.names:
            raise InputError(
                f"learned_unet: the weights at {str(self._path)!r} classify "
                f"{tuple(meta['scheme'])}, not the prior's {scheme.names}"
            )
        px = np.asarray(image.pixels)
        if px.ndim != 3:
            raise InputError("learned_unet needs an RGB image (H, W, 3)")
        torch.set_num_threads(self.config.threads)
        logits = predict_logits(model, half_resolution(px))
        h, w = px.shape[:2]
        full = F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)
        labels = full.argmax(dim=1)[0].numpy().astype(np.int64)
        return LabelMask(labels, scheme)


# ---------------------------------------------------------------- classical


@dataclass(frozen=True)
class ClassicalConfig:
    """Scales in pixels of the full-resolution image (28 um per pixel at 120 mm).

    ``tophat_px``: structuring element of the black top-hat (wider than a suture's dark
    core of about 4 px); ``line_px``: length of the oriented line filters; ``min_texture``:
    grey-level std over 7 px that marks bone rather than the featureless surround;
    ``band_px``: half-width of the suture bands drawn along the found lines (0.125 mm);
    ``min_brightness``: bone is brighter than this grey level.
    """

    tophat_px: int = 15
    line_px: int = 41
    orientations: int = 12
    min_texture: float = 3.0
    min_brightness: float = 90.0
    band_px: float = 4.5


class Classical(Segmenter):
    """No learning: suture ridges by oriented filters, regions from the suture lines."""

    def __init__(self, config: ClassicalConfig) -> None:
        if config.tophat_px < 3 or config.line_px < 5 or config.orientations < 4:
            raise InputError("classical: need tophat_px >= 3, line_px >= 5, orientations >= 4")
        self.config = config

    def segment(self, image: Image, scheme: LabelScheme) -> LabelMask:
        need = (
            "background", "sagittal", "coronal", "lambdoid", "frontal_left", "frontal_right",
            "parietal_left", "parietal_right", "interparietal",
        )  # fmt: skip
        if scheme.names != need:
            raise InputError(
                f"classical knows the mouse skull's classes {need}, not {scheme.names}"
            )
        px = np.asarray(image.pixels)
        grey = cv2.cvtColor(px, cv2.COLOR_RGB2GRAY) if px.ndim == 3 else px
        labels = classical_labels(grey, self.config)
        return LabelMask(labels, scheme)


def _line_kernel(length: int, angle: float) -> np.ndarray:
    k = np.zeros((length, length), np.float32)
    c = (length - 1) / 2
    d = np.array([np.cos(angle), np.sin(angle)])
    for t in np.linspace(-c, c, 2 * length):
        x, y = c + t * d
        k[round(y), round(x)] = 1.0
    out: np.ndarray = k / k.sum()
    return out


def _bone_mask(grey: np.ndarray, c: ClassicalConfig) -> np.ndarray:
    g = grey.astype(np.float32)
    mean = cv2.blur(g, (7, 7))
    std = np.sqrt(np.maximum(cv2.blur(g * g, (7, 7)) - mean * mean, 0.0))
    smooth = cv2.blur(g, (31, 31))
    raw = ((std >= c.min_texture) & (smooth >= c.min_brightness)).astype(np.uint8)
    closed = cv2.morphologyEx(raw, cv2.MORPH_CLOSE, np.ones((15, 15), np.uint8))
    opened = cv2.morphologyEx(closed, cv2.MORPH_OPEN, np.ones((15, 15), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(opened)
    if n <= 1:
        return np.zeros(grey.shape, bool)
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    out: np.ndarray = lab == biggest
    return out


def _ridges(grey: np.ndarray, c: ClassicalConfig) -> tuple[np.ndarray, np.ndarray]:
    """Ridge strength and its orientation (radians, 0 = along image x)."""
    g = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), 1.0)
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (c.tophat_px, c.tophat_px))
    hat = cv2.morphologyEx(g, cv2.MORPH_BLACKHAT, se)
    best = np.zeros_like(hat)
    ang = np.zeros_like(hat)
    for i in range(c.orientations):
        a = np.pi * i / c.orientations
        r = cv2.filter2D(hat, -1, _line_kernel(c.line_px, a))
        better = r > best
        best[better] = r[better]
        ang[better] = a
    return best, ang


def _fit_line(
    ys: np.ndarray, xs: np.ndarray, w: np.ndarray, along_y: bool
) -> tuple[float, float, float]:
    """Weighted quadratic fit x(y) (along_y) or y(x): coefficients (a, b, c) of a t^2 + b t + c."""
    t, v = (ys, xs) if along_y else (xs, ys)
    deg = 1 if along_y else 2
    coef = np.polyfit(t.astype(np.float64), v.astype(np.float64), deg, w=np.sqrt(w))
    if deg == 1:
        return 0.0, float(coef[0]), float(coef[1])
    return float(coef[0]), float(coef[1]), float(coef[2])


def classical_labels(grey: np.ndarray, c: ClassicalConfig) -> np.ndarray:
    """(H, W) labels of ``SCHEME`` order from a grey image (module docstring)."""
    h, w = grey.shape
    out = np.zeros((h, w), np.int64)
    bone = _bone_mask(grey, c)
    if bone.sum() < 2000:
        return out
    ridge, ang = _ridges(grey, c)
    ridge = np.where(cv2.erode(bone.astype(np.uint8), np.ones((21, 21), np.uint8)) > 0, ridge, 0)
    ys, xs = np.nonzero(bone)
    y0, y1, x0, x1 = ys.min(), ys.max(), xs.min(), xs.max()
    strong = ridge > np.percentile(ridge[bone], 90)
    vertical = strong & (np.abs(np.cos(ang)) < np.cos(np.radians(60)))  # line within 30 deg of y
    horizontal = strong & (np.abs(np.cos(ang)) > np.cos(np.radians(40)))

    # Sagittal: the column band with the most vertical ridge mass near the bone's centre.
    cols = np.arange(w)
    col_mass = np.bincount(np.nonzero(vertical)[1], weights=ridge[vertical], minlength=w)
    mass = np.convolve(col_mass, np.ones(15), mode="same")
    centre = (x0 + x1) / 2
    mass = mass * (np.abs(cols - centre) < 0.25 * (x1 - x0))
    xc = int(np.argmax(mass))
    sel = vertical & (np.abs(cols[None, :] - xc) < 20)
    vy, vx = np.nonzero(sel)
    if len(vy) < 20:
        return out
    _, b_s, c_s = _fit_line(vy, vx, ridge[vy, vx], along_y=True)
    rows = np.arange(h)
    mid_x = b_s * rows + c_s  # midline x per row

    # Transverse sutures: rows with the most horizontal ridge mass, anterior (up) and posterior.
    hy, hx = np.nonzero(horizontal & (np.abs(cols[None, :] - mid_x[:, None]) > 25))
    if len(hy) < 40:
        return out
    row_mass = np.bincount(hy, weights=ridge[hy, hx], minlength=h)
    rmass = np.convolve(row_mass, np.ones(15), mode="same")
    ymid = (y0 + y1) / 2
    top = rmass * (rows < ymid)
    bot = rmass * (rows >= ymid)
    yc, yl = int(np.argmax(top)), int(np.argmax(bot))

    def transverse(yr: int) -> np.ndarray:
        near = np.abs(hy - yr) < 30
        a, b, cc = _fit_line(hy[near], hx[near], ridge[hy[near], hx[near]], along_y=False)
        out_y: np.ndarray = a * cols**2 + b * cols + cc
        return out_y

    cor_y, lam_y = transverse(yc), transverse(yl)
    yy, xx = np.mgrid[0:h, 0:w]
    right_of_mid = xx > mid_x[:, None]  # image right is the animal's right (dorsal view)
    frontal = yy < cor_y[None, :]
    interpar = yy > lam_y[None, :]
    idx = {n: i for i, n in enumerate(
        ("background", "sagittal", "coronal", "lambdoid", "frontal_left", "frontal_right",
         "parietal_left", "parietal_right", "interparietal")
    )}  # fmt: skip
    out[bone & frontal & ~right_of_mid] = idx["frontal_left"]
    out[bone & frontal & right_of_mid] = idx["frontal_right"]
    par = bone & ~frontal & ~interpar
    out[par & ~right_of_mid] = idx["parietal_left"]
    out[par & right_of_mid] = idx["parietal_right"]
    out[bone & interpar] = idx["interparietal"]
    band = c.band_px
    out[bone & (np.abs(xx - mid_x[:, None]) <= band) & (yy < lam_y[None, :])] = idx["sagittal"]
    out[bone & (np.abs(yy - cor_y[None, :]) <= band)] = idx["coronal"]
    out[bone & (np.abs(yy - lam_y[None, :]) <= band)] = idx["lambdoid"]
    return out


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            Segmenter,
            "learned_unet",
            LearnedUnet,
            LearnedUnetConfig,
            "Small torch U-Net trained on rendered specimens of the shared scans.",
        ),
        ComponentSpec(
            Segmenter,
            "classical",
            Classical,
            ClassicalConfig,
            "No learning: suture ridges by oriented filters, regions from the suture lines.",
        ),
    ]
