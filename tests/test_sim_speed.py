"""The speed-ups of the simulated world change no result (docs/performance.md).

Speed itself is measured by ``biomill bench sim --json``, not by a timed test.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
import pytest

from biomill_hardware.material import Workpiece
from biomill_hardware.material.kernel import deflection as _deflection
from biomill_hardware.material.workpiece import _contact_xy
from biomill_hardware.mujoco.robot import READY_Q, Servo, _unobserved_stages
from biomill_hardware.mujoco.scene import build_scene


def _servo_run(skip_unobserved: bool) -> np.ndarray:
    scene = build_scene()
    model, data = scene.model, scene.data
    servo = Servo(model, data)
    if not skip_unobserved:
        servo._inner_flags = 0
    servo.hold(READY_Q)
    rng = np.random.default_rng(3)
    drill = model.body("drill").id
    scale = np.r_[np.ones(7), 0.1]
    rows = []
    for k in range(150):
        q = READY_Q + 0.01 * np.sin(k / 20.0) * scale
        servo.command(q, 0.01 * np.cos(k / 20.0) * scale)
        data.xfrc_applied[drill, :3] = rng.normal(0.0, 2.0, 3)
        servo.run(10)
        rows.append(np.r_[data.qpos, data.qvel, data.sensordata])
    return np.array(rows)


def test_skipping_unobserved_stages_is_bit_identical() -> None:
    model = build_scene().model
    flags = _unobserved_stages(model)
    # the arm scene has memoryless F/T sensors and no colliding geoms: both stages skip
    assert flags & int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    assert flags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    fast, plain = _servo_run(True), _servo_run(False)
    assert np.array_equal(fast, plain)
    assert model.opt.disableflags == 0  # run() restores the model's own flags


def test_colliding_geoms_keep_the_collision_stage() -> None:
    scene = build_scene()
    model = scene.model
    model.geom_contype[0] = 1
    model.geom_conaffinity[1] = 1
    assert not _unobserved_stages(model) & int(mujoco.mjtDisableBit.mjDSBL_CONTACT)


def test_closed_form_lift_is_the_fixed_point_of_the_thrust_balance() -> None:
    r = 0.5115
    for d0 in (1e-6, 1e-3, 0.05, 0.2, 0.5115):
        for beta in (1e-4, 0.01, 0.1, 1.0, 10.0):
            lift = _deflection(d0, r, beta)
            assert 0.0 <= lift <= d0
            d = d0 - lift
            assert abs(lift - beta * np.sqrt(2.0 * r * d - d * d)) < 1e-12 * max(1.0, beta)
            # the 30-step bisection it replaces
            lo, hi = 0.0, d0
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                dm = d0 - mid
                if beta * np.sqrt(2.0 * r * dm - dm * dm) > mid:
                    lo = mid
                else:
                    hi = mid
            assert abs(lift - 0.5 * (lo + hi)) < 1e-9
    assert _deflection(0.0, r, 1.0) == 0.0
    assert _deflection(-0.01, r, 1.0) == 0.0
    assert _deflection(0.1, r, 0.0) == 0.0


def test_compiled_envelope_matches_the_numpy_reference() -> None:
    """The compiled kernel's envelope is ``capsule_lower_envelope`` (same arithmetic): same
    covered cells and heights to 1e-12 mm on random segments, vertical moves included."""
    from biomill_hardware.material.envelope import capsule_lower_envelope
    from biomill_hardware.material.kernel import max_indentation, mill_box

    rng = np.random.default_rng(7)
    x = np.linspace(-1.2, 1.2, 61)
    worst = 0.0
    for k in range(300):
        p0 = rng.uniform(-0.5, 0.5, 3)
        p1 = p0 + (rng.normal(0.0, 0.05, 3) if k % 10 else np.array([0.0, 0.0, 0.01]))
        want = capsule_lower_envelope(x, x, p0, p1, 0.5)
        # beta = 0 (rigid) and an inner boundary far below: top becomes min(top, env)
        top = np.full((61, 61), 10.0)
        ones = np.ones((61, 61))
        lift, _, _, _ = mill_box(x, x, top, np.full((61, 61), -10.0), ones, p0, p1, 0.5, 0.0)
        assert lift == 0.0
        got = np.where(top < 10.0, top, np.inf)
        assert np.array_equal(np.isinf(got), np.isinf(want))
        fin = np.isfinite(want)
        worst = max(worst, float(np.max(np.abs(got[fin] - want[fin]), initial=0.0)))
        flat = np.zeros((61, 61))
        depth = max_indentation(x, x, flat, p1, 0.5)
        want_depth = max(float(np.max(-capsule_lower_envelope(x, x, p1, p1, 0.5))), 0.0)
        assert abs(depth - want_depth) < 1e-12
    assert worst < 1e-12


def test_a_burr_deepening_its_groove_rides_the_floor_if_thrust_would_lift_it_clear() -> None:
    """The thrust's chord runs from the groove's rim, so it would lift the burr further than
    it reaches in: it rides on the floor instead, removing nothing, pushed back by exactly what
    it reaches in (so the F/T and the servo feel the contact)."""
    from biomill_hardware.material.kernel import mill_box

    x = np.linspace(-1.2, 1.2, 241)
    xx, yy = np.meshgrid(x, x)
    rho2 = xx**2 + yy**2
    # a groove cut by the same r = 0.5 sphere with its bottom at z = 0, in a surface at 0.3
    top = np.minimum(0.5 - np.sqrt(np.maximum(0.25 - rho2, 0.0)), 0.3)
    before = top.copy()
    inner = np.full_like(top, -10.0)
    p = np.array([0.0, 0.0, 0.5 - 0.002])  # 2 um deeper than the groove
    lift, removed, height, _ = mill_box(x, x, top, inner, np.ones_like(top), p, p, 0.5, 0.05)
    assert lift == pytest.approx(0.002, abs=1e-6)
    assert height < 1e-6 and np.max(before - top) < 1e-6
    # a burr plunged into a fresh flat surface still cuts: lift below what it reaches in
    flat = np.zeros_like(top)
    lift, removed, height, _ = mill_box(x, x, flat, inner, np.ones_like(top), p, p, 0.5, 0.05)
    assert 0.0 < lift < 0.002 and removed > 0


def _balance_reference(wp: Workpiece, p_free: np.ndarray, n: np.ndarray, c_n: float) -> Any:
    """``Workpiece._balance`` before it was compiled: the support looked up first, then the
    bisection in Python over ``indentation`` and ``probe_force_magnitude``."""
    at = _contact_xy(p_free, n, 0.5)
    support = (wp.local_k_b(at), wp.support_loss(at))

    def f(force: float) -> float:
        q = p_free + c_n * force * n
        return wp.probe_force_magnitude(q[:2], wp.indentation(q, 0.5) * n[2], support)

    hi, lo = f(0.0), 0.0
    if hi <= 0.0 or c_n <= 0.0:
        return hi, 0
    for k in range(40):
        mid = 0.5 * (lo + hi)
        if mid - f(mid) > 0.0:
            hi = mid
        else:
            lo = mid
        if hi - lo < 1e-6:
            return lo, k
    return lo, 40


def test_compiled_probe_balance_is_the_python_bisection_bit_for_bit() -> None:
    """A still burr's force balance (every control period of a contact or probe) gives the
    same force and iteration count as the Python bisection it replaced, on and beside a
    groove, tilted normals, air and contact, the arm's range of compliances."""
    from test_sim_world import flat_truth, mill_circle

    wp = Workpiece(flat_truth(0.32, half=2.0))
    mill_circle(wp, 1.0, 0.28, gap_deg=60.0)  # a groove with a ligament, open on one side
    rng = np.random.default_rng(11)
    contacts = 0
    for _ in range(300):
        xy = rng.uniform(-1.6, 1.6, 2)
        tilt = rng.normal(0.0, 0.15, 2)
        n = np.array([tilt[0], tilt[1], 1.0]) / np.sqrt(1.0 + tilt @ tilt)
        p_free = np.array([xy[0], xy[1], 0.5 - rng.uniform(-0.005, 0.02)])
        c_n = float(rng.uniform(0.01, 0.1))  # mm/N: a 10-100 N/mm servoed arm
        got = wp._balance(p_free, n, c_n, 0.5)
        want = _balance_reference(wp, p_free, n, c_n)
        assert got == want and type(got[0]) is float
        contacts += got[0] > 0.0
    assert contacts > 100  # most draws press into the shell


