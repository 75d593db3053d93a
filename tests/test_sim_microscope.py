"""The simulated stereo microscope: camera geometry, images, milling display, lab calibration
and what stereo matching recovers from the rendered pairs."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from biomill_core.frames import Mi, R
from biomill_core.geometry import Points, rotation_angle_deg
from biomill_core.values import StereoCalibration, StereoPair
from biomill_hardware.mujoco import microscope as ms
from biomill_hardware.specimens.truth import SpecimenTruth

# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def calib_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A private BIOMILL_CACHE for the lab calibration of this module's tests."""
    root = tmp_path_factory.mktemp("biomill_cache")
    old = os.environ.get("BIOMILL_CACHE")
    os.environ["BIOMILL_CACHE"] = str(root)
    yield root
    if old is None:
        del os.environ["BIOMILL_CACHE"]
    else:
        os.environ["BIOMILL_CACHE"] = old


@pytest.fixture(scope="module")
def lab_cal(calib_cache: Path) -> StereoCalibration:
    return ms.lab_calibration(0)


def _scene(
    truth: SpecimenTruth, cfg: ms.MicroscopeConfig | None = None, markers: np.ndarray | None = None
) -> tuple[mujoco.MjModel, mujoco.MjData, ms.MicroscopeHandles]:
    spec = mujoco.MjSpec()
    handles = ms.add_microscope(spec, truth, cfg)
    for i, p in enumerate([] if markers is None else markers):
        g = spec.worldbody.add_geom()
        g.name = f"marker{i}"
        g.type = mujoco.mjtGeom.mjGEOM_SPHERE
        g.size = [0.00012, 0, 0]
        g.pos = p / 1000.0
        g.rgba = [1.0, 0.0, 0.0, 1.0]
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data, handles


# ---------------------------------------------------------------- camera geometry


def test_projection_with_the_true_model_matches_the_render() -> None:
    """A point projected with the true intrinsics, distortion and T_{Mi->R} lands where
    MuJoCo draws it, in both cameras (this checks MuJoCo's -z/y-up camera convention, its
    principal-point sign and the distortion resampling)."""
    cfg = ms.MicroscopeConfig(noise=ms.SensorNoise(enabled=False))
    truth = ms.synthetic_truth(size_mm=(4.0, 4.0))
    look = np.array(truth.pose.matrix[:3, 3])
    markers = look + np.array(
        [[0, 0, 1.0], [9.0, 5.5, 2.0], [-10.0, -7.0, 1.5], [12.0, -8.0, -1.0], [-13.0, 8.0, 3.0]]
    )
    model, data, handles = _scene(truth, cfg, markers)
    pair = ms.render_pair(model, data, handles, np.random.default_rng(0))
    true = ms.true_camera_model(handles)
    assert true.mi_to_r is not None
    in_left = true.mi_to_r.inverse().apply(Points(R, markers))
    in_right = true.right_from_left.apply(in_left)
    for img, pts, intr in (
        (pair.left, in_left.xyz, true.left),
        (pair.right, in_right.xyz, true.right),
    ):
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), intr.k, intr.dist)
        px = np.asarray(img.pixels, dtype=np.float64)
        red = (px[..., 0] - px[..., 1]).clip(0)  # the markers are the only red things
        for u, v in uv.reshape(-1, 2):
            assert 20 < u < cfg.width - 20 and 20 < v < cfg.height - 20
            iu, iv = round(u), round(v)
            win = red[iv - 8 : iv + 9, iu - 8 : iu + 9]
            assert win.sum() > 0, "marker not rendered near its projection"
            ys, xs = np.mgrid[iv - 8 : iv + 9, iu - 8 : iu + 9]
            cu, cv_ = (xs * win).sum() / win.sum(), (ys * win).sum() / win.sum()
            assert abs(cu - u) < 0.3 and abs(cv_ - v) < 0.3, (cu, cv_, u, v)
    # {Mi} is the optical frame: the look-at point lies ahead (+z) of the left camera.
    ahead = true.mi_to_r.inverse().apply(Points(R, look[None]))
    assert ahead.xyz[0, 2] == pytest.approx(cfg.working_distance_mm, abs=3.0)
    handles.close()


