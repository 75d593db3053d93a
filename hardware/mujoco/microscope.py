"""The simulated microscopic stereo camera system (MSCS): two converging MuJoCo cameras.

What lives here:

* the *true* camera model of the simulated rig (intrinsics with lens distortion, the
  converging stereo geometry and its small mechanical misalignment), fixed constants of this
  one simulated instrument, documented with sources in docs/sim-microscope.md;
* :func:`add_microscope`: puts the specimen's visual surface (a height field textured with the
  specimen's albedo) and the two cameras and their ring light into a scene ``MjSpec``;
* :func:`render_pair`: renders both cameras and passes each ideal image through the optics and
  sensor model (lens distortion, blur, Bayer mosaic, photon shot noise, read noise, PRNU,
  8-bit quantisation);
* :func:`update_surface`: shows milled grooves and the membrane where the bone is milled through;
* :func:`lab_calibration`: calibrates the rendered cameras the way a lab does (checkerboard at
  many poses, OpenCV ``calibrateCamera`` + ``stereoCalibrate``) and caches the result; this is
  the plugins' only camera model;
* :func:`true_camera_model`: the true parameters, for evaluators only.

Units: the kernel's millimetres everywhere in the API; MuJoCo's metres only inside the spec.
Frames: {Mi} is the left camera's optical frame (x right, y down, z forward). A MuJoCo camera
looks along its -z with y up, so ``R_{mj<-cv} = diag(1, -1, -1)``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import mujoco
import numba
import numpy as np
from scipy.spatial.transform import Rotation

from biomill_core.arrays import FloatArray
from biomill_core.errors import HardwareFault, InputError
from biomill_core.frames import CamRight, Mi, R, Specimen
from biomill_core.geometry import Transform
from biomill_core.paths import cache_dir
from biomill_core.values import CameraIntrinsics, Image, StereoCalibration, StereoPair
from biomill_hardware.specimens.truth import Grid, SpecimenTruth

# Bump when the true model, the renderer's optics/sensor model or the calibration procedure
# changes: cached lab calibrations are keyed by it.
MODEL_VERSION = "mscs-1"

_MJ_FROM_CV = np.diag([1.0, -1.0, -1.0])  # optical frame (x r, y down, z fwd) -> MuJoCo camera

# ---------------------------------------------------------------- the true instrument


@dataclass(frozen=True)
class CameraTruth:
    """One camera's true pinhole + Brown-Conrady model (OpenCV conventions, pixels)."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float]  # k1, k2, p1, p2, k3

    def k(self) -> FloatArray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def intrinsics(self, width: int, height: int) -> CameraIntrinsics:
        return CameraIntrinsics(self.k(), np.array(self.dist), width, height)


@dataclass(frozen=True)
class SensorNoise:
    """Optics and sensor of each camera (see docs/sim-microscope.md for the sources).

    ``full_well_e``: electrons at the white level; ``read_noise_e``: temporal dark noise;
    ``prnu``: photo-response non-uniformity (relative std, a fixed pattern per camera);
    ``blur_sigma_px``: Gaussian approximation of the diffraction/aberration PSF at f/8;
    ``bayer``: colour filter array with edge-aware demosaicing, as in a colour machine-vision
    camera; ``defocus``: thin-lens depth-of-field blur at ``f_number`` around the working
    distance, from the depth buffer. ``enabled=False`` gives the geometric image only
    (distortion, no blur, no noise), used by the tests of the camera geometry.
    """

    full_well_e: float = 10_000.0
    read_noise_e: float = 3.0
    prnu: float = 0.01
    blur_sigma_px: float = 0.6
    bayer: bool = True
    defocus: bool = True
    f_number: float = 8.0
    enabled: bool = True


@dataclass(frozen=True)
class MicroscopeConfig:
    """The MSCS: sensor, lens, stereo geometry and mount.

    Sensor 1280 x 960 px of 3.75 um (a 1/3" 1.2 MP machine-vision sensor) behind 16 mm lenses
    at f/8: at the 120 mm working distance each camera sees 31 x 23 mm, the paper's
    20 x 30 mm workspace face. Baseline 24 mm, toed in onto the look-at point: an 11.4 deg
    stereo angle, near the 12-15 deg quoted for stereo microscopes (docs/sim-microscope.md).

    The mount looks straight down the robot base's -z onto ``look_at_mm`` (in {R}), tilted
    by ``tilt_deg`` about the rig's baseline axis; ``look_at_mm=None`` centres the middle of
    the specimen's simulated patch (its grid), as an operator centres the specimen before a
    procedure: the egg's window site, the mouse vault, the whole promontory (whose
    cochleostomy site is off-centre).
    """

    width: int = 1280
    height: int = 960
    pixel_mm: float = 0.00375
    lens_focal_mm: float = 16.0
    baseline_mm: float = 24.0
    working_distance_mm: float = 120.0
    tilt_deg: float = 0.0
    look_at_mm: tuple[float, float, float] | None = None
    noise: SensorNoise = field(default_factory=SensorNoise)
    hfield_max_vertices: int = 120_000
    texture_max_side: int = 2048
    specular: float = 0.15
    shininess: float = 0.2


# The true intrinsics of this one instrument: nominal f = 16 mm / 3.75 um = 4266.7 px, within
# the +-2 % focal-length tolerance of machine-vision lenses; principal points a few pixels off
# centre (sensor placement); barrel distortion of about -0.2 % at the image corner.
TRUE_LEFT = CameraTruth(4301.8, 4302.9, 646.3, 472.8, (-0.062, 0.21, 0.0004, -0.0003, 0.0))
TRUE_RIGHT = CameraTruth(4279.4, 4280.2, 633.1, 485.6, (-0.071, 0.18, -0.0002, 0.0005, 0.0))
# Mechanical misalignment of the right camera in its mount (rotation vector deg, offset mm).
_RIGHT_MISALIGN_DEG = (0.12, -0.08, 0.21)
_RIGHT_OFFSET_MM = (0.04, -0.06, 0.09)