def _probe_reference(wp: Workpiece, p: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``Workpiece.probe`` before its early return for a burr clear of the surface: the
    normal, the balance and the indentation at the balanced point, whatever the gap."""
    iy, ix = wp._cell(p[:2])
    n = wp._normal(iy, ix)
    c_n = float(n @ c @ n)
    mag, _ = wp._balance(p, n, c_n, 0.5)
    q = p + c_n * mag * n
    delta = wp.indentation(q, 0.5) * n[2]
    if delta <= 0.0:
        return np.zeros(3)
    at = _contact_xy(q, n, 0.5)
    mag = wp.probe_force_magnitude(at, delta)
    if wp._fracture(at, mag):
        return _probe_reference(wp, p, c)
    out: np.ndarray = mag * n
    return out


def test_a_probe_clear_of_the_surface_is_the_full_balance_bit_for_bit() -> None:
    """Every control period of an approach asks the still burr's force: clear of the
    surface it now returns at the first indentation. The force (and any ligament it breaks)
    is the full path's, in air, grazing and in contact, on and beside a groove."""
    import copy

    from test_sim_world import flat_truth, mill_circle

    wp = Workpiece(flat_truth(0.32, half=2.0))
    mill_circle(wp, 1.0, 0.28, gap_deg=60.0)
    rng = np.random.default_rng(12)
    clear = contacts = 0
    for _ in range(300):
        xy = rng.uniform(-1.6, 1.6, 2)
        # from 20 um above the top to 20 um into it: the last steps of an approach, a push
        p = np.array([xy[0], xy[1], 0.5 + rng.uniform(-0.02, 0.02)])
        c = np.diag(rng.uniform(0.01, 0.1, 3))  # mm/N: a 10-100 N/mm servoed arm
        ref = copy.deepcopy(wp)
        want = _probe_reference(ref, p, c)
        got = wp.probe(p, 0.5, c)
        assert np.array_equal(got, want) and got.dtype == want.dtype
        assert np.array_equal(wp._broken, ref._broken)
        clear += wp.indentation(p, 0.5) == 0.0
        contacts += bool(got.any())
    assert clear > 50 and contacts > 50  # the draws cover both sides of contact


def _stressed_reference(wp: Workpiece, xy: np.ndarray, bridges: bool) -> Any:
    """``Workpiece._stressed`` before it kept to the candidate cells: distances, sectors and
    floors over the ligament search's whole box."""
    from biomill_hardware.material import ligament
    from biomill_hardware.material.workpiece import (
        FLOOR_MM,
        FLOOR_REACH_MM,
        GROOVE_FRACTION,
        _ray_weights,
    )

    m, rays = wp.params, wp._rays(xy)
    w, share = _ray_weights(rays)
    holding = (w > 0) & ~rays.through.any(axis=1) & np.isfinite(rays.lig)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64)), np.zeros(0)
    if not holding.any():
        return empty
    bridged = bridges and share > 0.0
    reach = m.support_radius_mm
    if bridged:
        reach = max(reach, float(rays.lig_at[holding].max()) + FLOOR_REACH_MM)
    box = wp._bbox(xy - reach, xy + reach)
    if box is None:
        return empty
    sy, sx = box
    top, outer = wp.top_z_mm[sy, sx], wp.truth.outer_z_mm[sy, sx]
    inner = wp.truth.inner_z_mm[sy, sx]
    left = top - inner - m.through_tol_mm
    groove = (top < outer) & (outer - top >= GROOVE_FRACTION * (outer - inner))
    dist = np.hypot(wp._x[sx][None, :] - xy[0], wp._y[sy][:, None] - xy[1])
    mask = groove & (left > 0.0) & ~wp._broken[sy, sx] & (dist <= reach)
    full = np.clip(outer - inner - m.through_tol_mm, 1e-3, None)
    left = np.where(mask, left, 1.0)
    if not mask.any():
        return empty
    n_rays = len(rays.lig)
    dx = wp._x[sx][None, :] - xy[0]
    dy = wp._y[sy][:, None] - xy[1]
    ray = np.round(np.arctan2(dy, dx) % (2 * np.pi) / (2 * np.pi / n_rays)).astype(np.int64)
    ray %= n_rays
    ref = np.where(holding, np.arange(n_rays), -1)
    for step in (-1, 1):
        ref = np.where((ref < 0) & np.roll(holding, step), np.roll(np.arange(n_rays), step), ref)
    ray = ref[ray]
    held = ray >= 0
    ray = np.where(held, ray, 0)
    floor = (
        mask
        & held
        & (np.abs(dist - rays.lig_at[ray]) <= FLOOR_REACH_MM)
        & (left <= rays.lig[ray] + FLOOR_MM)
    )
    unit = np.zeros(dist.shape)
    near = floor & (dist <= m.support_radius_mm)
    unit[near] = ligament.stress_mpa(1.0, dist[near], left[near], full[near])
    if bridged:
        sigma = ligament.bridge_stress_mpa(1.0, share, rays.lig_at, rays.lig, rays.full)
        unit = np.where(floor, np.maximum(unit, sigma[ray]), unit)
    keep = floor & (unit > 0.0)
    jy, jx = np.nonzero(keep)
    return (jy + sy.start, jx + sx.start), unit[keep]