def test_stereo_geometry_is_a_plausible_converging_microscope() -> None:
    cfg = ms.MicroscopeConfig()
    rl = ms.true_right_from_left(cfg)
    baseline = float(np.linalg.norm(rl.inverse().translation_mm))
    assert baseline == pytest.approx(24.0, abs=0.2)
    angle = rotation_angle_deg(rl, type(rl).identity(rl.source, rl.target))
    assert 10.0 < angle < 13.0  # near a stereo microscope's 12-15 deg (docs/sim-microscope.md)
    # the field of view at the working distance covers the 30 x 20 mm workspace face
    fov_w = cfg.width / ms.TRUE_LEFT.fx * cfg.working_distance_mm
    fov_h = cfg.height / ms.TRUE_LEFT.fy * cfg.working_distance_mm
    assert fov_w > 30.0 and fov_h > 20.0


# ---------------------------------------------------------------- images


def test_images_carry_sensor_noise_of_the_stated_size() -> None:
    truth = ms.synthetic_truth(size_mm=(6.0, 6.0))
    model, data, handles = _scene(truth)
    a = ms.render_pair(model, data, handles, np.random.default_rng(1))
    b = ms.render_pair(model, data, handles, np.random.default_rng(2))
    assert isinstance(a, StereoPair) and a.left.size == (1280, 960)
    la = np.asarray(a.left.pixels, dtype=np.float64)
    lb = np.asarray(b.left.pixels, dtype=np.float64)
    assert not np.array_equal(la, lb)
    centre = (slice(430, 530), slice(590, 690))
    diff = (la - lb)[centre].ravel()
    level = la[centre].mean()
    # temporal noise of one pixel: shot noise sqrt(e) plus read noise, in DN (before the
    # demosaicing, which averages neighbours and lowers it)
    nz = handles.config.noise
    e = level / 255.0 * nz.full_well_e
    sigma_dn = np.sqrt(e + nz.read_noise_e**2) * 255.0 / nz.full_well_e
    measured = diff.std() / np.sqrt(2.0)
    assert 0.4 * sigma_dn < measured < 1.2 * sigma_dn, (measured, sigma_dn)
    handles.close()


def _optical_blur_numpy(
    img: np.ndarray, depth_mm: np.ndarray, cfg: ms.MicroscopeConfig
) -> np.ndarray:
    """The defocus blur's first, NumPy form (full-frame weights per level), kept as the
    reference of the compiled mix."""
    nz = cfg.noise
    sig = np.sqrt(ms._defocus_sigma_px(depth_mm, cfg) ** 2 + nz.blur_sigma_px**2)
    levels = np.unique(np.array([max(s, nz.blur_sigma_px) for s in ms._BLUR_LEVELS], np.float32))
    sig = np.clip(sig, levels[0], levels[-1])
    lo = max(int(np.searchsorted(levels, float(sig.min()), side="right")) - 1, 0)
    hi = min(int(np.searchsorted(levels, float(sig.max()), side="left")), len(levels) - 1)
    out = np.zeros_like(img)
    for i in range(lo, hi + 1):
        up = (sig - levels[i - 1]) / (levels[i] - levels[i - 1]) if i > 0 else 1.0
        down = (levels[i + 1] - sig) / (levels[i + 1] - levels[i]) if i + 1 < len(levels) else 1.0
        w = np.clip(np.minimum(up, down), 0.0, 1.0).astype(np.float32)
        out += cv2.GaussianBlur(img, (0, 0), float(levels[i])) * w[..., None]
    return out