def _rig_from_cam(cfg: MicroscopeConfig, side: str) -> FloatArray:
    """T_{cam->rig} (4x4, mm) of one camera's optical frame in the rig frame.

    {Rig}: origin midway between the optical centres, z towards the look-at point, x from
    the left to the right camera, y down.
    """
    half = cfg.baseline_mm / 2.0
    toe = math.atan2(half, cfg.working_distance_mm)
    m = np.eye(4)
    if side == "left":
        m[:3, :3] = Rotation.from_rotvec([0.0, toe, 0.0]).as_matrix()
        m[:3, 3] = [-half, 0.0, 0.0]
    else:
        mis = Rotation.from_rotvec(np.radians(_RIGHT_MISALIGN_DEG))
        m[:3, :3] = (Rotation.from_rotvec([0.0, -toe, 0.0]) * mis).as_matrix()
        m[:3, 3] = np.array([half, 0.0, 0.0]) + np.array(_RIGHT_OFFSET_MM)
    return m


def true_right_from_left(cfg: MicroscopeConfig) -> Transform[Mi, CamRight]:
    rl = np.linalg.inv(_rig_from_cam(cfg, "right")) @ _rig_from_cam(cfg, "left")
    return Transform(Mi, CamRight, rl)


def _r_from_rig(cfg: MicroscopeConfig, look_at_mm: FloatArray) -> FloatArray:
    """T_{rig->R}: the rig looks down -z_R (x_rig = x_R, y_rig = -y_R), tilted about x_rig."""
    rot = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    rot = rot @ Rotation.from_rotvec([math.radians(cfg.tilt_deg), 0.0, 0.0]).as_matrix()
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = look_at_mm - rot[:, 2] * cfg.working_distance_mm
    return m


def _ideal_scale(cam: CameraTruth, cfg: MicroscopeConfig) -> float:
    """Focal scale s < 1 of the distortion-free camera MuJoCo renders, chosen so that every
    pixel of the distorted image maps inside the rendered one."""
    w, h = cfg.width, cfg.height
    u = np.concatenate([np.arange(w), np.arange(w), np.zeros(h), np.full(h, w - 1)])
    v = np.concatenate([np.zeros(w), np.full(w, h - 1), np.arange(h), np.arange(h)])
    pts = np.stack([u, v], 1).astype(np.float64).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    und = cv2.undistortPoints(pts, cam.k(), np.array(cam.dist), criteria=crit).reshape(-1, 2)
    need = max(
        np.max(np.abs(und[:, 0])) * cam.fx / min(cam.cx, w - 1 - cam.cx),
        np.max(np.abs(und[:, 1])) * cam.fy / min(cam.cy, h - 1 - cam.cy),
    )
    return float(min(1.0, 0.999 / need))


# ---------------------------------------------------------------- handles


@dataclass
class MicroscopeHandles:
    """What :func:`add_microscope` put into the spec, and the true camera model (evaluators
    only: keep this object out of a Rig's public attributes)."""

    config: MicroscopeConfig
    cam_names: tuple[str, str]
    hfield_name: str
    texture_name: str
    mi_to_r: Transform[Mi, R]
    right_from_left: Transform[Mi, CamRight]
    grid: Grid
    hf_ix: np.ndarray  # grid column of each height-field column
    hf_iy: np.ndarray
    tex_ix: np.ndarray
    tex_iy: np.ndarray
    z_lo_mm: float
    z_span_mm: float
    membrane_rgb: tuple[int, int, int]
    damage_rgb: tuple[int, int, int]
    albedo: np.ndarray  # (ny, nx, 3) uint8 of the truth, kept for texture updates
    inner_z_mm: np.ndarray  # (ny, nx) of the truth: where the membrane shows
    membrane_mm: float
    _top_z_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    _synced_model: Any = None
    _renderer: Any = None
    _renderer_model: Any = None
    _maps: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    _prnu: dict[str, np.ndarray] = field(default_factory=dict)
    _scratch: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def truths(self) -> tuple[CameraTruth, CameraTruth]:
        return TRUE_LEFT, TRUE_RIGHT

    def renderer(self, model: mujoco.MjModel) -> mujoco.Renderer:
        """A renderer for ``model`` at the sensor's resolution, created once and reused."""
        if self._renderer is None or self._renderer_model is not model:
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = mujoco.Renderer(model, self.config.height, self.config.width)
            self._renderer_model = model
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
            self._renderer_model = None


@dataclass(frozen=True)
class TrueCameraModel:
    """The simulator's true camera model (evaluators only). ``mi_to_r`` is None for a bare
    configuration that is not mounted in a scene."""

    left: CameraIntrinsics
    right: CameraIntrinsics
    right_from_left: Transform[Mi, CamRight]
    mi_to_r: Transform[Mi, R] | None


def true_camera_model(source: MicroscopeHandles | MicroscopeConfig) -> TrueCameraModel:
    """The true intrinsics, T_{Mi->CamR} and (when mounted) T_{Mi->R}. For evaluators only."""
    cfg = source.config if isinstance(source, MicroscopeHandles) else source
    mi_to_r = source.mi_to_r if isinstance(source, MicroscopeHandles) else None
    return TrueCameraModel(
        TRUE_LEFT.intrinsics(cfg.width, cfg.height),
        TRUE_RIGHT.intrinsics(cfg.width, cfg.height),
        true_right_from_left(cfg),
        mi_to_r,
    )


# ---------------------------------------------------------------- building the scene

# Colours of what lies under the bone (sRGB, from typical surgical photographs):
# egg inner shell membrane: off-white; mouse dura over cortex: pink with vessels, here a
# uniform pink; cochlear endosteum: pale pink. ``damage``: the tissue under a torn membrane.
_MEMBRANE_RGB: dict[str, tuple[tuple[int, int, int], tuple[int, int, int]]] = {
    "egg": ((226, 222, 205), (214, 190, 120)),
    "mouse": ((196, 120, 118), (150, 30, 35)),
    "cochlea": ((214, 170, 160), (160, 60, 60)),
}


def _add_camera(
    spec: mujoco.MjSpec, name: str, cam: CameraTruth, r_from_cam: FloatArray, cfg: MicroscopeConfig
) -> None:
    s = _ideal_scale(cam, cfg)
    c = spec.worldbody.add_camera()
    c.name = name
    c.pos = r_from_cam[:3, 3] / 1000.0
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, (r_from_cam[:3, :3] @ _MJ_FROM_CV).ravel())
    c.quat = quat
    c.resolution = [cfg.width, cfg.height]
    c.sensor_size = [cfg.width * cfg.pixel_mm, cfg.height * cfg.pixel_mm]
    c.focal_pixel = [cam.fx * s, cam.fy * s]
    # MuJoCo's principal point is an offset from the image centre, in the sense that puts the
    # OpenCV principal point at ((W-1)/2 - px, (H-1)/2 - py) (checked by the tests).
    c.principal_pixel = [(cfg.width - 1) / 2.0 - cam.cx, (cfg.height - 1) / 2.0 - cam.cy]


