"""The simulated world's specimens and material model (issue 3, items 3, 4, 7)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from biomill_core.frames import Specimen
from biomill_hardware.material import (
    Workpiece,
    capsule_lower_envelope,
    circular_segment_area,
    draw_material,
    ligament,
)
from biomill_hardware.material.params import THROUGH_TOL_MM
from biomill_hardware.specimens import SpecimenTruth, make_specimen
from biomill_hardware.specimens.common import flat_plate

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "maga2017"


def flat_truth(thickness: float = 0.32, cell: float = 0.02, half: float = 4.0) -> SpecimenTruth:
    material = draw_material("egg", np.random.default_rng(0), thickness, 21.5)
    return flat_plate("egg", half, thickness, material, cell)


def rigid(wp: Workpiece) -> Workpiece:
    """No runout and no thrust: the pure geometry of removal."""
    from dataclasses import replace

    assert wp.material is not None
    wp.material = replace(wp.material, runout_mm=0.0, line_load_n_per_mm=0.0)
    return wp


# ---------------------------------------------------------------- removal geometry


def test_envelope_of_a_point_sphere_is_the_sphere() -> None:
    x = np.linspace(-1, 1, 101)
    p = np.array([0.1, -0.2, 0.3])
    env = capsule_lower_envelope(x, x, p, p, 0.5)
    xx, yy = np.meshgrid(x, x)
    d2 = (xx - 0.1) ** 2 + (yy + 0.2) ** 2
    want = np.where(d2 <= 0.25, 0.3 - np.sqrt(np.clip(0.25 - d2, 0, None)), np.inf)
    assert np.array_equal(np.isinf(env), np.isinf(want))
    fin = np.isfinite(want)
    assert np.max(np.abs(env[fin] - want[fin])) < 1e-12


def test_envelope_of_a_sloped_segment_matches_dense_sampling() -> None:
    x = np.linspace(-1.5, 1.5, 121)
    p0, p1 = np.array([-0.7, -0.3, 0.2]), np.array([0.8, 0.4, -0.1])
    env = capsule_lower_envelope(x, x, p0, p1, 0.5)
    dense = np.full(env.shape, np.inf)
    for t in np.linspace(0, 1, 4001):
        c = p0 + t * (p1 - p0)
        dense = np.minimum(dense, capsule_lower_envelope(x, x, c, c, 0.5))
    fin = np.isfinite(dense)
    extra = np.isfinite(env) & ~fin  # rim cells the samples step over
    assert not np.any(fin & ~np.isfinite(env))
    assert extra.sum() <= 0.01 * fin.sum()
    assert np.max(np.abs(env[fin] - dense[fin])) < 2e-5  # dense sampling's own error
    assert np.all(env[fin] <= dense[fin] + 1e-12)  # exact envelope is never above samples


@pytest.mark.parametrize("depth", [0.06, 0.12, 0.2])
def test_straight_groove_has_the_analytic_cross_section(depth: float) -> None:
    wp = rigid(Workpiece(flat_truth()))
    r = 0.5
    z = -depth + r
    xs = np.linspace(-3.0, 3.0, 601)
    for a, b in itertools.pairwise(xs):
        wp.mill(np.array([a, 0.0, z]), np.array([b, 0.0, z]), r, True)
    x, y = wp.grid.axes()
    col = np.argmin(np.abs(x))
    prof = -wp.top_z_mm[:, col]
    # depth at the centre line and width at the surface: 2 sqrt(2 r d - d^2)
    assert abs(prof.max() - depth) < 1e-9
    half_w = np.sqrt(2 * r * depth - depth**2)
    cut_y = y[prof > 1e-9]
    assert abs(cut_y.max() - half_w) <= wp.grid.cell_mm + 1e-9
    # cross-section area against the circular segment (grid quadrature)
    area = prof.sum() * wp.grid.cell_mm
    assert abs(area - float(circular_segment_area(r, depth))) < 0.01 * float(
        circular_segment_area(r, depth)
    )
    # removed volume: area x length (+ the two hemispherical end caps)
    caps = np.pi * depth**2 * (r - depth / 3)  # one sphere cap = two half caps
    want = float(circular_segment_area(r, depth)) * 6.0 + caps
    assert abs(wp.removed_mm3 - want) < 0.02 * want


def test_removal_never_adds_material_and_counts_only_shell() -> None:
    wp = rigid(Workpiece(flat_truth(thickness=0.1)))
    before = wp.top_z_mm.copy()
    res = wp.mill(np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.0, 0.3]), 0.5, True)
    assert np.all(wp.top_z_mm <= before)
    assert res.removed_mm3 <= np.pi * 0.5**2 * 0.1 + 1e-9  # at most the shell under it
    assert res.membrane_damage  # the sphere bottom at -0.2 is 0.1 mm past the inner boundary


# ---------------------------------------------------------------- cutting compliance


def test_thrust_makes_the_cut_shallower_and_grows_with_depth() -> None:
    errs = []
    for depth in (0.06, 0.12):
        wp = Workpiece(flat_truth())
        assert wp.material is not None
        from dataclasses import replace

        # a soft tool side (30 N/mm, servo-like) makes the thrust's effect plain
        wp.material = replace(wp.material, runout_mm=0.0, tool_stiffness_n_per_mm=30.0)
        z = -depth + 0.5
        forces = []
        for a in np.arange(-2.0, 2.0, 0.005):
            r = wp.mill(np.array([a, 0.0, z]), np.array([a + 0.005, 0.0, z]), 0.5, True)
            forces.append(r.force_n[2])
        real = -wp.top_z_mm[:, np.argmin(np.abs(wp.grid.axes()[0]))].min()
        errs.append(depth - real)
        assert 0.05 < np.median(forces) < 2.0  # thrust on the burr, N, pushes it out (+z)
    assert 0.0 < errs[0] < errs[1] < 0.05


def test_thrust_falls_once_the_floor_under_the_burr_is_through() -> None:
    """Deepening a small round opening 0.04 mm per pass through a 0.32 mm shell: the axial
    thrust grows with the engaged depth, then falls once the burr works over the void of a
    milled-through floor (only the walls still bear on it)."""
    wp = Workpiece(flat_truth())
    th = np.linspace(0.0, 2 * np.pi, 200)
    thrust = {}
    for depth in np.arange(0.04, 0.57, 0.04):
        z = -depth + 0.5
        f = [
            wp.mill(
                np.array([0.5 * np.cos(a), 0.5 * np.sin(a), z]),
                np.array([0.5 * np.cos(b), 0.5 * np.sin(b), z]),
                0.5,
                True,
            ).force_n[2]
            for a, b in itertools.pairwise(th)
        ]
        thrust[round(depth, 2)] = float(np.median(f))
    before = [thrust[d] for d in (0.04, 0.12, 0.2, 0.28)]
    assert all(a < b for a, b in itertools.pairwise(before))  # deeper engagement, more thrust
    assert thrust[0.44] < 0.3 * thrust[0.28] and thrust[0.56] < 0.1 * thrust[0.28]


# ---------------------------------------------------------------- probing


def ring_groove(wp: Workpiece, radius: float, through_fraction: float) -> None:
    """Cut a ring groove of the burr's width; the part at angle < 2 pi f is through, the
    rest is left at 60 % depth."""
    x, y = wp.grid.axes()
    rr = np.sqrt(x[None, :] ** 2 + y[:, None] ** 2)
    ang = np.mod(np.arctan2(y[:, None], x[None, :]) + np.pi, 2 * np.pi)
    groove = np.abs(rr - radius) <= 0.5
    inner, outer = wp.truth.inner_z_mm, wp.truth.outer_z_mm
    through = groove & (ang < 2 * np.pi * through_fraction)
    wp.carve(groove, outer - 0.6 * (outer - inner))
    wp.carve(through, inner)


def curve(wp: Workpiece, xy: np.ndarray) -> tuple[float, float]:
    dc = wp.params.soften_after_mm
    d = np.linspace(0.0, 10.0 * dc, 61)
    f = np.array([wp.probe_force_magnitude(xy, float(v)) for v in d])
    k = np.diff(f) / np.diff(d)
    mid = 0.5 * (d[1:] + d[:-1])
    return float(k[mid < dc].mean()), float(k[mid > 2.0 * dc].mean())


def test_force_displacement_intact_vs_penetrated() -> None:
    truth = flat_truth()
    xy = np.array([-2.1, 0.0])  # 0.9 mm inside a 3 mm ring, towards the through part
    intact = Workpiece(truth)
    ks0, ke0 = curve(intact, xy)
    assert ke0 == pytest.approx(ks0, rel=1e-9)  # no groove: exactly linear
    ring_groove(intact, 3.0, 0.0)
    ks, ke = curve(intact, xy)
    # 60 % deep all round: the 108 um ligament left above the egg's 20 um tolerance has
    # given up some of its support already (a thinning ligament, ligament.py)
    assert intact.material is not None
    lam = float(ligament.support_loss(0.4 * 0.32 - 0.02, 0.32 - 0.02))
    assert 0.05 < lam < 0.5
    assert ke / ks == pytest.approx(1.0 - lam * (1.0 - intact.material.kt_ratio), rel=1e-6)
    pen = Workpiece(truth)
    ring_groove(pen, 3.0, 1.0)
    ks2, ke2 = curve(pen, xy)
    assert ks2 == pytest.approx(ks)  # K_start ~ k_b
    assert pen.material is not None
    assert ke2 / ks2 == pytest.approx(pen.material.kt_ratio, rel=1e-6)  # K_end = k_t < k_b
    half = Workpiece(truth)
    ring_groove(half, 3.0, 0.5)
    _, ke3 = curve(half, xy)
    assert ke2 < ke3 < ke  # partial loss of support: intermediate


def test_probe_force_along_normal_and_relative_change_is_consistent() -> None:
    ratios, kbs = [], []
    for seed in range(6):
        tr = make_specimen("egg", seed)
        wp = Workpiece(tr)
        site = tr.landmarks["window_site"]
        f = wp.probe(site + np.array([0.0, 0.0, 0.5 - 0.01]), 0.5)
        assert f[2] > 0 and np.linalg.norm(f[:2]) < 0.05 * f[2]
        kb = wp.local_k_b(site[:2])
        assert np.linalg.norm(f) == pytest.approx(kb * 0.01, rel=0.05)
        kbs.append(kb)
        assert tr.material is not None
        ratios.append(tr.material.kt_ratio)
    kbs_a, ratios_a = np.array(kbs), np.array(ratios)
    assert kbs_a.std() / kbs_a.mean() > 2 * ratios_a.std() / ratios_a.mean()


# ---------------------------------------------------------------- outcomes


def circle(r: float, n: int = 200) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def mill_circle(wp: Workpiece, r: float, depth: float, gap_deg: float = 0.0) -> None:
    n = 600
    a = np.linspace(np.radians(gap_deg), 2 * np.pi, n)
    z = -depth + 0.5
    pts = np.column_stack([r * np.cos(a), r * np.sin(a), np.full(n, z)])
    for p0, p1 in itertools.pairwise(pts):
        wp.mill(p0, p1, 0.5, True)


def test_outcome_success() -> None:
    wp = rigid(Workpiece(flat_truth(0.32)))
    mill_circle(wp, 2.5, 0.32 + 0.02)  # 20 um past the inner boundary: within tolerance 35 um
    ev = wp.evaluate(circle(2.5), sim_time_s=12.0, wall_time_s=0.1)
    assert ev.outcome == "success" and ev.detachable and not ev.membrane_damage
    assert ev.removed_mm3 > 0 and ev.sim_time_s == 12.0


def test_a_free_flap_is_free_even_where_the_groove_runs_off_the_contour() -> None:
    # The groove just through (5 um past the boundary: ~0.14 mm wide where through) runs
    # 0.1 mm outside the nominal contour, as the arm's gear error can put it: the flap
    # reaches across the contour line and is still free. An unmilled gap is a bridge.
    wp = rigid(Workpiece(flat_truth(0.32)))
    mill_circle(wp, 2.6, 0.32 + 0.005)
    assert wp.detachable(circle(2.5))[0]
    wp = rigid(Workpiece(flat_truth(0.32)))
    mill_circle(wp, 2.6, 0.32 + 0.005, gap_deg=20.0)
    free, bridges = wp.detachable(circle(2.5))
    assert not free and bridges > 0


def test_egg_remnant_of_unfused_mammillary_cones_counts_as_through() -> None:
    # 15 um of shell left all round: on an egg the unfused cone bases (< 20 um) hold no flap;
    # 25 um is a plate that does. Bone keeps the 5 um tolerance.
    from dataclasses import replace

    for left, free in ((0.015, True), (0.025, False)):
        wp = rigid(Workpiece(flat_truth(0.32)))
        mill_circle(wp, 2.5, 0.32 - left)
        assert wp.detachable(circle(2.5))[0] is free
    bone = rigid(Workpiece(flat_truth(0.32)))
    assert bone.material is not None
    bone.material = replace(bone.material, through_tol_mm=THROUGH_TOL_MM["mouse"])
    mill_circle(bone, 2.5, 0.32 - 0.015)
    assert not bone.detachable(circle(2.5))[0]


def test_outcome_membrane_damage() -> None:
    wp = rigid(Workpiece(flat_truth(0.32)))
    mill_circle(wp, 2.5, 0.32 + 0.06)
    ev = wp.evaluate(circle(2.5))
    assert ev.outcome == "membrane_damage" and ev.max_overcut_mm > 0.035


def test_outcome_incomplete_shallow_and_bridge() -> None:
    wp = rigid(Workpiece(flat_truth(0.32)))
    mill_circle(wp, 2.5, 0.25)
    assert wp.evaluate(circle(2.5)).outcome == "incomplete"
    wp2 = rigid(Workpiece(flat_truth(0.32)))
    mill_circle(wp2, 2.5, 0.34, gap_deg=40.0)  # a 40 degree bridge left
    ev = wp2.evaluate(circle(2.5))
    assert ev.outcome == "incomplete" and ev.bridge_cells > 0


def test_a_region_the_scan_shows_no_bone_in_is_no_free_edge() -> None:
    # A mouse vault's steep flanks have zero thickness in the height field (vertical rays
    # miss them): unmilled, they must not count as a groove milled through.
    from dataclasses import replace

    tr = flat_truth(0.32)
    x, _ = tr.grid.axes()
    inner = np.where(x[None, :] > 1.5, tr.outer_z_mm, tr.inner_z_mm)
    wp = rigid(Workpiece(replace(tr, inner_z_mm=inner)))
    assert wp.support_loss(np.array([0.0, 0.0])) == 0.0
    mill_circle(wp, 1.0, 0.34)  # a groove through all round: the flap inside is loose
    assert wp.support_loss(np.array([0.2, 0.0])) > 0.95


def test_a_probe_on_a_slope_is_borne_by_the_structure_where_it_touches() -> None:
    # A 30 deg slope whose plate thickens along x: the ball's centre lies r sin 30 = 0.25 mm
    # downhill (+x) of its contact, where the plate is 0.025 mm thicker (k_b ~ t^2: +18 %).
    from dataclasses import replace

    tr = flat_truth(0.32)
    x, _ = tr.grid.axes()
    outer = np.broadcast_to(-np.tan(np.radians(30.0)) * x[None, :], tr.grid.shape).copy()
    inner = outer - np.clip(0.3 + 0.1 * x[None, :], 0.05, None)
    wp = rigid(Workpiece(replace(tr, outer_z_mm=outer, inner_z_mm=inner)))
    n = np.array([np.sin(np.radians(30.0)), 0.0, np.cos(np.radians(30.0))])
    contact = np.array([0.0, 0.0, 0.0])
    f = wp.probe(contact + (0.5 - 0.01) * n, 0.5)  # 10 um into the surface along n
    assert np.linalg.norm(f) == pytest.approx(wp.local_k_b(contact[:2]) * 0.01, rel=0.05)
    assert wp.local_k_b(contact[:2] + 0.25) > 1.1 * wp.local_k_b(contact[:2])


def test_a_probe_tears_the_membrane_only_by_stretching_it_across_the_groove() -> None:
    # Milled 20 um past the inner boundary with a 0.5 mm burr: through (top within 20 um of
    # it) where the ball is 40 um above its lowest point, a chord 2 sqrt(2 r h - h^2) = 0.39
    # mm. The membrane spanning it reaches the failure strain (14.4 %) once the flap is
    # pushed 0.556 x 0.39 = 0.22 mm in; a hard push short of that stretches it ~3 % at most.
    wp = rigid(Workpiece(flat_truth(0.32)))
    mill_circle(wp, 2.5, 0.34)
    xy = np.array([-1.6, 0.0])
    assert wp.support_loss(xy) > 0.95
    assert wp.membrane_span_mm(xy) == pytest.approx(0.39, abs=0.03)
    assert Workpiece(flat_truth(0.32)).membrane_span_mm(xy) == float("inf")  # no groove
    f = wp.probe(np.array([-1.6, 0.0, 0.5 - 0.1]), 0.5)  # 100 um into the loose flap
    assert np.linalg.norm(f) > 1.0
    assert wp.evaluate(circle(2.5)).outcome == "success" and wp.probe_damage_events == 0
    wp.probe(np.array([-1.6, 0.0, 0.5 - 0.25]), 0.5)  # 250 um: past the failure strain
    assert wp.evaluate(circle(2.5)).outcome == "membrane_damage" and wp.probe_damage_events == 1
    intact = rigid(Workpiece(flat_truth(0.32)))
    intact.probe(np.array([-1.6, 0.0, 0.5 - 0.25]), 0.5)  # no groove: nothing spans a gap
    assert intact.probe_damage_events == 0


# ---------------------------------------------------------------- specimens


@pytest.mark.parametrize("kind", ["egg", "cochlea"])
def test_specimens_are_reproducible_and_plausible(kind: str) -> None:
    a = make_specimen(kind, 7)  # type: ignore[arg-type]
    b = make_specimen(kind, 7)  # type: ignore[arg-type]
    c = make_specimen(kind, 8)  # type: ignore[arg-type]
    assert np.array_equal(a.outer_z_mm, b.outer_z_mm) and np.array_equal(a.albedo, b.albedo)
    assert np.array_equal(a.pose.matrix, b.pose.matrix)
    assert not np.array_equal(a.thickness_mm, c.thickness_mm)
    assert a.grid.cell_mm <= 0.02
    t = a.thickness_mm
    if kind == "egg":
        assert a.grid.nx * a.grid.cell_mm >= 14.0
        assert t.min() > 0.25 and t.max() < 0.5
    else:
        assert t.min() >= 0.3 - 1e-9 and t.max() <= 1.0 + 1e-9
    # the holder keeps the structure's outward z near {R}'s up, within a few degrees
    z_r = a.pose.matrix[:3, 2]
    assert np.degrees(np.arccos(z_r[2])) < 10.0


def test_egg_thickness_distribution_follows_sun_2012() -> None:
    from biomill_hardware.specimens.egg import make_egg

    blunt = np.array([make_egg(s).notes["t_blunt_mm"] for s in range(40)])
    sharp = np.array([make_egg(s).notes["t_sharp_mm"] for s in range(40)])
    # 40 draws: standard error of the mean ~0.004 mm, of the std ~0.003 mm
    assert abs(blunt.mean() - 0.341) < 0.01 and abs(blunt.std() - 0.025) < 0.008
    assert abs(sharp.mean() - 0.367) < 0.01 and abs(sharp.std() - 0.023) < 0.008


@pytest.mark.skipif(not (SHARED / "templates").is_dir(), reason="shared maga2017 data absent")
def test_the_scans_plate_reads_the_label_maps_thickness_at_the_scans_resolution() -> None:
    """The skull of the 35 um label map, averaged into 141 um voxels (the individual scans'
    size), measured by the specimen's plate reconstruction over the default window's region:
    its vertical thickness against the label map's own (measured 2026-12-17: +26 um mean,
    high-pass ripple 2.1 um std; trilinear sampling read +47 um and 7.3 um)."""
    from scipy import ndimage

    from biomill_plugins.datasets import maga2017 as data
    from biomill_plugins.datasets.maga2017 import plate_heights

    lab = data.read_volume(
        SHARED / "templates" / "35_mic_23strain_mus_template_UCHAR-label.nii.gz", Specimen
    )
    axes = data.stereotaxic_axes(data.read_landmarks(SHARED / data.TEMPLATE_LANDMARKS, Specimen))
    skull = np.asarray(lab.data) == 1
    f = 4
    n = (np.array(skull.shape) // f) * f
    blocks = skull[: n[0], : n[1], : n[2]].reshape(n[0] // f, f, n[1] // f, f, n[2] // f, f)
    aff = lab.affine.copy()
    aff[:3, :3] = lab.affine[:3, :3] * f
    aff[:3, 3] = lab.affine[:3, 3] + lab.affine[:3, :3] @ np.full(3, (f - 1) / 2)
    coarse = data.Volume(Specimen, 100.0 * blocks.mean(axis=(1, 3, 5)), aff, SHARED)
    xs = np.arange(1.0, 4.0, 0.05)  # ML, around the window at ML 2.5, AP -2
    ys = np.arange(-3.5, -0.5, 0.05)
    outer, inner = plate_heights(coarse, axes, xs, ys)
    measured = outer - inner
    # the label map's own vertical runs, sampled every 5 um
    zs = np.arange(2.5, -3.5, -0.005)
    basis = np.column_stack([axes.ml, axes.ap, axes.dv])
    inv = np.linalg.inv(lab.affine)
    truth = np.empty_like(measured)
    for iy, y in enumerate(ys):
        pts = np.stack(np.meshgrid(xs, [y], zs, indexing="ij"), axis=-1).reshape(-1, 3)
        ijk = (axes.origin + pts @ basis.T) @ inv[:3, :3].T + inv[:3, 3]
        bone = ndimage.map_coordinates(skull, ijk.T, order=0).reshape(len(xs), len(zs))
        first = np.argmax(bone, axis=1)
        after = np.where(np.arange(len(zs)) >= first[:, None], ~bone, False)
        truth[iy] = np.argmax(after, axis=1) - first
    truth *= 0.005
    err = measured - truth
    assert np.isfinite(err).all()
    assert abs(float(np.median(err))) < 0.035
    ripple = measured - ndimage.gaussian_filter(measured, 3.0)  # finer than 0.15 mm
    assert float(np.std(ripple[5:-5, 5:-5])) < 0.004


@pytest.mark.skipif(not (SHARED / "targets").is_dir(), reason="shared maga2017 data absent")
def test_mouse_specimen_thickness_matches_the_readme() -> None:
    """The README's parietal median (Bregma-Lambda, 0.5-3 mm lateral) is 0.28 mm on the
    template, 5-95 % 0.21-0.35 mm. Individual scans are other animals of other strains, so we
    allow the scan's median within 0.06 mm of 0.28 (the 16 shared scans: 0.25-0.30) and
    require the 5-95 % range to overlap the template's."""
    from biomill_hardware.specimens.mouse import parietal_thickness

    tr = make_specimen("mouse", 0, targets_dir=SHARED, scan="C57BL6_J_")
    again = make_specimen("mouse", 0, targets_dir=SHARED, scan="C57BL6_J_")
    assert np.array_equal(tr.outer_z_mm, again.outer_z_mm)
    p = parietal_thickness(tr)
    med, p5, p95 = np.median(p), np.percentile(p, 5), np.percentile(p, 95)
    assert abs(med - 0.28) < 0.06
    assert p5 < 0.35 and p95 > 0.21
    # Bregma at the origin, dorsal up; sutures labelled
    assert np.allclose(tr.landmarks["13"], 0.0, atol=1e-9)
    names = tr.scheme.names
    counts = np.bincount(tr.labels.ravel(), minlength=len(names))
    for n in ("sagittal", "coronal", "parietal_left", "parietal_right"):
        assert counts[names.index(n)] > 100, n


def test_sim_stats_schema_and_plausible_figures() -> None:
    from biomill_hardware.stats import sim_stats

    d = sim_stats("cochlea", 2, 0)
    assert set(d) >= {
        "thickness_mm",
        "k_b",
        "kt_over_kb",
        "ft_noise_n",
        "depth_error_mm",
        "stereo_reprojection_px",
        "n",
    }
    assert set(d["thickness_mm"]) >= {"mean", "between_std", "within_std"}
    assert 0.3 <= d["thickness_mm"]["mean"] <= 1.0  # the promontory wall
    assert 0.0 < d["kt_over_kb"]["mean"] < 1.0  # support loss softens the response
    assert set(d["depth_error_mm"]) == {"0.06", "0.09", "0.12"}
    for e in d["depth_error_mm"].values():
        # the MuJoCo rig mills within a few tens of micrometres of the commanded depth
        assert abs(e["mean"]) <= e["rmse"] + 1e-9 and 0.0 < e["rmse"] < 0.05