def test_compiled_defocus_blur_is_bit_identical_to_the_numpy_form() -> None:
    cfg = ms.MicroscopeConfig()
    rng = np.random.default_rng(3)
    img = (rng.random((90, 120, 3)) * 255.0).astype(np.float32)
    # depths from 60 to 200 mm: every blur level, and pixels exactly at the working
    # distance (sigma at the lowest level: one weight of 1, its neighbour's 0)
    depth = rng.uniform(60.0, 200.0, (90, 120)).astype(np.float32)
    depth[::7, ::5] = cfg.working_distance_mm
    scratch: dict[str, np.ndarray] = {}
    for d in (depth, np.clip(depth, 110.0, 130.0)):  # all levels; only the lowest few
        want = _optical_blur_numpy(img, d, cfg)
        for _ in range(2):  # a fresh stack buffer, then the kept one
            got = ms._optical_blur(img, d, cfg, scratch)
            assert got.dtype == np.float32
            assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    # sigmas exactly at each level and just beside it, the compiled mix alone
    levels = np.array([0.6, 0.8, 1.2, 1.8, 2.6, 3.6], np.float32)
    sig = np.concatenate([levels, np.nextafter(levels, 0), np.nextafter(levels, 9)])
    sig = np.clip(sig, levels[0], levels[-1]).astype(np.float32).reshape(1, -1)
    blurred = rng.random((6, 1, sig.shape[1], 3)).astype(np.float32)
    want = np.zeros((1, sig.shape[1], 3), np.float32)
    for i in range(6):
        up = (sig - levels[i - 1]) / (levels[i] - levels[i - 1]) if i > 0 else 1.0
        down = (levels[i + 1] - sig) / (levels[i + 1] - levels[i]) if i < 5 else 1.0
        want += blurred[i] * np.clip(np.minimum(up, down), 0.0, 1.0).astype(np.float32)[..., None]
    got = np.zeros_like(want)
    ms._mix_levels(blurred, sig, levels, 0, got)
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))


def test_compiled_exposure_is_bit_identical_to_the_numpy_form() -> None:
    nz = ms.SensorNoise()
    rng = np.random.default_rng(4)
    to_e, read2 = np.float32(nz.full_well_e / 255.0), np.float32(nz.read_noise_e**2)
    to_dn = np.float32(255.0 / nz.full_well_e)
    # a million photosites: a changed rounding shows in the digital numbers only near a half
    for shape in ((1000, 1000), (300, 400, 3)):  # Bayer photosites; three channels
        sites = (rng.random(shape) * 270.0 - 5.0).astype(np.float32)  # clipped at both ends
        gain = (1.0 + nz.prnu * rng.standard_normal(shape[:2])).astype(np.float32)
        z = rng.standard_normal(shape, dtype=np.float32)
        # the NumPy form sensor_image had
        e = sites * (nz.full_well_e / 255.0) * (gain if sites.ndim == 2 else gain[..., None])
        e = np.maximum(e, 0.0)
        noisy = e + np.sqrt(e + nz.read_noise_e**2) * z
        want = np.clip(np.rint(noisy * (255.0 / nz.full_well_e)), 0, 255).astype(np.uint8)
        got = np.empty(shape, np.uint8)
        s3, z3, got3 = (
            (sites[..., None], z[..., None], got[..., None]) if len(shape) == 2 else (sites, z, got)
        )
        ms._expose(s3, gain, z3, to_e, read2, to_dn, got3)
        assert np.array_equal(got, want)
    # halves round to even, and the clip
    halves = np.array([[0.5, 1.5, 2.5, 254.5, 255.5, -3.0, 300.0]], np.float32)
    got = np.empty(halves.shape, np.uint8)
    one, nil = np.float32(1.0), np.float32(0.0)
    ms._expose(
        halves[..., None], np.ones((1, 7), np.float32), np.zeros((1, 7, 1), np.float32),
        one, nil, one, got[..., None],
    )  # fmt: skip
    assert np.array_equal(got, [[0, 2, 2, 254, 255, 0, 255]])


def test_compiled_depth_conversion_is_bit_identical_to_the_renderers() -> None:
    truth = ms.synthetic_truth(size_mm=(6.0, 6.0))
    model, data, handles = _scene(truth)
    r = handles.renderer(model)
    ms._ensure_synced(model, handles, r)
    for name in handles.cam_names:
        r.update_scene(data, name)
        r.enable_depth_rendering()
        want = np.asarray(r.render(), dtype=np.float32) * 1000.0
        r.disable_depth_rendering()
        got = ms._perspective_depth_mm(r)
        assert got.dtype == np.float32 and np.isfinite(got).all()
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32)), name
        _, via_render = ms._render(r, data, name, True)
        assert via_render is not None and np.array_equal(via_render, want)
        assert not r._depth_rendering and not r.scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT]
    handles.close()