def _add_rig(spec: mujoco.MjSpec, cfg: MicroscopeConfig, r_from_rig: FloatArray) -> None:
    """The two cameras and the ring light at the rig, and a framebuffer big enough."""
    spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, cfg.width)
    spec.visual.global_.offheight = max(spec.visual.global_.offheight, cfg.height)
    # One illumination for both views: the microscope's ring light, not MuJoCo's headlight
    # (which would follow each rendering camera and light the two views differently).
    spec.visual.headlight.active = 0
    spec.visual.map.znear = 0.01  # x extent; the cameras are >= 0.1 m from the scene
    for name, cam, side in (("mscs_left", TRUE_LEFT, "left"), ("mscs_right", TRUE_RIGHT, "right")):
        _add_camera(spec, name, cam, r_from_rig @ _rig_from_cam(cfg, side), cfg)
    light = spec.worldbody.add_light()
    light.name = "mscs_ring_light"
    light.pos = r_from_rig[:3, 3] / 1000.0
    light.dir = r_from_rig[:3, 2]
    light.diffuse = [0.75, 0.75, 0.75]
    light.ambient = [0.25, 0.25, 0.25]
    light.specular = [0.3, 0.3, 0.3]
    light.castshadow = False  # a ring light around the objectives: near-shadowless
    light.cutoff = 60.0


def _stride(n_cells: int, limit: int) -> int:
    return max(1, math.ceil(math.sqrt(n_cells / limit)))


def _samples(n: int, k: int) -> np.ndarray:
    return np.arange(0, n, k, dtype=np.int64)


def add_microscope(
    spec: mujoco.MjSpec, truth: SpecimenTruth, config: MicroscopeConfig | None = None
) -> MicroscopeHandles:
    """Add the specimen's visual surface, the two MSCS cameras and their light to ``spec``.

    The surface is a visual-only height field (no collisions: the material model does the
    contact) over ``truth.grid``, placed at ``truth.pose``, textured with ``truth.albedo``.
    The spec is not compiled here.
    """
    cfg = config or MicroscopeConfig()
    g = truth.grid
    # Height field: every k-th grid sample (exact grid points), at most hfield_max_vertices.
    k = _stride(g.nx * g.ny, cfg.hfield_max_vertices)
    hf_ix, hf_iy = _samples(g.nx, k), _samples(g.ny, k)
    kt = max(1, math.ceil(max(int(hf_ix[-1]) + 1, int(hf_iy[-1]) + 1) / cfg.texture_max_side))
    tex_ix = np.arange(0, int(hf_ix[-1]) + 1, kt, dtype=np.int64)
    tex_iy = np.arange(0, int(hf_iy[-1]) + 1, kt, dtype=np.int64)
    z_hi = float(truth.outer_z_mm.max())
    z_lo = float(truth.inner_z_mm.min()) - truth.membrane_mm - 0.5
    span = z_hi - z_lo
    xs, ys = g.axes()
    x_a, x_b = xs[hf_ix[0]], xs[hf_ix[-1]]
    y_a, y_b = ys[hf_iy[0]], ys[hf_iy[-1]]

    hf = spec.add_hfield()
    hf.name = "specimen_surface"
    hf.nrow, hf.ncol = len(hf_iy), len(hf_ix)
    hf.size = [(x_b - x_a) / 2000.0, (y_b - y_a) / 2000.0, span / 1000.0, 0.001]
    heights = (truth.outer_z_mm[np.ix_(hf_iy, hf_ix)] - z_lo) / span
    hf.userdata = heights.astype(np.float32).ravel().tolist()

    membrane, damage = _MEMBRANE_RGB[truth.kind]
    tex = spec.add_texture()
    tex.name = "specimen_albedo"
    tex.type = mujoco.mjtTexture.mjTEXTURE_2D
    tex.width, tex.height, tex.nchannel = len(tex_ix), len(tex_iy), 3
    # Texture row 0 is the height field's +y edge; the grid's row 0 is its -y edge.
    tex.data = np.ascontiguousarray(truth.albedo[np.ix_(tex_iy, tex_ix)][::-1]).tobytes()
    mat = spec.add_material()
    mat.name = "specimen_material"
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    mat.specular = cfg.specular
    mat.shininess = cfg.shininess

    pose_mm = truth.pose.matrix.copy()
    local = np.eye(4)
    local[:3, 3] = [(x_a + x_b) / 2.0, (y_a + y_b) / 2.0, z_lo]
    geom_in_r = pose_mm @ local
    geom = spec.worldbody.add_geom()
    geom.name = "specimen_surface"
    geom.type = mujoco.mjtGeom.mjGEOM_HFIELD
    geom.hfieldname = hf.name
    geom.material = mat.name
    geom.contype = 0
    geom.conaffinity = 0
    geom.pos = geom_in_r[:3, 3] / 1000.0
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, geom_in_r[:3, :3].ravel())
    geom.quat = quat

    if cfg.look_at_mm is None:
        iy, ix = g.ny // 2, g.nx // 2
        site = np.array([xs[ix], ys[iy], truth.outer_z_mm[iy, ix], 1.0])
        look_at = (pose_mm @ site)[:3]
    else:
        look_at = np.array(cfg.look_at_mm, dtype=np.float64)
    r_from_rig = _r_from_rig(cfg, look_at)
    _add_rig(spec, cfg, r_from_rig)
    mi_to_r = Transform(Mi, R, r_from_rig @ _rig_from_cam(cfg, "left"))
    return MicroscopeHandles(
        config=cfg,
        cam_names=("mscs_left", "mscs_right"),
        hfield_name=hf.name,
        texture_name=tex.name,
        mi_to_r=mi_to_r,
        right_from_left=true_right_from_left(cfg),
        grid=g,
        hf_ix=hf_ix,
        hf_iy=hf_iy,
        tex_ix=tex_ix,
        tex_iy=tex_iy,
        z_lo_mm=z_lo,
        z_span_mm=span,
        membrane_rgb=membrane,
        damage_rgb=damage,
        albedo=np.array(truth.albedo),
        inner_z_mm=truth.inner_z_mm,
        membrane_mm=truth.membrane_mm,
        _top_z_mm=np.array(truth.outer_z_mm),
    )


