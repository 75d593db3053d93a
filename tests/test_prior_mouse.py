"""The maga2017 loaders and the mouse skull prior, built from the shared CT data."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial import cKDTree

from biomill_core.errors import InputError
from biomill_core.frames import Pri, Specimen
from biomill_core.geometry import Directions, Points
from biomill_core.interfaces import PriorSource
from biomill_core.paths import maga2017_dir
from biomill_core.registry import Registry
from biomill_core.values import Anatomy, Landmarks, TriangleMesh
from biomill_plugins.datasets import maga2017 as mg
from biomill_plugins.priors import mouse_atlas as ma
from biomill_plugins.priors import population as pop

try:
    DATA = maga2017_dir()
except InputError:  # pragma: no cover - the shared data is part of this workplace
    DATA = None
needs_data = pytest.mark.skipif(DATA is None, reason="maga2017 data not found")


def _data() -> Path:
    assert DATA is not None
    return DATA


# ---------------------------------------------------------------- loaders


@needs_data
def test_template_landmarks_bregma_lambda_on_dorsal_midline() -> None:
    lm = mg.read_landmarks(_data() / mg.TEMPLATE_LANDMARKS, Pri)
    assert len(lm.names) == 45 and lm.names[12] == mg.BREGMA and lm.names[15] == mg.LAMBDA
    assert "23" not in lm.names and "51" in lm.names  # labels, not positions, name them
    b, la = lm[mg.BREGMA], lm[mg.LAMBDA]
    assert np.linalg.norm(b - la) == pytest.approx(4.23, abs=0.05)
    mid_x = np.mean([(lm[left][0] + lm[r][0]) / 2 for left, r in mg.BILATERAL_PAIRS])
    assert abs(b[0] - mid_x) < 0.2 and abs(la[0] - mid_x) < 0.2
    # dorsal: above the lateral vault landmarks, and Bregma anterior of Lambda (RAS: +y)
    assert min(b[2], la[2]) > max(lm["15"][2], lm["17"][2], lm["12"][2], lm["14"][2])
    assert b[1] > la[1]


@needs_data
def test_stereotaxic_axes_are_orthonormal_and_flat_skull() -> None:
    lm = mg.read_landmarks(_data() / mg.TEMPLATE_LANDMARKS, Pri)
    axes = mg.stereotaxic_axes(lm)
    basis = np.column_stack([axes.ml, axes.ap, axes.dv])  # right, anterior, dorsal
    np.testing.assert_allclose(basis.T @ basis, np.eye(3), atol=1e-12)
    assert np.linalg.det(basis) > 0  # right-handed, like RAS
    assert axes.ap[1] > 0.9 and axes.ml[0] > 0.99 and axes.dv[2] > 0.9  # RAS atlas
    c = axes.coordinates(Points(Pri, np.array([lm[mg.BREGMA], lm[mg.LAMBDA]])))
    np.testing.assert_allclose(c[0], 0.0, atol=1e-12)
    assert c[1, 0] == pytest.approx(-4.23, abs=0.05) and abs(c[1, 2]) < 1e-9
    np.testing.assert_allclose(axes.point(1.0, -2.0).xyz[0], lm[mg.BREGMA] + axes.ap - 2 * axes.ml)


@needs_data
def test_list_targets_on_the_shared_data() -> None:
    records = mg.list_targets(_data())
    assert len(records) == 16
    assert [r.name for r in records] == sorted(r.name for r in records)
    assert "C57BL6_J_" in {r.name for r in records}
    for r in records:
        assert r.scan.is_file() and r.landmarks.is_file()
        assert r.landmarks.name == f"{r.name}.mrk.json"


@needs_data
def test_target_landmarks_lie_on_bone_in_scan_coordinates() -> None:
    for rec in mg.list_targets(_data())[:4]:
        scan = mg.read_volume(rec.scan, Specimen)
        lm = mg.read_landmarks(rec.landmarks, Specimen)
        assert scan.data.dtype == np.uint8 and len(lm.names) == 45
        bone = scan.to_world(np.argwhere(scan.data >= mg.BONE_THRESHOLD))
        tree = cKDTree(bone.xyz)
        d, _ = tree.query(lm.points.xyz)
        assert np.median(d) < 0.12, rec.name  # README: 0.07-0.09 mm
        lps = lm.points.xyz * [-1.0, -1.0, 1.0]  # forgetting LPS -> RAS puts them off the skull
        assert np.median(tree.query(lps)[0]) > 1.0
        bl = np.linalg.norm(lm[mg.BREGMA] - lm[mg.LAMBDA])
        assert 3.0 < bl < 5.0  # README: 4.1 +/- 0.4 mm across strains


def test_list_targets_says_what_is_missing(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        mg.list_targets(tmp_path / "nowhere")
    with pytest.raises(InputError, match=r"targets.*is missing.*target_landmarks/NAME\.mrk\.json"):
        mg.list_targets(tmp_path)
    (tmp_path / "targets").mkdir()
    (tmp_path / "target_landmarks").mkdir()
    with pytest.raises(InputError, match=r"no \*\.nii\.gz scans"):
        mg.list_targets(tmp_path)
    (tmp_path / "targets" / "A.nii.gz").write_bytes(b"")
    (tmp_path / "targets" / "B.nii.gz").write_bytes(b"")
    (tmp_path / "target_landmarks" / "A.mrk.json").write_text("{}")
    with pytest.raises(InputError, match=r"1 scan\(s\).*missing B\.mrk\.json"):
        mg.list_targets(tmp_path)
    (tmp_path / "target_landmarks" / "B.mrk.json").write_text("{}")
    assert [r.name for r in mg.list_targets(tmp_path)] == ["A", "B"]


def test_readers_refuse_bad_files(tmp_path: Path) -> None:
    bad = tmp_path / "x.mrk.json"
    bad.write_text(json.dumps({"markups": []}))
    with pytest.raises(InputError, match="controlPoints"):
        mg.read_landmarks(bad, Pri)
    bad.write_text("not json")
    with pytest.raises(InputError, match="JSON"):
        mg.read_landmarks(bad, Pri)
    point = {"label": "1", "position": [1.0, 2.0, 3.0]}
    bad.write_text(json.dumps({"markups": [{"coordinateSystem": "IJK", "controlPoints": [point]}]}))
    with pytest.raises(InputError, match="LPS or RAS"):
        mg.read_landmarks(bad, Pri)
    bad.write_text(json.dumps({"markups": [{"controlPoints": [point]}]}))
    np.testing.assert_allclose(mg.read_landmarks(bad, Pri)["1"], [-1.0, -2.0, 3.0])  # LPS
    nii = tmp_path / "scan.nii.gz"
    nii.write_bytes(b"\x1f\x8b garbage")
    with pytest.raises(InputError, match="NIfTI"):
        mg.read_volume(nii, Specimen)
    with pytest.raises(InputError, match="not found"):
        mg.read_volume(tmp_path / "absent.nii.gz", Specimen)


# ---------------------------------------------------------------- D on a known slab


@pytest.mark.parametrize("tilt_deg", [10.0, 25.0, 40.0])
@pytest.mark.parametrize("thick_mm", [0.2, 0.3, 0.45])
def test_thickness_is_sub_voxel_on_a_tilted_slab(tilt_deg: float, thick_mm: float) -> None:
    vs, n = 0.035, 100
    affine = np.diag([vs, vs, vs, 1.0])
    grid = np.stack(np.meshgrid(*[np.arange(n) * vs] * 3, indexing="ij"), axis=-1)
    t = np.radians(tilt_deg)
    normal = np.array([np.sin(t), 0.3 * np.sin(t), np.cos(t)])
    normal /= np.linalg.norm(normal)
    centre = np.array([1.75, 1.75, 2.4])
    height = (grid - centre) @ normal
    solid = (height <= 0).astype(np.float32)
    cavity = (height <= -thick_mm).astype(np.float32)
    u = np.cross(normal, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    ab = np.random.default_rng(0).uniform(-0.7, 0.7, (200, 2))
    pts = centre + ab[:, :1] * u + ab[:, 1:] * v
    got = ma.thickness_along_normals(solid, cavity, affine, pts, np.tile(normal, (200, 1)))
    assert abs(np.mean(got) - thick_mm) < 0.005
    assert np.max(np.abs(got - thick_mm)) < 0.03  # under one 35 um voxel


# ---------------------------------------------------------------- the prior, built once


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Anatomy, dict[str, Any]]]:
    if DATA is None:
        pytest.skip("maga2017 data not found")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("BIOMILL_CACHE", str(tmp_path_factory.mktemp("cache")))
        t0 = time.perf_counter()
        anatomy, summary = ma.build(DATA)
        summary["test_build_s"] = time.perf_counter() - t0
        yield anatomy, summary


def test_build_meets_the_done_when_figures(built: tuple[Anatomy, dict[str, Any]]) -> None:
    anatomy, s = built
    assert s["built"] is True and s["test_build_s"] < 120.0
    assert 10_000 <= s["vertices"] <= 100_000 and s["vertices"] == len(anatomy.surface)
    assert 0.24 <= s["thickness_mm"]["median"] <= 0.32
    assert s["thickness_mm"]["p5"] < s["thickness_mm"]["median"] < s["thickness_mm"]["p95"]
    assert s["thickness_mm"]["vertices"] > 1000
    assert s["bregma_lambda_mm"] == pytest.approx(4.23, abs=0.05)
    assert set(s["labels"]) == set(ma.SCHEME.names)
    assert all(c > 0 for c in s["labels"].values()), s["labels"]
    json.dumps(s)  # JSON-ready


def test_surface_is_the_outer_dorsal_vault(built: tuple[Anatomy, dict[str, Any]]) -> None:
    anatomy, _ = built
    mesh = anatomy.surface
    assert mesh.frame is Pri and anatomy.landmarks.names[12] == mg.BREGMA
    np.testing.assert_allclose(np.linalg.norm(mesh.normals.uvw, axis=1), 1.0, atol=1e-9)
    axes = mg.stereotaxic_axes(anatomy.landmarks)
    assert np.all(mesh.normals.uvw @ axes.dv > 0.0)  # outward is dorsal on the vault's top
    # face winding agrees with the vertex normals (outward)
    tri = mesh.vertices.xyz[mesh.faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.mean(np.sum(fn * mesh.normals.uvw[mesh.faces[:, 0]], axis=1) > 0) > 0.99
    # Bregma and Lambda lie on S (the landmarks were placed on the bone surface)
    d, _ = cKDTree(mesh.vertices.xyz).query([anatomy.landmarks[k] for k in ("13", "16")])
    assert np.all(d < 0.1)
    c = axes.coordinates(mesh.vertices)
    assert c[:, 0].min() < -7.0 and c[:, 0].max() > 6.1  # from behind 19 to past 51
    assert np.min(anatomy.thickness_mm[ma.parietal_mask(anatomy)]) > 0.0


def test_labels_follow_the_landmarks(built: tuple[Anatomy, dict[str, Any]]) -> None:
    anatomy, _ = built
    axes = mg.stereotaxic_axes(anatomy.landmarks)
    c = axes.coordinates(anatomy.surface.vertices)
    ap, ml = c[:, 0], c[:, 1]

    def of(name: str) -> np.ndarray[Any, Any]:
        mask: np.ndarray[Any, Any] = anatomy.labels == ma.SCHEME.index(name)
        return mask

    assert ap[of("frontal_left")].mean() > 0 > ap[of("parietal_left")].mean()
    assert ap[of("parietal_right")].mean() > ap[of("interparietal")].mean()
    assert np.all(ml[of("frontal_left")] < 0) and np.all(ml[of("frontal_right")] > 0)
    assert np.all(ml[of("parietal_left")] < 0) and np.all(ml[of("parietal_right")] > 0)
    assert np.all(np.abs(ml[of("sagittal")]) < 0.3)
    coronal_mid = of("coronal") & (np.abs(ml) < 0.5)
    assert coronal_mid.any() and np.all(np.abs(ap[coronal_mid]) < 0.3)  # through Bregma
    lam_ap = axes.coordinates(Points(Pri, anatomy.landmarks[mg.LAMBDA][None, :]))[0, 0]
    lambdoid_mid = of("lambdoid") & (np.abs(ml) < 0.5)
    assert lambdoid_mid.any() and np.all(np.abs(ap[lambdoid_mid] - lam_ap) < 0.3)
    # a suture band is about SUTURE_WIDTH_MM wide across the midline
    sag_width = np.ptp(ml[of("sagittal") & (ap < -1) & (ap > -3)])
    assert 0.15 < sag_width <= ma.SUTURE_WIDTH_MM + 0.3


def test_cache_is_read_back_and_the_component_loads(
    built: tuple[Anatomy, dict[str, Any]], monkeypatch: pytest.MonkeyPatch
) -> None:
    anatomy, s = built
    monkeypatch.setenv("BIOMILL_CACHE", str(Path(s["cache"]).parents[1]))
    again, s2 = ma.build(_data())
    assert s2["built"] is False and s2["cache"] == s["cache"]
    np.testing.assert_array_equal(again.surface.vertices.xyz, anatomy.surface.vertices.xyz)
    np.testing.assert_array_equal(again.labels, anatomy.labels)
    assert again.scheme == anatomy.scheme and again.landmarks.names == anatomy.landmarks.names
    registry = Registry.load([ma], entry_points=False)
    source = registry.get(PriorSource, "mouse_atlas")
    loaded = source.load()
    np.testing.assert_array_equal(loaded.thickness_mm, anatomy.thickness_mm)
    assert ma.build_summary(loaded)["labels"] == s["labels"]


def test_surface_point_places_by_ap_ml(built: tuple[Anatomy, dict[str, Any]]) -> None:
    anatomy, _ = built
    p, n = ma.surface_point(anatomy, 0.0, 0.0)
    assert np.linalg.norm(p.xyz[0] - anatomy.landmarks[mg.BREGMA]) < 0.1
    axes = mg.stereotaxic_axes(anatomy.landmarks)
    p, n = ma.surface_point(anatomy, -2.0, 2.5)
    c = axes.coordinates(p)[0]
    assert c[0] == pytest.approx(-2.0) and c[1] == pytest.approx(2.5) and -1.0 < c[2] < 1.0
    assert n.uvw[0] @ axes.ml > 0.05 and n.uvw[0] @ axes.dv > 0.5  # tilted towards the right
    with pytest.raises(InputError, match="outside"):
        ma.surface_point(anatomy, 0.0, 20.0)


# ---------------------------------------------------------------- a population's range

POPULATION_SCAN = "CAST_EIJ_"


@needs_data
def test_scan_thickness_reads_the_plate_under_each_vertex() -> None:
    # Unit: the vertex. A prior whose landmarks are the scan's own: the spline is the
    # identity (to its smoothing), so each vertex reads the scan's plate where it stands,
    # the vertical thickness times n_z of the outer surface there.
    rec = {r.name: r for r in mg.list_targets(_data())}[POPULATION_SCAN]
    lm = mg.read_landmarks(rec.landmarks, Pri)
    axes = mg.stereotaxic_axes(lm)
    lam_ap = axes.coordinates(Points(Pri, lm[mg.LAMBDA][None, :]))[0, 0]
    step = mg.VAULT_RAY_STEP_MM
    aps = lam_ap - 2.0 + step * np.array([30, 50, 70])  # nodes of the module's ray grid
    mls = -mg.VAULT_HALF_ML_MM + step * np.array([50, 100, 150])  # ML -2.5, 0, 2.5
    st = np.array([(a, m) for a in aps for m in mls])
    verts = np.array([axes.point(a, m, 0.0).xyz[0] for a, m in st])
    anatomy = Anatomy(
        name="probe_points",
        surface=TriangleMesh(
            Points(Pri, verts),
            np.array([[0, 1, 3]]),
            Directions(Pri, np.tile(axes.dv, (len(verts), 1))),
        ),
        thickness_mm=np.full(len(verts), 0.3),
        labels=np.zeros(len(verts), dtype=np.int64),
        scheme=ma.SCHEME,
        landmarks=lm,
    )
    got = pop.scan_thickness(anatomy, rec.scan, rec.landmarks)
    # each point's 3 x 3 rays, all read in one call (the volume's filtering is the cost)
    offsets = step * np.array([-1, 0, 1])
    xs, ys = (mls[:, None] + offsets).ravel(), (aps[:, None] + offsets).ravel()
    outer, inner = mg.plate_heights(mg.read_volume(rec.scan, Pri), axes, xs, ys)
    for k, value in enumerate(got):
        rows, cols = slice(3 * (k // 3), 3 * (k // 3) + 3), slice(3 * (k % 3), 3 * (k % 3) + 3)
        zy, zx = np.gradient(outer[rows, cols], step)
        expect = (outer - inner)[rows, cols][1, 1] / np.sqrt(1.0 + zx[1, 1] ** 2 + zy[1, 1] ** 2)
        assert 0.1 < expect < 0.6
        assert value == pytest.approx(expect, abs=0.005), st[k]


@needs_data
def test_a_population_widens_d_into_a_range(
    built: tuple[Anatomy, dict[str, Any]], monkeypatch: pytest.MonkeyPatch
) -> None:
    # Unit: the vertex. D becomes the smaller of the atlas's and the scan's, thickness_max
    # the larger; where the scan read nothing (off its vault) the atlas's D stays both.
    anatomy, s = built
    monkeypatch.setenv("BIOMILL_CACHE", str(Path(s["cache"]).parents[1]))
    ranged = ma.MouseAtlasPrior(ma.MouseAtlasConfig(population=(POPULATION_SCAN,))).load()
    row = pop.population_thickness(anatomy, _data(), (POPULATION_SCAN,))[0]  # the cache's
    ok = np.isfinite(row)
    par = ma.parietal_mask(anatomy)
    assert ok[par].mean() > 0.95  # the parietal vault lies within the rays read
    assert 0.15 < float(np.median(row[par])) < 0.45
    d = anatomy.thickness_mm
    assert ranged.thickness_max_mm is not None
    np.testing.assert_array_equal(ranged.thickness_mm, np.where(ok, np.minimum(d, row), d))
    np.testing.assert_array_equal(ranged.thickness_max_mm, np.where(ok, np.maximum(d, row), d))
    assert np.any(ranged.thickness_mm[par] < d[par]) and np.any(ranged.thickness_max_mm > d)
    # population_cap "atlas": the population only lowers D; the largest stays the atlas's
    lowered = ma.MouseAtlasPrior(
        ma.MouseAtlasConfig(population=(POPULATION_SCAN,), population_cap="atlas")
    ).load()
    np.testing.assert_array_equal(lowered.thickness_mm, ranged.thickness_mm)
    np.testing.assert_array_equal(lowered.thickness_max_mm, d)
    with pytest.raises(InputError, match=r"not in .*valid: .*CAST_EIJ_"):
        pop.population_thickness(anatomy, _data(), ("NO_SUCH_STRAIN",))


def test_thickness_range_takes_the_atlas_where_the_population_read_nothing() -> None:
    verts = np.eye(3)
    anatomy = Anatomy(
        name="three",
        surface=TriangleMesh(Points(Pri, verts), np.array([[0, 1, 2]]), Directions(Pri, verts)),
        thickness_mm=np.array([0.3, 0.3, 0.3]),
        labels=np.zeros(3, dtype=np.int64),
        scheme=ma.SCHEME,
        landmarks=Landmarks(("13",), Points(Pri, verts[:1])),
    )
    rows = np.array([[0.2, np.nan, np.nan], [0.4, 0.35, np.nan]])
    lo, hi = pop.thickness_range(anatomy, rows)
    np.testing.assert_array_equal(lo, [0.2, 0.3, 0.3])
    np.testing.assert_array_equal(hi, [0.4, 0.35, 0.3])