def test_update_surface_shows_grooves_and_the_membrane() -> None:
    truth = ms.synthetic_truth(size_mm=(8.0, 8.0))
    model, data, handles = _scene(truth)
    before = ms.ideal_depth_mm(model, data, handles)
    rgb_before = np.asarray(
        ms.render_pair(model, data, handles, np.random.default_rng(0)).left.pixels
    )
    # a straight groove 0.1 mm deep along y at x = -2 mm, and a milled-through patch at x = +2
    x, y = truth.grid.axes()
    xx, _ = np.meshgrid(x, y)
    top = np.array(truth.outer_z_mm)
    groove = np.abs(xx + 2.0) < 0.5
    top[groove] -= 0.1
    through = np.abs(xx - 2.0) < 0.5
    top[through] = truth.inner_z_mm[through] - 0.01
    ms.update_surface(model, handles, top, truth)
    after = ms.ideal_depth_mm(model, data, handles)
    rgb_after = np.asarray(
        ms.render_pair(model, data, handles, np.random.default_rng(0)).left.pixels
    )

    true = ms.true_camera_model(handles)
    assert true.mi_to_r is not None
    r_to_mi = np.linalg.inv(true.mi_to_r.matrix)

    def pixel(xs: float) -> tuple[int, int]:
        iy = truth.grid.ny // 2
        ix = int(np.argmin(np.abs(x - xs)))
        p_spec = np.array([x[ix], y[iy], truth.outer_z_mm[iy, ix], 1.0])
        p_r = truth.pose.matrix @ p_spec
        p_mi = r_to_mi @ p_r
        k = true.left.k
        return round(k[0, 0] * p_mi[0] / p_mi[2] + k[0, 2]), round(
            k[1, 1] * p_mi[1] / p_mi[2] + k[1, 2]
        )

    u, v = pixel(-2.0)
    deeper = (
        after[v - 2 : v + 3, u - 2 : u + 3].mean() - before[v - 2 : v + 3, u - 2 : u + 3].mean()
    )
    assert 0.05 < deeper < 0.15  # 0.1 mm groove, seen along a slightly oblique ray
    u, v = pixel(2.0)
    col = rgb_after[v - 3 : v + 4, u - 3 : u + 4].reshape(-1, 3).mean(0)
    col0 = rgb_before[v - 3 : v + 4, u - 3 : u + 4].reshape(-1, 3).mean(0)
    # the egg's membrane is whiter and less yellow than the bone's speckle there
    assert col[2] - col[0] > col0[2] - col0[0] + 5.0
    u, v = pixel(0.0)
    assert np.allclose(after[v, u], before[v, u], atol=1e-3)  # untouched bone stays put
    handles.close()


# ---------------------------------------------------------------- calibration and stereo


@pytest.mark.slow
def test_lab_calibration_is_estimated_close_but_not_copied(
    lab_cal: StereoCalibration, calib_cache: Path
) -> None:
    assert lab_cal.reprojection_px < 0.2  # measured 0.03 px (docs/sim-microscope.md)
    true = ms.true_camera_model(ms.MicroscopeConfig())
    for est, tru in ((lab_cal.left, true.left), (lab_cal.right, true.right)):
        assert not np.allclose(est.k, tru.k, rtol=0, atol=1e-6)  # estimated, not copied
        assert np.allclose(est.k[[0, 1], [0, 1]], tru.k[[0, 1], [0, 1]], rtol=0.005)
        assert np.allclose(est.k[:2, 2], tru.k[:2, 2], atol=8.0)
    b_est = np.linalg.norm(lab_cal.right_from_left.translation_mm)
    b_true = np.linalg.norm(true.right_from_left.translation_mm)
    assert b_est != b_true and abs(b_est - b_true) / b_true < 0.005
    assert rotation_angle_deg(lab_cal.right_from_left, true.right_from_left) < 0.2
    # saved with its reprojection error, and read back from the cache
    files = list((calib_cache / "calibration").glob("lab_*_seed0.json"))
    assert len(files) == 1
    saved = json.loads(files[0].read_text())
    assert saved["reprojection_px"] == pytest.approx(lab_cal.reprojection_px)
    assert saved["poses_used"] >= 10
    again = ms.lab_calibration(0)
    assert np.array_equal(again.left.k, lab_cal.left.k)