# ---------------------------------------------------------------- optics and sensor


def _distortion_maps(
    handles_maps: dict[str, tuple[np.ndarray, np.ndarray]],
    name: str,
    cam: CameraTruth,
    cfg: MicroscopeConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of the distorted image, where it lies in MuJoCo's ideal render."""
    if name not in handles_maps:
        s = _ideal_scale(cam, cfg)
        u, v = np.meshgrid(np.arange(cfg.width), np.arange(cfg.height))
        pts = np.stack([u, v], -1).reshape(-1, 1, 2).astype(np.float64)
        k_ideal = np.array([[cam.fx * s, 0.0, cam.cx], [0.0, cam.fy * s, cam.cy], [0, 0, 1.0]])
        ideal = cv2.undistortPoints(
            pts,
            cam.k(),
            np.array(cam.dist),
            R=None,
            P=k_ideal,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10),
        ).reshape(cfg.height, cfg.width, 2)
        handles_maps[name] = (
            np.ascontiguousarray(ideal[..., 0], dtype=np.float32),
            np.ascontiguousarray(ideal[..., 1], dtype=np.float32),
        )
    return handles_maps[name]


def _prnu_pattern(store: dict[str, np.ndarray], name: str, cfg: MicroscopeConfig) -> np.ndarray:
    """The camera's fixed pattern of pixel gains (seeded by the camera, not the run)."""
    if name not in store:
        seed = int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "little")
        gen = np.random.default_rng(seed)
        store[name] = (1.0 + cfg.noise.prnu * gen.standard_normal((cfg.height, cfg.width))).astype(
            np.float32
        )
    return store[name]


def _bayer_mosaic(rgb: np.ndarray) -> np.ndarray:
    """RGGB colour-filter array: one channel per photosite."""
    mos = np.empty(rgb.shape[:2], dtype=rgb.dtype)
    mos[0::2, 0::2] = rgb[0::2, 0::2, 0]
    mos[0::2, 1::2] = rgb[0::2, 1::2, 1]
    mos[1::2, 0::2] = rgb[1::2, 0::2, 1]
    mos[1::2, 1::2] = rgb[1::2, 1::2, 2]
    return mos


_BLUR_LEVELS = (0.0, 0.5, 0.8, 1.2, 1.8, 2.6, 3.6)


def _defocus_sigma_px(depth_mm: np.ndarray, cfg: MicroscopeConfig) -> np.ndarray:
    """Thin-lens blur: the circle of confusion's diameter on the sensor is
    b = (f / N) f |Z - Z_f| / (Z (Z_f - f)); a uniform disc of diameter b has a per-axis
    standard deviation of b / 4."""
    f, zf = cfg.lens_focal_mm, cfg.working_distance_mm
    z = np.clip(depth_mm, 1.0, 10.0 * zf)
    b_mm = (f / cfg.noise.f_number) * f * np.abs(z - zf) / (z * (zf - f))
    return np.asarray(b_mm / cfg.pixel_mm / 4.0, dtype=np.float32)


@numba.njit(cache=True, nogil=True)
def _mix_levels(
    blurred: np.ndarray, sig: np.ndarray, levels: np.ndarray, lo: int, out: np.ndarray
) -> None:
    """``out`` (zeros, (H, W, C) float32) += the hat weight of each level ``lo + k`` at each
    pixel's ``sig`` times ``blurred[k]``: the weights of the NumPy form (float32,
    ``clip(min(up, down), 0, 1)``), levels in ascending order, a zero weight skipped (it adds
    an exact zero: blurs of a non-negative image are non-negative)."""
    one = np.float32(1.0)
    zero = np.float32(0.0)
    n = levels.shape[0]
    for y in range(sig.shape[0]):
        for x in range(sig.shape[1]):
            s = sig[y, x]
            # only the two levels around s can weigh more than zero (the others' up or down
            # is <= 0): j with levels[j] <= s < levels[j + 1]
            j = 0
            while j + 1 < n and levels[j + 1] <= s:
                j += 1
            for i in range(max(j, lo), min(j + 1, lo + blurred.shape[0] - 1) + 1):
                k = i - lo
                up = (s - levels[i - 1]) / (levels[i] - levels[i - 1]) if i > 0 else one
                down = (levels[i + 1] - s) / (levels[i + 1] - levels[i]) if i + 1 < n else one
                w = min(max(min(up, down), zero), one)
                if w > zero:
                    for c in range(out.shape[2]):
                        out[y, x, c] += blurred[k, y, x, c] * w


def _optical_blur(
    img: np.ndarray,
    depth_mm: np.ndarray | None,
    cfg: MicroscopeConfig,
    scratch: dict[str, np.ndarray] | None = None,
) -> np.ndarray:
    """Diffraction (a fixed Gaussian) combined with the depth-dependent defocus: each pixel
    of ``img`` (H, W, C) float32 interpolates linearly between the two nearest of a stack of
    Gaussian blurs. ``scratch`` keeps the stack's buffer between frames (allocating it
    afresh, ~90 MB, cost ~20 ms a frame in page faults)."""
    nz = cfg.noise
    if depth_mm is None or not nz.defocus:
        if nz.blur_sigma_px <= 0:
            return img
        return np.asarray(cv2.GaussianBlur(img, (0, 0), nz.blur_sigma_px))
    sig = np.sqrt(_defocus_sigma_px(depth_mm, cfg) ** 2 + nz.blur_sigma_px**2)
    levels = np.unique(np.array([max(s, nz.blur_sigma_px) for s in _BLUR_LEVELS], np.float32))
    sig = np.clip(sig, levels[0], levels[-1])
    lo = max(int(np.searchsorted(levels, float(sig.min()), side="right")) - 1, 0)
    hi = min(int(np.searchsorted(levels, float(sig.max()), side="left")), len(levels) - 1)
    if hi == lo:
        return np.asarray(cv2.GaussianBlur(img, (0, 0), float(levels[lo])))
    # Every level's blur, then each pixel's mix in one compiled pass (_mix_levels): the same
    # float32 operations in the same order as the NumPy form, which spent ~0.1 s a frame on
    # its full-frame weight arrays (docs/performance.md, "The calibration's frames").
    shape = (len(levels), *img.shape)
    stack = scratch.get("blur_stack") if scratch is not None else None
    if stack is None or stack.shape != shape:
        stack = np.empty(shape, np.float32)
        if scratch is not None:
            scratch["blur_stack"] = stack
    blurred = stack[: hi - lo + 1]
    for k in range(hi - lo + 1):
        cv2.GaussianBlur(img, (0, 0), float(levels[lo + k]), dst=blurred[k])
    out = np.zeros_like(img)
    _mix_levels(blurred, np.ascontiguousarray(sig), levels, lo, out)
    return out