@pytest.mark.parametrize("gap_deg", [0.0, 60.0])
def test_the_stressed_ligaments_are_the_whole_box_form_bit_for_bit(gap_deg: float) -> None:
    """The ligaments a probe loads and their stress per newton (every support lookup) are
    those of the whole-box form they replaced: the same cells in the same order and the
    same floats, on a ring groove left whole or through along part of it (bridges), with
    broken cells, inside, on and outside the groove, with and without the bridges' load."""
    from test_sim_world import flat_truth, mill_circle

    wp = Workpiece(flat_truth(0.32, half=2.0))
    mill_circle(wp, 1.0, 0.30, gap_deg=gap_deg)
    if gap_deg:
        mill_circle(wp, 1.0, 0.33, gap_deg=360.0 - gap_deg)  # through away from the gap
    rng = np.random.default_rng(5)
    iy, ix = np.nonzero(wp.top_z_mm < wp.truth.outer_z_mm)
    pick = rng.choice(len(iy), 40, replace=False)
    wp._broken[iy[pick], ix[pick]] = True
    loaded = 0
    for deeper in (False, True):
        if deeper:  # the groove cells kept between lookups are forgotten at a removal
            mill_circle(wp, 1.0, 0.31, gap_deg=90.0)
            wp._broken[iy[pick[:20]], ix[pick[:20]]] = False
        for _ in range(40):
            xy = rng.uniform(-1.8, 1.8, 2)
            for bridges in (True, False):
                (gy, gx), got = wp._stressed(xy, wp._rays(xy), bridges)
                (wy, wx), want = _stressed_reference(wp, xy, bridges)
                assert np.array_equal(gy, wy) and np.array_equal(gx, wx)
                assert got.dtype == want.dtype and np.array_equal(got, want)
                loaded += got.size > 0
    assert loaded > 40


def test_the_gears_inverse_on_many_rows_is_row_by_row_bit_for_bit() -> None:
    """``_Engine.tip_stream`` inverts the gears' error on a pass's rows at once: the same
    floats as one row at a time (its form before), on the robot's own gears. Unit: one row."""
    from biomill_hardware.mujoco.robot import TransmissionError

    te = TransmissionError.of_robot(len(READY_Q))
    rows = np.random.default_rng(2).uniform(-3.0, 3.0, (2000, len(READY_Q)))
    together = te.motor(rows)
    assert np.array_equal(together, np.array([te.motor(q) for q in rows]))
    assert np.array_equal(te.motor(rows[::3]), np.array([te.motor(q) for q in rows[::3]]))
    assert not np.array_equal(together, rows)  # the gears' error is there to invert