def sgbm_points_mi(
    pair: StereoPair, cal: StereoCalibration, z_mm: tuple[float, float]
) -> np.ndarray:
    """Dense stereo as a plugin would do it: rectify (flags=0 for converging cameras), SGBM,
    reproject; returns (N, 3) points in {Mi} (mm)."""
    size = (cal.left.width, cal.left.height)
    t = cal.right_from_left.matrix
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
        cal.left.k,
        cal.left.dist.reshape(1, 5),
        cal.right.k,
        cal.right.dist.reshape(1, 5),
        size,
        t[:3, :3],
        t[:3, 3].reshape(3, 1),
        flags=0,
        alpha=0,
    )
    m1 = cv2.initUndistortRectifyMap(cal.left.k, cal.left.dist, r1, p1, size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(cal.right.k, cal.right.dist, r2, p2, size, cv2.CV_32FC1)
    grey_l = cv2.cvtColor(np.asarray(pair.left.pixels), cv2.COLOR_RGB2GRAY)
    grey_r = cv2.cvtColor(np.asarray(pair.right.pixels), cv2.COLOR_RGB2GRAY)
    rect_l = cv2.remap(grey_l, m1[0], m1[1], cv2.INTER_LINEAR)
    rect_r = cv2.remap(grey_r, m2[0], m2[1], cv2.INTER_LINEAR)
    f, bx = p1[0, 0], -p2[0, 3] / p1[0, 0]
    shift = p1[0, 2] - p2[0, 2]
    d_lo, d_hi = shift + f * bx / z_mm[1], shift + f * bx / z_mm[0]
    min_d = int(np.floor(d_lo)) - 8
    num_d = int(np.ceil((d_hi - min_d + 8) / 16.0)) * 16
    bs = 5
    sgbm = cv2.StereoSGBM.create(
        minDisparity=min_d,
        numDisparities=num_d,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_HH,
    )
    disp = sgbm.compute(rect_l, rect_r).astype(np.float32) / 16.0
    xyz = cv2.reprojectImageTo3D(disp, q)[disp > min_d]
    pts: np.ndarray = xyz @ r1  # rectified-left -> {Mi}
    return pts


@pytest.mark.slow
def test_sgbm_recovers_the_surface_with_the_lab_calibration(lab_cal: StereoCalibration) -> None:
    """The rendered pairs carry real geometry: SGBM on them, with the lab's calibration,
    recovers the specimen's true surface; with the true model it is several times better."""
    truth = ms.synthetic_truth()
    model, data, handles = _scene(truth)
    pair = ms.render_pair(model, data, handles, np.random.default_rng(3))
    true = ms.true_camera_model(handles)
    assert true.mi_to_r is not None
    true_cal = StereoCalibration(true.left, true.right, true.right_from_left, 0.0)
    x, y = truth.grid.axes()
    surface = RegularGridInterpolator((y, x), truth.outer_z_mm, bounds_error=False)
    spec_from_mi = np.linalg.inv(truth.pose.matrix) @ true.mi_to_r.matrix
    errors = {}
    for name, cal in (("true", true_cal), ("lab", lab_cal)):
        p = sgbm_points_mi(pair, cal, (110.0, 130.0))
        ps = p @ spec_from_mi[:3, :3].T + spec_from_mi[:3, 3]
        inside = (np.abs(ps[:, 0]) < 5.5) & (np.abs(ps[:, 1]) < 5.5)
        e = ps[inside, 2] - surface(ps[inside][:, [1, 0]])
        assert inside.sum() > 100_000  # dense: most of the 11 x 11 mm patch
        errors[name] = (float(np.median(e)), float(np.sqrt(np.mean(e**2))))
    # measured (docs/sim-microscope.md): true model median 0.000 mm, RMSE 0.019 mm; lab
    # calibrations of seeds 0-3: median -0.09..+0.09 mm (a depth-scale error from the focal
    # length's estimate), RMSE 0.027-0.096 mm; seed 0: +0.029 / 0.064 mm
    assert abs(errors["true"][0]) < 0.01 and errors["true"][1] < 0.035
    assert abs(errors["lab"][0]) < 0.15 and errors["lab"][1] < 0.15
    assert errors["lab"][1] > errors["true"][1]
    handles.close()


def test_benchmark_reports_milliseconds_per_pair() -> None:
    small = ms.synthetic_truth(size_mm=(4.0, 4.0))
    ms_per_pair = ms.render_benchmark(n=1, truth=small)
    assert 1.0 < ms_per_pair < 20_000.0


def test_true_model_needs_handles_for_the_mount() -> None:
    true = ms.true_camera_model(replace(ms.MicroscopeConfig(), tilt_deg=5.0))
    assert true.mi_to_r is None
    assert true.right_from_left.source is Mi