@numba.njit(cache=True, nogil=True)
def _expose(
    sites: np.ndarray,
    gain: np.ndarray,
    z: np.ndarray,
    to_e: np.float32,
    read2: np.float32,
    to_dn: np.float32,
    out: np.ndarray,
) -> None:
    """``out`` (uint8, as ``sites`` (H, W, C) float32): electrons = max(sites to_e gain, 0)
    with shot and read noise sqrt(electrons + read2) z added, times to_dn, rounded half to
    even, clipped to [0, 255]; the float32 operations of the NumPy form in its order (one
    pass instead of eight full-frame arrays)."""
    zero = np.float32(0.0)
    top = np.float32(255.0)
    for y in range(sites.shape[0]):
        for x in range(sites.shape[1]):
            g = gain[y, x]
            for c in range(sites.shape[2]):
                e = max(sites[y, x, c] * to_e * g, zero)
                v = np.rint((e + np.sqrt(e + read2) * z[y, x, c]) * to_dn)
                out[y, x, c] = np.uint8(min(max(v, zero), top))


def sensor_image(
    ideal: np.ndarray,
    name: str,
    cam: CameraTruth,
    handles: MicroscopeHandles | _Optics,
    rng: np.random.Generator,
    depth_mm: np.ndarray | None = None,
) -> np.ndarray:
    """The camera's 8-bit RGB image of MuJoCo's ideal render ``ideal`` (H, W, 3) uint8 with
    its z-depth ``depth_mm`` (H, W) for the defocus blur (None: in-focus everywhere)."""
    cfg = handles.config
    mx, my = _distortion_maps(handles._maps, name, cam, cfg)
    nz = cfg.noise
    if not nz.enabled:
        img = cv2.remap(ideal, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return np.asarray(img, dtype=np.uint8)
    f = _optical_blur(ideal.astype(np.float32), depth_mm, cfg, handles._scratch)
    f = cv2.remap(f, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    sites = _bayer_mosaic(f) if nz.bayer else f
    gain = _prnu_pattern(handles._prnu, name, cfg)
    z = rng.standard_normal(sites.shape, dtype=np.float32)
    dn = np.empty(sites.shape, np.uint8)
    # the kernel takes (H, W, C): Bayer photosites as one channel
    s3, z3, dn3 = (
        (sites[..., None], z[..., None], dn[..., None]) if sites.ndim == 2 else (sites, z, dn)
    )
    to_e, read2 = np.float32(nz.full_well_e / 255.0), np.float32(nz.read_noise_e**2)
    _expose(
        np.ascontiguousarray(s3), gain, z3, to_e, read2, np.float32(255.0 / nz.full_well_e), dn3
    )
    if nz.bayer:
        return np.asarray(cv2.cvtColor(dn, cv2.COLOR_BayerRGGB2RGB_EA), dtype=np.uint8)
    out: np.ndarray = dn
    return out


def _render(
    r: mujoco.Renderer, data: mujoco.MjData, camera: str, with_depth: bool
) -> tuple[np.ndarray, np.ndarray | None]:
    """MuJoCo's ideal RGB render of ``camera`` and, if asked, its z-depth in mm."""
    r.update_scene(data, camera)
    rgb = r.render()
    if not with_depth:
        return rgb, None
    if r.scene.camera[0].orthographic:  # no microscope camera is; MuJoCo's own conversion
        r.enable_depth_rendering()
        try:
            return rgb, np.asarray(r.render(), dtype=np.float32) * 1000.0
        finally:
            r.disable_depth_rendering()
    return rgb, _perspective_depth_mm(r)


def _perspective_depth_mm(r: mujoco.Renderer) -> np.ndarray:
    """``Renderer.render``'s depth mode (mujoco 4.0) times 1000, its full-frame float64
    arrays (~17 ms a frame) replaced by one compiled pass (_linear_depth_mm) of the same
    operations; a test checks the two bit for bit."""
    scn = r.scene
    flags = scn.flags.copy()
    raw = np.empty((r.height, r.width), np.float32)
    try:
        scn.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        scn.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        if r._gl_context is not None:
            r._gl_context.make_current()
        mujoco.mjr_render(r._rect, scn, r._mjr_context)
        mujoco.mjr_readPixels(None, raw, r._rect, r._mjr_context)
    finally:
        np.copyto(scn.flags, flags)
    m = r.model
    zfar = np.float32(m.vis.map.zfar * m.stat.extent)
    znear = np.float32(m.vis.map.znear * m.stat.extent)
    c = np.float32(-0.5) * (-(zfar + znear) / (zfar - znear)) - np.float32(0.5)
    d = np.float32(-0.5) * (-(np.float32(2) * zfar * znear) / (zfar - znear))
    out = np.empty_like(raw)
    _linear_depth_mm(raw, float(c), float(d), r._gl_context is not None, out)
    return out


@numba.njit(cache=True, nogil=True)
def _linear_depth_mm(raw: np.ndarray, c: float, d: float, flip: bool, out: np.ndarray) -> None:
    """``out`` = float32(d / (float64(raw) + c)) * float32(1000): the depth buffer to metres
    in float64, then millimetres in float32, rows flipped where GL's origin is the bottom."""
    k = np.float32(1000.0)
    h = raw.shape[0]
    for y in range(h):
        yy = h - 1 - y if flip else y
        for x in range(raw.shape[1]):
            out[yy, x] = np.float32(d / (np.float64(raw[y, x]) + c)) * k


def render_pair(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    handles: MicroscopeHandles,
    rng: np.random.Generator,
    renderer: mujoco.Renderer | None = None,
) -> StereoPair:
    """One synchronised stereo pair of the scene's current state, with sensor noise.

    ``renderer`` (of ``model``, at the sensor's resolution) defaults to one the handles keep.
    """
    r = renderer if renderer is not None else handles.renderer(model)
    _ensure_synced(model, handles, r)
    images = []
    defocus = handles.config.noise.enabled and handles.config.noise.defocus
    for name, cam in zip(handles.cam_names, handles.truths, strict=True):
        ideal, depth = _render(r, data, name, defocus)
        images.append(Image(sensor_image(ideal, name, cam, handles, rng, depth)))
    return StereoPair(images[0], images[1], float(data.time))


def ideal_depth_mm(
    model: mujoco.MjModel, data: mujoco.MjData, handles: MicroscopeHandles, side: str = "left"
) -> FloatArray:
    """The z-depth (mm) of MuJoCo's distortion-free render; for evaluators and tests."""
    r = handles.renderer(model)
    _ensure_synced(model, handles, r)
    r.enable_depth_rendering()
    try:
        r.update_scene(data, handles.cam_names[0 if side == "left" else 1])
        depth = np.asarray(r.render(), dtype=np.float64) * 1000.0
    finally:
        r.disable_depth_rendering()
    return depth


# ---------------------------------------------------------------- milling shows in the images


def update_surface(
    model: mujoco.MjModel,
    handles: MicroscopeHandles,
    top_z_mm: np.ndarray,
    truth: SpecimenTruth,
    renderer: mujoco.Renderer | None = None,
) -> None:
    """Show the current top surface ``top_z_mm`` (ny, nx) in {Specimen}: grooves in the height
    field, and the membrane's colour where the bone is milled through (top <= inner boundary;
    a darker tissue colour where the membrane itself is cut). Cost: one height-field and one
    texture upload (see docs/sim-microscope.md for timings)."""
    top = np.asarray(top_z_mm, dtype=np.float64)
    if top.shape != truth.grid.shape or truth.grid != handles.grid:
        raise InputError(f"update_surface: top_z_mm must be {handles.grid.shape}, got {top.shape}")
    handles._top_z_mm = top.copy()
    _write_surface(model, handles, renderer)


def _write_surface(
    model: mujoco.MjModel, handles: MicroscopeHandles, renderer: mujoco.Renderer | None = None
) -> None:
    """Write the handles' current surface into the model's height field and texture and,
    where a renderer holds them on the GPU, upload them again."""
    hid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_HFIELD, handles.hfield_name)
    tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, handles.texture_name)
    if hid < 0 or tid < 0:
        raise InputError("the model has no microscope surface (was add_microscope called?)")
    top = handles._top_z_mm
    # MuJoCo normalises a height field's data to [0, 1] when it compiles; the surface is
    # therefore always written here, against the fixed vertical range of add_microscope.
    h = (top[np.ix_(handles.hf_iy, handles.hf_ix)] - handles.z_lo_mm) / handles.z_span_mm
    adr, n = int(model.hfield_adr[hid]), h.size
    model.hfield_data[adr : adr + n] = np.clip(h, 0.0, 1.0).ravel()

    sub = np.ix_(handles.tex_iy, handles.tex_ix)
    t = top[sub]
    inner = handles.inner_z_mm[sub]
    rgb = handles.albedo[sub].copy()
    rgb[t <= inner + 1e-9] = handles.membrane_rgb
    rgb[t < inner - handles.membrane_mm] = handles.damage_rgb
    tadr = int(model.tex_adr[tid])
    model.tex_data[tadr : tadr + rgb.size] = rgb[::-1].ravel()
    handles._synced_model = model

    r = renderer
    if r is None and handles._renderer_model is model:
        r = handles._renderer
    if r is not None:
        if r._gl_context is not None:
            r._gl_context.make_current()
        mujoco.mjr_uploadHField(model, r._mjr_context, hid)
        mujoco.mjr_uploadTexture(model, r._mjr_context, tid)


