"""Prior-to-target registrars (semantic_icp, geometric_icp) and their accuracy metrics."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from biomill_core.arrays import FloatArray
from biomill_core.errors import InputError, RegistrationFailed
from biomill_core.frames import Mi, Pri
from biomill_core.geometry import Directions, Points, Transform
from biomill_core.interfaces import Registrar
from biomill_core.paths import maga2017_dir
from biomill_core.registry import Registry
from biomill_core.values import Anatomy, LabelledPointCloud, SurfaceMap
from biomill_plugins.datasets.maga2017 import BREGMA, LAMBDA, stereotaxic_axes
from biomill_plugins.priors import mouse_atlas as ma
from biomill_plugins.registration import accuracy, registrars

try:
    DATA: Path | None = maga2017_dir()
except InputError:  # pragma: no cover - the shared data is part of this workplace
    DATA = None
needs_data = pytest.mark.skipif(DATA is None, reason="maga2017 data not found")

# A known pose: 7 deg about a tilted axis and 2.4 mm, as a small misplacement of the skull.
TRUE = Transform.from_rt(
    Pri, Mi, Rotation.from_rotvec(np.radians(7.0) * np.array([0.3, -0.5, 0.81]) / 0.996),
    [1.5, -1.2, 1.4],
)  # fmt: skip


@pytest.fixture(scope="module")
def anatomy() -> Anatomy:
    if DATA is None:
        pytest.skip("maga2017 data not found")
    return ma.build(DATA)[0]


def dorsal_patch(
    anatomy: Anatomy, radius_mm: float = 4.0, seed: int = 0, noise_mm: float = 0.01
) -> LabelledPointCloud[Mi]:
    """The prior moved by ``TRUE``, cropped to a disc of the dorsal plane around the
    Bregma-Lambda midpoint as a microscope sees it, half the vertices, noise along n."""
    rng = np.random.default_rng(seed)
    axes = stereotaxic_axes(anatomy.landmarks)
    c = axes.coordinates(anatomy.surface.vertices)
    mid = 0.5 * axes.coordinates(Points(Pri, anatomy.landmarks[LAMBDA][None, :]))[0, :2]
    keep = np.linalg.norm(c[:, :2] - mid, axis=1) <= radius_mm
    keep &= rng.random(len(keep)) < 0.5  # other points than the prior's own grid picks
    surf = SurfaceMap(
        Points(Pri, anatomy.surface.vertices.xyz[keep]),
        Directions(Pri, anatomy.surface.normals.uvw[keep]),
    ).transformed(TRUE)
    xyz = surf.points.xyz + rng.normal(0, noise_mm, size=len(surf))[:, None] * surf.normals.uvw
    return LabelledPointCloud(
        SurfaceMap(Points(Mi, xyz), surf.normals), anatomy.labels[keep], anatomy.scheme
    )


def errors(anatomy: Anatomy, t: Transform[Pri, Mi]) -> tuple[float, float]:
    b, la = anatomy.landmarks[BREGMA], anatomy.landmarks[LAMBDA]
    true_b = TRUE.apply(Points(Pri, b[None, :])).xyz[0]
    e_b = accuracy.point_error_mm(t.matrix, b, true_b)
    e_a = accuracy.vector_error_deg(t.matrix, la - b, TRUE.matrix[:3, :3] @ (la - b))
    return e_b, e_a


# ---------------------------------------------------------------- registrars


def test_both_registrars_are_registered_with_defaults() -> None:
    reg = Registry.load(extra_plugins=[registrars], entry_points=False)
    assert {"semantic_icp", "geometric_icp"} <= set(reg.names(Registrar))
    assert isinstance(reg.get(Registrar, "semantic_icp"), registrars.SemanticIcp)
    assert isinstance(reg.get(Registrar, "geometric_icp"), registrars.GeometricIcp)


@needs_data
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_semantic_icp_recovers_a_known_pose_tightly(anatomy: Anatomy, seed: int) -> None:
    target = dorsal_patch(anatomy, seed=seed)
    res = registrars.SemanticIcp(registrars.SemanticIcpConfig()).register(anatomy, target)
    e_b, e_a = errors(anatomy, res.transform)
    # Seeds 0 and 2 land within 0.007 mm; seed 1 stalls 0.086 mm off (point-to-point ICP on
    # sampled surfaces has fixed points near the optimum). On a freshly built cache (CI) one
    # seed stalled at 0.04 mm / 1.19 deg: the bounds cover all seen, within the paper's mean.
    assert e_b < 0.1 and e_a < 1.4, (e_b, e_a)
    assert res.fitness > 0.95 and res.inlier_rmse_mm < 0.05
    assert res.transform.source is Pri and res.transform.target is Mi
    # Pairs index the caller's arrays (prior vertex, target point) and share a class.
    pi, qi = res.correspondences[:, 0], res.correspondences[:, 1]
    assert len(pi) > 1000 and pi.max() < len(anatomy.surface) and qi.max() < len(target.labels)
    assert np.array_equal(anatomy.labels[pi], target.labels[qi])
    moved = res.transform.apply(Points(Pri, anatomy.surface.vertices.xyz[pi])).xyz
    assert np.median(np.linalg.norm(moved - target.surface.points.xyz[qi], axis=1)) < 0.06


def shorter_skull(anatomy: Anatomy, factor: float) -> tuple[LabelledPointCloud[Mi], FloatArray]:
    """The dorsal patch of a skull whose Bregma-Lambda is ``factor`` of the prior's: the prior
    stretched along its AP axis about Bregma (a population prior against an individual), then
    moved by ``TRUE``; also the true Bregma-Lambda vector in {Mi}."""
    axes = stereotaxic_axes(anatomy.landmarks)
    b = anatomy.landmarks[BREGMA]
    stretch = np.eye(3) + (factor - 1.0) * np.outer(axes.ap, axes.ap)
    xyz = b + (anatomy.surface.vertices.xyz - b) @ stretch.T
    normals = anatomy.surface.normals.uvw @ np.linalg.inv(stretch)  # normals: inverse transpose
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    c = axes.coordinates(Points(Pri, xyz))
    keep = np.hypot(c[:, 0] + 0.5 * factor * 4.2, c[:, 1]) <= 4.5
    keep &= np.random.default_rng(7).random(len(keep)) < 0.5
    surf = SurfaceMap(Points(Pri, xyz[keep]), Directions(Pri, normals[keep])).transformed(TRUE)
    target = LabelledPointCloud(surf, anatomy.labels[keep], anatomy.scheme)
    bl = TRUE.matrix[:3, :3] @ (stretch @ (anatomy.landmarks[LAMBDA] - b))
    return target, bl


@needs_data
def test_anchored_fit_finds_bregma_on_a_shorter_skull(anatomy: Anatomy) -> None:
    # A skull 15 % shorter than the prior (A_J_ and CAST_EIJ_ are 20-23 % shorter): no rigid
    # motion matches both sutures. Anchored at Bregma and Lambda, Bregma lands where it is
    # (measured 0.018 mm, 0.94 deg) and the prior's Bregma->Lambda vector along the true one
    # within the paper's mean; the whole-view fit of the same target misses Bregma by about
    # half the length difference (0.44 mm, 0.64 deg).
    target, bl = shorter_skull(anatomy, 0.85)
    b, la = anatomy.landmarks[BREGMA], anatomy.landmarks[LAMBDA]
    true_b = TRUE.apply(Points(Pri, b[None, :])).xyz[0]
    out = {}
    for name, anchors in (("anchored", ("13", "16")), ("whole", ())):
        cfg = registrars.SemanticIcpConfig(anchors=anchors)
        m = registrars.SemanticIcp(cfg).register(anatomy, target).transform.matrix
        out[name] = (
            accuracy.point_error_mm(m, b, true_b),
            accuracy.vector_error_deg(m, la - b, bl),
        )
    assert out["anchored"][0] < 0.08 and out["anchored"][1] < 1.4, out
    assert out["whole"][0] > 2 * out["anchored"][0] and out["whole"][0] > 0.15, out


@needs_data
def test_unknown_anchors_are_refused(anatomy: Anatomy) -> None:
    with pytest.raises(InputError, match="unknown landmark 'nope'"):
        cfg = registrars.SemanticIcpConfig(anchors=("nope",))
        registrars.SemanticIcp(cfg).register(anatomy, dorsal_patch(anatomy))


def test_rotation_between_turns_one_direction_onto_another() -> None:
    rng = np.random.default_rng(3)
    for _ in range(5):
        u, v = rng.normal(size=3), rng.normal(size=3)
        r = registrars._rotation_between(u, v)
        np.testing.assert_allclose(r @ (u / np.linalg.norm(u)), v / np.linalg.norm(v), atol=1e-9)
        # The least rotation leaves the common normal alone.
        n = np.cross(u, v)
        np.testing.assert_allclose(r @ n, n, atol=1e-9)
    np.testing.assert_allclose(registrars._rotation_between(u, 2 * u), np.eye(3), atol=1e-12)


@needs_data
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_geometric_icp_recovers_a_known_pose(anatomy: Anatomy, seed: int) -> None:
    res = registrars.GeometricIcp(registrars.GeometricIcpConfig()).register(
        anatomy, dorsal_patch(anatomy, seed=seed)
    )
    e_b, e_a = errors(anatomy, res.transform)
    assert e_b < 0.1 and e_a < 1.0, (e_b, e_a)
    assert res.fitness > 0.95 and res.correspondences.shape[1] == 2


def turned_about_dorsal_axis(anatomy: Anatomy) -> FloatArray:
    """T_{Mi->Pri} of ``TRUE`` followed by a half turn of the prior about its dorsal axis
    through the Bregma-Lambda midpoint: the front-back flip a single RANSAC run can give."""
    axes = stereotaxic_axes(anatomy.landmarks)
    mid = 0.5 * (anatomy.landmarks[BREGMA] + anatomy.landmarks[LAMBDA])
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_rotvec(np.pi * axes.dv).as_matrix()
    turn[:3, 3] = mid - turn[:3, :3] @ mid
    out: FloatArray = turn @ TRUE.inverse().matrix
    return out


@needs_data
def test_geometric_icp_keeps_the_right_pose_among_flipped_hypotheses(
    anatomy: Anatomy, monkeypatch: pytest.MonkeyPatch
) -> None:
    # RANSAC is replaced by two flipped hypotheses and a slightly-off right one, in that
    # order: the refined right one must win, wherever it comes in the list.
    flipped = turned_about_dorsal_axis(anatomy)
    near = TRUE.inverse().matrix.copy()
    near[:3, 3] += [0.1, -0.1, 0.05]
    seen: list[int] = []

    def hypotheses(self: Any, *args: Any) -> list[FloatArray]:
        seen.append(self.config.hypotheses)
        return [flipped, flipped.copy(), near]

    monkeypatch.setattr(registrars.GeometricIcp, "_hypotheses", hypotheses)
    res = registrars.GeometricIcp(registrars.GeometricIcpConfig()).register(
        anatomy, dorsal_patch(anatomy, seed=4)
    )
    e_b, e_a = errors(anatomy, res.transform)
    assert e_b < 0.1 and e_a < 1.0, (e_b, e_a)
    assert seen == [registrars.GeometricIcpConfig().hypotheses]


@needs_data
def test_geometric_icp_ranks_hypotheses_by_inlier_rmse_above_the_fitness_bound(
    anatomy: Anatomy, monkeypatch: pytest.MonkeyPatch
) -> None:
    # On the rendered scans the flipped pose often explains *more* points within 0.3 mm but
    # with a larger RMSE; a hypothesis under min_fitness is never kept, however small its RMSE.
    class Refined:
        def __init__(self, m: FloatArray, fitness: float, rmse: float) -> None:
            self.transformation, self.fitness, self.inlier_rmse = m, fitness, rmse
            self.correspondence_set = np.array([[0, 0], [1, 1]])

    flipped, right = turned_about_dorsal_axis(anatomy), TRUE.inverse().matrix
    outcomes = {0: Refined(flipped, 0.95, 0.10), 1: Refined(right, 0.92, 0.07)}
    outcomes[2] = Refined(flipped, 0.30, 0.01)
    inits = [np.full((4, 4), float(k)) for k in outcomes]

    def refine(self: Any, init: FloatArray, src: Any, dst: Any) -> Refined:
        return outcomes[int(init[0, 0])]

    monkeypatch.setattr(registrars.GeometricIcp, "_hypotheses", lambda self, *a: inits)
    monkeypatch.setattr(registrars.GeometricIcp, "_refine", refine)
    res = registrars.GeometricIcp(registrars.GeometricIcpConfig()).register(
        anatomy, dorsal_patch(anatomy)
    )
    np.testing.assert_allclose(res.transform.matrix, TRUE.matrix, atol=1e-9)
    assert (res.fitness, res.inlier_rmse_mm) == (0.92, 0.07)
    # Every hypothesis under the bound: the registrar refuses rather than return one.
    outcomes[0].fitness = outcomes[1].fitness = 0.4
    with pytest.raises(RegistrationFailed, match="min_fitness"):
        registrars.GeometricIcp(registrars.GeometricIcpConfig()).register(
            anatomy, dorsal_patch(anatomy)
        )


@needs_data
@pytest.mark.parametrize("kind", ["semantic", "geometric"])
def test_registration_is_deterministic_given_a_seed(anatomy: Anatomy, kind: str) -> None:
    target = dorsal_patch(anatomy, seed=3)
    reg: Registrar = (
        registrars.SemanticIcp(registrars.SemanticIcpConfig(seed=5))
        if kind == "semantic"
        else registrars.GeometricIcp(registrars.GeometricIcpConfig(seed=5))
    )
    a, b = reg.register(anatomy, target), reg.register(anatomy, target)
    # Open3D's threaded ICP sums in a varying order: equal to rounding, not bit for bit.
    np.testing.assert_allclose(a.transform.matrix, b.transform.matrix, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(a.correspondences, b.correspondences)


@needs_data
def test_too_few_labelled_classes_raise(anatomy: Anatomy) -> None:
    target = dorsal_patch(anatomy)
    only = np.where(np.isin(target.labels, [0, 6]), target.labels, 0)  # one bone left
    one_class = LabelledPointCloud(target.surface, only, target.scheme)
    with pytest.raises(RegistrationFailed, match="min_classes"):
        registrars.SemanticIcp(registrars.SemanticIcpConfig()).register(anatomy, one_class)


@needs_data
def test_a_target_that_is_not_the_anatomy_raises(anatomy: Anatomy) -> None:
    rng = np.random.default_rng(1)
    n = 4000
    noise = LabelledPointCloud(
        SurfaceMap(Points(Mi, rng.uniform(-4, 4, (n, 3))), Directions(Mi, rng.normal(size=(n, 3)))),
        rng.integers(0, len(anatomy.scheme), n),
        anatomy.scheme,
    )
    for reg in (
        registrars.SemanticIcp(registrars.SemanticIcpConfig(min_fitness=0.8)),
        registrars.GeometricIcp(registrars.GeometricIcpConfig(min_fitness=0.8)),
    ):
        with pytest.raises(RegistrationFailed):
            reg.register(anatomy, noise)


@needs_data
def test_small_targets_and_bounds_raise(anatomy: Anatomy) -> None:
    target = dorsal_patch(anatomy, radius_mm=0.4)
    with pytest.raises(RegistrationFailed, match="min_points"):
        registrars.GeometricIcp(registrars.GeometricIcpConfig()).register(anatomy, target)
    full = dorsal_patch(anatomy)
    with pytest.raises(RegistrationFailed, match="min_fitness"):
        strict = registrars.SemanticIcpConfig(min_fitness=1.01)
        registrars.SemanticIcp(strict).register(anatomy, full)


@needs_data
def test_a_different_label_scheme_is_refused(anatomy: Anatomy) -> None:
    from biomill_core.values import LabelScheme

    target = dorsal_patch(anatomy)
    other = LabelledPointCloud(
        target.surface, np.zeros(len(target.labels), dtype=np.int64), LabelScheme(("background",))
    )
    with pytest.raises(InputError, match="classes"):
        registrars.SemanticIcp(registrars.SemanticIcpConfig()).register(anatomy, other)


def test_bad_configs_are_refused() -> None:
    with pytest.raises(InputError, match="voxel_mm"):
        registrars.GeometricIcp(registrars.GeometricIcpConfig(voxel_mm=0.0))
    with pytest.raises(InputError, match="hypotheses"):
        registrars.GeometricIcp(registrars.GeometricIcpConfig(hypotheses=0))
    with pytest.raises(InputError, match="method"):
        registrars.SemanticIcp(registrars.SemanticIcpConfig(method="plane"))  # type: ignore[arg-type]


def test_voxel_pick_keeps_one_real_point_per_cell() -> None:
    xyz = np.array([[0.01, 0, 0], [0.02, 0, 0], [0.15, 0, 0], [0.0, 0.3, 0]])
    np.testing.assert_array_equal(registrars.voxel_pick(xyz, 0.1), [0, 2, 3])


# ---------------------------------------------------------------- accuracy


def test_accuracy_metrics() -> None:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec([0, 0, np.radians(30)]).as_matrix()
    m[:3, 3] = [1.0, 0.0, 0.0]
    assert accuracy.point_error_mm(m, [0, 0, 0], [1.0, 0.0, 2.0]) == pytest.approx(2.0)
    assert accuracy.vector_error_deg(m, [1, 0, 0], [1, 0, 0]) == pytest.approx(30.0)
    assert accuracy.vector_error_deg(np.eye(4), [1, 0, 0], [1, 1e-9, 0]) == pytest.approx(
        np.degrees(1e-9), rel=1e-6
    )  # small angles stay exact
    np.testing.assert_allclose(
        accuracy.normal_error_deg(m, [[1, 0, 0], [0, 0, 1]], [[0, 1, 0], [0, 0, -1]]), [60, 180]
    )
    s = accuracy.summary([1.0, 2.0, 3.0])
    assert s == {"mean": 2.0, "std": 1.0, "median": 2.0, "max": 3.0}
    w = accuracy.welch_t_test([0.1, 0.2, 0.15, 0.12], [1.0, 0.8, 1.3, 0.9])
    assert w["t"] < 0 and w["p"] < 0.01


# ---------------------------------------------------------------- real CT scans


def _script() -> Any:
    path = Path(__file__).resolve().parents[1] / "scripts" / "measure_registration_ct.py"
    spec = importlib.util.spec_from_file_location("measure_registration_ct", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
@needs_data
def test_ct_measurement_on_three_scans(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    assert _script().main(["--limit", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["setup"]["scans"] == 3
    sem = out["semantic_icp"]
    assert sem["failed"] == 0 and sem["bregma_mm"]["max"] < 0.5 and sem["bl_angle_deg"]["max"] < 5