def _ensure_synced(
    model: mujoco.MjModel, handles: MicroscopeHandles, renderer: mujoco.Renderer | None
) -> None:
    if handles._synced_model is not model:
        _write_surface(model, handles, renderer)


# ---------------------------------------------------------------- lab calibration


@dataclass(frozen=True)
class Checkerboard:
    """A chrome-on-glass checkerboard target: ``cols`` x ``rows`` inner corners."""

    cols: int = 9
    rows: int = 6
    square_mm: float = 2.0

    def object_points(self) -> np.ndarray:
        grid = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2)
        pts = np.zeros((self.cols * self.rows, 3), np.float32)
        pts[:, :2] = grid * self.square_mm
        return pts


@dataclass
class _Optics:
    """The per-camera caches of :func:`sensor_image` for a scene without a specimen."""

    config: MicroscopeConfig
    _maps: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    _prnu: dict[str, np.ndarray] = field(default_factory=dict)
    _scratch: dict[str, np.ndarray] = field(default_factory=dict)


def _calibration_scene(cfg: MicroscopeConfig, board: Checkerboard) -> mujoco.MjSpec:
    """The rig over an empty stage and a checkerboard on a mocap body (board frame: the first
    inner corner at the origin, x along cols, y along rows, z out of the printed face)."""
    spec = mujoco.MjSpec()
    _add_rig(spec, cfg, _r_from_rig(cfg, np.zeros(3)))
    body = spec.worldbody.add_body()
    body.name = "board"
    body.mocap = True
    sq = board.square_mm / 1000.0
    nx, ny = board.cols + 1, board.rows + 1
    margin = 1.5 * sq
    plate = body.add_geom()
    plate.type = mujoco.mjtGeom.mjGEOM_BOX
    plate.size = [nx * sq / 2 + margin, ny * sq / 2 + margin, 0.0005]
    plate.pos = [(board.cols - 1) * sq / 2, (board.rows - 1) * sq / 2, -0.0005]
    plate.rgba = [0.85, 0.85, 0.82, 1.0]
    plate.contype = plate.conaffinity = 0
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2:
                continue
            sqg = body.add_geom()
            sqg.type = mujoco.mjtGeom.mjGEOM_BOX
            sqg.size = [sq / 2, sq / 2, 2.5e-6]
            sqg.pos = [(i - 0.5) * sq, (j - 0.5) * sq, 2.5e-6]
            sqg.rgba = [0.06, 0.06, 0.07, 1.0]
            sqg.contype = sqg.conaffinity = 0
    # The stage under the board.
    stage = spec.worldbody.add_geom()
    stage.type = mujoco.mjtGeom.mjGEOM_PLANE
    stage.size = [0.1, 0.1, 0.01]
    stage.pos = [0.0, 0.0, -0.03]
    stage.rgba = [0.3, 0.3, 0.3, 1.0]
    return spec


def _board_poses(
    cfg: MicroscopeConfig, board: Checkerboard, n: int, rng: np.random.Generator
) -> list[FloatArray]:
    """``n`` random board poses T_{board->Mi} (mm) whose corners all lie inside both images
    with a margin, spread over the workspace depth (+-8 mm) and tilted up to 35 deg."""
    obj = board.object_points().astype(np.float64)
    centre = obj.mean(0)
    right_from_left = true_right_from_left(cfg).matrix
    rig_from_left = _rig_from_cam(cfg, "left")
    poses: list[FloatArray] = []
    margin = 40.0
    while len(poses) < n:
        tilt = math.radians(rng.uniform(0.0, 35.0))
        axis_angle = rng.uniform(0, 2 * math.pi)
        spin = rng.uniform(-math.pi, math.pi) * 0.25
        rot = (
            Rotation.from_rotvec([0, 0, spin])
            * Rotation.from_rotvec(tilt * np.array([math.cos(axis_angle), math.sin(axis_angle), 0]))
        ).as_matrix()
        # board z points towards the cameras: flip about x so the printed face looks up at {Rig}
        rot = rot @ np.diag([1.0, -1.0, -1.0])
        pos_rig = np.array(
            [
                rng.uniform(-5.0, 5.0),
                rng.uniform(-3.5, 3.5),
                cfg.working_distance_mm + rng.uniform(-8.0, 8.0),
            ]
        )
        board_in_rig = np.eye(4)
        board_in_rig[:3, :3] = rot
        board_in_rig[:3, 3] = pos_rig - rot @ centre
        board_in_left = np.linalg.inv(rig_from_left) @ board_in_rig
        ok = True
        for t, cam in ((np.eye(4), TRUE_LEFT), (right_from_left, TRUE_RIGHT)):
            m = t @ board_in_left
            uv, _ = cv2.projectPoints(obj, m[:3, :3], m[:3, 3], cam.k(), np.array(cam.dist))
            uv = uv.reshape(-1, 2)
            if (
                uv[:, 0].min() < margin
                or uv[:, 1].min() < margin
                or uv[:, 0].max() > cfg.width - margin
                or uv[:, 1].max() > cfg.height - margin
            ):
                ok = False
        if ok:
            poses.append(board_in_left)
    return poses


def _cache_key(seed: int, cfg: MicroscopeConfig, board: Checkerboard, n_poses: int) -> str:
    blob = json.dumps(
        {
            "v": MODEL_VERSION,
            "cfg": asdict(cfg) | {"look_at_mm": None, "tilt_deg": 0.0},
            "board": asdict(board),
            "n": n_poses,
            "left": asdict(TRUE_LEFT),
            "right": asdict(TRUE_RIGHT),
            "mis": [_RIGHT_MISALIGN_DEG, _RIGHT_OFFSET_MM],
        },
        sort_keys=True,
    )
    digest = hashlib.sha256(blob.encode()).hexdigest()[:12]
    return f"lab_{MODEL_VERSION}_{digest}_seed{seed}.json"


def _to_json(cal: StereoCalibration, extra: dict[str, Any]) -> dict[str, Any]:
    def intr(c: CameraIntrinsics) -> dict[str, Any]:
        return {"k": c.k.tolist(), "dist": c.dist.tolist(), "width": c.width, "height": c.height}

    return {
        "model_version": MODEL_VERSION,
        "left": intr(cal.left),
        "right": intr(cal.right),
        "right_from_left": cal.right_from_left.matrix.tolist(),
        "reprojection_px": cal.reprojection_px,
        **extra,
    }


def load_calibration(path: Path) -> StereoCalibration:
    """Read a calibration file written by :func:`lab_calibration`."""
    d = json.loads(path.read_text())

    def intr(c: dict[str, Any]) -> CameraIntrinsics:
        return CameraIntrinsics(np.array(c["k"]), np.array(c["dist"]), c["width"], c["height"])

    return StereoCalibration(
        intr(d["left"]),
        intr(d["right"]),
        Transform(Mi, CamRight, np.array(d["right_from_left"])),
        float(d["reprojection_px"]),
    )


def calibration_path(seed: int, config: MicroscopeConfig | None = None) -> Path:
    cfg = config or MicroscopeConfig()
    return cache_dir("calibration") / _cache_key(seed, cfg, Checkerboard(), 15)


def _f64(a: Any) -> FloatArray:
    return np.asarray(a, dtype=np.float64)


def lab_calibration(
    seed: int,
    config: MicroscopeConfig | None = None,
    *,
    n_poses: int = 15,
    board: Checkerboard | None = None,
    use_cache: bool = True,
) -> StereoCalibration:
    """Calibrate the simulated MSCS as a lab does; cached in ``cache_dir("calibration")``.

    Renders a 9 x 6 checkerboard of 2 mm squares at ``n_poses`` random poses in the
    workspace through the full optics and sensor model, finds its corners
    (``findChessboardCornersSB``), calibrates each camera (``calibrateCamera``, k3 fixed) and
    then the pair (``stereoCalibrate`` with the intrinsics fixed). ``reprojection_px`` is the
    stereo RMS reprojection error. The file also records per-camera RMS errors and the poses
    used.
    """
    cfg = config or MicroscopeConfig()
    brd = board or Checkerboard()
    path = cache_dir("calibration") / _cache_key(seed, cfg, brd, n_poses)
    if use_cache and path.is_file():
        return load_calibration(path)
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    spec = _calibration_scene(cfg, brd)
    model = spec.compile()
    data = mujoco.MjData(model)
    optics = _Optics(cfg)
    rig_to_r = _r_from_rig(cfg, np.zeros(3))
    left_to_r = rig_to_r @ _rig_from_cam(cfg, "left")
    obj = brd.object_points()
    pattern = (brd.cols, brd.rows)
    found_obj: list[np.ndarray] = []
    found_l: list[np.ndarray] = []
    found_r: list[np.ndarray] = []
    renderer = mujoco.Renderer(model, cfg.height, cfg.width)
    try:
        for board_in_left in _board_poses(cfg, brd, n_poses, rng):
            board_in_r = left_to_r @ board_in_left
            data.mocap_pos[0] = board_in_r[:3, 3] / 1000.0
            q = np.empty(4)
            mujoco.mju_mat2Quat(q, board_in_r[:3, :3].ravel())
            data.mocap_quat[0] = q
            mujoco.mj_forward(model, data)
            corners = []
            for name, cam in (("mscs_left", TRUE_LEFT), ("mscs_right", TRUE_RIGHT)):
                ideal, depth = _render(renderer, data, name, cfg.noise.defocus)
                img = sensor_image(ideal, name, cam, optics, rng, depth)
                grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
                ok, c = cv2.findChessboardCornersSB(
                    grey, pattern, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
                )
                corners.append(c if ok else None)
            if corners[0] is not None and corners[1] is not None:
                found_obj.append(obj)
                found_l.append(corners[0].astype(np.float32))
                found_r.append(corners[1].astype(np.float32))
    finally:
        renderer.close()
    if len(found_obj) < 8:
        raise HardwareFault(f"lab calibration: board found in only {len(found_obj)} pose pairs")
    size = (cfg.width, cfg.height)
    flags = cv2.CALIB_FIX_K3
    rms_l, k_l, d_l, _, _ = cv2.calibrateCamera(found_obj, found_l, size, None, None, flags=flags)
    rms_r, k_r, d_r, _, _ = cv2.calibrateCamera(found_obj, found_r, size, None, None, flags=flags)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-9)
    rms, k_l, d_l, k_r, d_r, rot, trans, _, _ = cv2.stereoCalibrate(
        found_obj,
        found_l,
        found_r,
        k_l,
        d_l,
        k_r,
        d_r,
        size,
        flags=cv2.CALIB_FIX_INTRINSIC,
        criteria=crit,
    )
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = np.asarray(trans).ravel()
    cal = StereoCalibration(
        CameraIntrinsics(_f64(k_l), _f64(d_l).ravel()[:5], cfg.width, cfg.height),
        CameraIntrinsics(_f64(k_r), _f64(d_r).ravel()[:5], cfg.width, cfg.height),
        Transform(Mi, CamRight, m),
        float(rms),
    )
    extra = {
        "seed": seed,
        "poses_used": len(found_obj),
        "poses_rendered": n_poses,
        "rms_left_px": float(rms_l),
        "rms_right_px": float(rms_r),
        "board": asdict(brd),
        "seconds": time.perf_counter() - t0,
    }
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(_to_json(cal, extra), indent=1))
    os.replace(tmp, path)  # atomic: a killed calibration never leaves half a file
    return cal


# ---------------------------------------------------------------- test specimen and benchmark


def synthetic_truth(
    *,
    seed: int = 0,
    size_mm: tuple[float, float] = (12.0, 12.0),
    cell_mm: float = 0.02,
    radius_mm: float = 9.0,
    thickness_mm: float = 0.3,
    pose: Transform[Specimen, R] | None = None,
) -> SpecimenTruth:
    """A spherical cap of bone with a band-limited speckle albedo: a stand-in specimen for the
    microscope's own tests and benchmark (the real specimens come from the world model)."""
    from biomill_core.frames import Specimen as Spec
    from biomill_core.geometry import Points
    from biomill_core.values import LabelScheme, Landmarks

    rng = np.random.default_rng(seed)
    nx, ny = round(size_mm[0] / cell_mm) + 1, round(size_mm[1] / cell_mm) + 1
    grid = Grid(-size_mm[0] / 2, -size_mm[1] / 2, cell_mm, nx, ny)
    x, y = grid.axes()
    xx, yy = np.meshgrid(x, y)
    outer = np.sqrt(np.maximum(radius_mm**2 - xx**2 - yy**2, 0.0)) - radius_mm
    inner = outer - thickness_mm
    # Speckle: white noise low-passed to ~0.1 mm grains (3 px in the images), bone colours.
    noise = rng.standard_normal((ny, nx)).astype(np.float32)
    speck = cv2.GaussianBlur(noise, (0, 0), 0.1 / cell_mm / 2)
    speck = (speck - speck.mean()) / (speck.std() + 1e-9)
    base = np.array([222.0, 208.0, 180.0])
    albedo = np.clip(base[None, None, :] * (1.0 + 0.18 * speck[..., None]), 0, 255).astype(np.uint8)
    if pose is None:
        pose = Transform.from_rt(
            Spec, R, Rotation.from_euler("xyz", [6.0, -4.0, 20.0], degrees=True), [450.0, 20, 80]
        )
    return SpecimenTruth(
        kind="egg",
        name="synthetic-cap",
        seed=seed,
        grid=grid,
        outer_z_mm=outer,
        inner_z_mm=inner,
        membrane_mm=0.05,
        labels=np.zeros((ny, nx), np.int64),
        scheme=LabelScheme(("background",)),
        albedo=albedo,
        landmarks=Landmarks((), Points(Spec, np.zeros((0, 3)))),
        pose=pose,
    )


def render_benchmark(n: int = 5, truth: SpecimenTruth | None = None) -> float:
    """Wall milliseconds per stereo pair (render + optics + sensor), the mean of ``n`` pairs
    after one warm-up, for ``truth`` (default: a 20 x 30 mm specimen at 20 um, the workspace)."""
    tr = truth or synthetic_truth(size_mm=(30.0, 20.0), radius_mm=25.0)
    spec = mujoco.MjSpec()
    handles = add_microscope(spec, tr)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(0)
    try:
        render_pair(model, data, handles, rng)
        t0 = time.perf_counter()
        for _ in range(n):
            render_pair(model, data, handles, rng)
        return (time.perf_counter() - t0) * 1000.0 / n
    finally:
        handles.close()
