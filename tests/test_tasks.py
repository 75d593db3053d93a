"""Every shape of every task builds T = {P, D_P} on its prior's S, with the stated dimensions.

Checks are independent of ``biomill_tasks.contour`` where the geometry allows: the egg's and
the promontory's surfaces, normals and thickness are analytic, and so is the synthetic mouse
skull used until (and beside) the real atlas prior. Distances to S use Open3D's
``compute_distance``, not the ray casts the code under test uses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import open3d as o3d
import pytest

from biomill_core import config
from biomill_core.config import parse_params
from biomill_core.errors import ConfigError, InputError
from biomill_core.frames import Pri
from biomill_core.geometry import Directions, Points
from biomill_core.interfaces import PriorSource, Task
from biomill_core.registry import Registry
from biomill_core.values import Anatomy, LabelScheme, Landmarks, TaskConstraint, TriangleMesh
from biomill_plugins.datasets.maga2017 import BREGMA, LAMBDA
from biomill_plugins.priors import cochlea, egg
from biomill_tasks import contour
from biomill_tasks.cochleostomy import CochleostomyConfig
from biomill_tasks.eggshell import EggshellConfig
from biomill_tasks.mouse_cranial_window import (
    SUTURE_REACH_MM,
    MouseCranialWindow,
    MouseCranialWindowConfig,
    suture_runs,
)

ROLES = (
    "prior",
    "reconstructor",
    "segmenter",
    "registrar",
    "detector",
    "calibrator",
    "trajectory",
    "perceiver",
    "controller",
)
ON_S_MM = 0.01  # every contour point lies on S within this
PLANE_MM = 1e-3  # in-plane dimensions hold to float32 ray precision (casting keeps (a, b))
CURVED = 1.03  # on S a dimension stretches by at most 3 % for these windows' curvature
ATLAS_CURVED = 1.06  # the real vault falls off laterally: up to 6 % for a 6 mm window


@pytest.fixture(scope="module")
def registry() -> Registry:
    return Registry.load()


@pytest.fixture(scope="module")
def egg_anatomy(registry: Registry) -> Anatomy:
    return registry.get(PriorSource, "egg_average").load()


@pytest.fixture(scope="module")
def cochlea_anatomy(registry: Registry) -> Anatomy:
    return registry.get(PriorSource, "cochlea_promontory").load()


# ---------------------------------------------------------------- a synthetic mouse skull

SKULL_R = 9.0  # dorsal vault as a sphere cap of this radius, its top midway Bregma-Lambda
TOP = np.array([0.0, -2.1, 0.0])
SUTURE_HALF_MM = 0.08
MOUSE_SCHEME = LabelScheme(
    (
        "background",
        "sagittal",  # the class names of the mouse_atlas prior
        "coronal",
        "lambdoid",
        "frontal_left",
        "frontal_right",
        "parietal_left",
        "parietal_right",
        "interparietal",
    )
)


def skull_z(xy: np.ndarray) -> np.ndarray:
    rho2 = xy[:, 0] ** 2 + (xy[:, 1] - TOP[1]) ** 2
    return np.asarray(np.sqrt(SKULL_R**2 - rho2) - SKULL_R)


def skull_thickness(xy: np.ndarray) -> np.ndarray:
    """0.2 mm at the midline, thicker laterally and posteriorly (as in the atlas)."""
    return np.asarray(0.2 + 0.02 * xy[:, 0] ** 2 + 0.03 * np.clip(-xy[:, 1], 0, None))


def suture_margin(xy: np.ndarray) -> np.ndarray:
    """Signed distance (mm) outside the nearest suture band; negative inside one."""
    x, y = xy[:, 0], xy[:, 1]
    sag = np.where(y > -4.2, np.abs(x), np.inf)
    return np.asarray(np.minimum.reduce([sag, np.abs(y), np.abs(y + 4.2)]) - SUTURE_HALF_MM)


def synthetic_mouse() -> Anatomy:
    g = np.arange(-6.0, 6.0 + 1e-9, 0.05)
    h = np.arange(-8.0, 4.0 + 1e-9, 0.05)
    gx, gy = np.meshgrid(g, h, indexing="xy")
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    verts = np.column_stack([xy, skull_z(xy)])
    normals = verts - (TOP - [0.0, 0.0, SKULL_R])
    nx = len(g)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(len(h) - 1), indexing="xy")
    a = (j * nx + i).ravel()
    faces = np.vstack(
        [np.column_stack([a, a + 1, a + nx + 1]), np.column_stack([a, a + nx + 1, a + nx])]
    )
    x, y = xy[:, 0], xy[:, 1]
    right = x > 0
    labels = np.where(y > 0, np.where(right, 5, 4), np.where(y > -4.2, np.where(right, 7, 6), 8))
    labels = np.where(np.abs(y + 4.2) < SUTURE_HALF_MM, 3, labels)
    labels = np.where(np.abs(y) < SUTURE_HALF_MM, 2, labels)
    labels = np.where((np.abs(x) < SUTURE_HALF_MM) & (y > -4.2), 1, labels)
    marks = np.column_stack([[0.0, 0.0], [0.0, -4.2], skull_z(np.array([[0.0, 0.0], [0.0, -4.2]]))])
    return Anatomy(
        name="synthetic_mouse",
        surface=TriangleMesh(Points(Pri, verts), faces, Directions(Pri, normals)),
        thickness_mm=skull_thickness(xy),
        labels=labels,
        scheme=MOUSE_SCHEME,
        landmarks=Landmarks((BREGMA, LAMBDA), Points(Pri, marks)),
    )


@pytest.fixture(scope="module")
def mouse_anatomy() -> Anatomy:
    return synthetic_mouse()


# ---------------------------------------------------------------- shared checks


def on_surface(anatomy: Anatomy, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned distance to S and D interpolated at the closest point, per point."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(anatomy.surface.vertices.xyz, np.float32)),
        o3d.core.Tensor(np.asarray(anatomy.surface.faces, np.uint32)),
    )
    q = o3d.core.Tensor(xyz.astype(np.float32))
    dist = scene.compute_distance(q).numpy()
    ans = scene.compute_closest_points(q)
    tri = np.asarray(anatomy.surface.faces)[ans["primitive_ids"].numpy().astype(np.int64)]
    uv = ans["primitive_uvs"].numpy().astype(np.float64)
    w = np.column_stack([1 - uv.sum(axis=1), uv])
    return dist, np.einsum("nk,nk->n", w, anatomy.thickness_mm[tri])


def check_on_s(
    anatomy: Anatomy, t: TaskConstraint, held: tuple[int, ...] = (), n: int = contour.N_POINTS
) -> np.ndarray:
    """P is closed with n distinct points on S and unit normals; D_P is D interpolated at P
    except at the indices ``held`` (a task's own D_P there). Returns P."""
    p = np.asarray(t.contour.points.xyz)
    assert t.contour.closed
    assert len(t.contour) == n == len(t.thickness)
    dist, d_at_p = on_surface(anatomy, p)
    assert dist.max() <= ON_S_MM, f"point {dist.argmax()} is {dist.max():.4f} mm off S"
    plain = [i for i in range(n) if i not in set(held)]
    np.testing.assert_allclose(t.thickness.depths_mm[plain], d_at_p[plain], atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(t.contour.normals.uvw, axis=1), 1.0, atol=1e-9)
    assert len(np.unique(np.round(p, 6), axis=0)) == n, "contour points repeat"
    return p


def flat(p: np.ndarray, centre: np.ndarray, normal: np.ndarray, u_hint: np.ndarray) -> np.ndarray:
    """In-plane (a, b) mm of P in the tangent plane (centre, normal), a along u_hint."""
    n = normal / np.linalg.norm(normal)
    u = u_hint - (u_hint @ n) * n
    u /= np.linalg.norm(u)
    rel = p - centre
    return np.column_stack([rel @ u, rel @ np.cross(n, u)])


def check_circle(
    ab: np.ndarray, p: np.ndarray, centre: np.ndarray, r: float, curved: float = CURVED
) -> None:
    np.testing.assert_allclose(np.hypot(ab[:, 0], ab[:, 1]), r, atol=PLANE_MM)
    d3 = np.linalg.norm(p - centre, axis=1)
    assert np.all(d3 >= r - PLANE_MM) and np.all(d3 <= r * curved), f"{d3.max() / r:.3f}"
    step = np.linalg.norm(np.diff(np.vstack([ab, ab[:1]]), axis=0), axis=1)
    np.testing.assert_allclose(step, 2 * np.pi * r / len(ab), rtol=1e-2)  # even spacing


def check_square(
    ab: np.ndarray, p: np.ndarray, side: float, corners: tuple[int, ...], curved: float = CURVED
) -> None:
    np.testing.assert_allclose(np.abs(ab).max(axis=1), side / 2, atol=PLANE_MM)
    assert len(corners) == 4
    c = ab[list(corners)]
    np.testing.assert_allclose(np.abs(c), side / 2, atol=PLANE_MM)
    sides = np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)
    np.testing.assert_allclose(sides, side, atol=PLANE_MM)
    chords = np.linalg.norm(p[list(corners)] - np.roll(p[list(corners)], -1, axis=0), axis=1)
    assert np.all(chords >= side - PLANE_MM) and np.all(chords <= side * curved)


def check_triangle(ab: np.ndarray, p: np.ndarray, side: float, corners: tuple[int, ...]) -> None:
    assert len(corners) == 3
    c = ab[list(corners)]
    np.testing.assert_allclose(
        np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1), side, atol=PLANE_MM
    )
    np.testing.assert_allclose(c.mean(axis=0), 0.0, atol=PLANE_MM)  # centred on the site
    # Every point lies on one of the three sides.
    gaps = []
    for k in range(3):
        a, b = c[k], c[(k + 1) % 3]
        s = np.clip((ab - a) @ (b - a) / side**2, 0, 1)
        gaps.append(np.linalg.norm(ab - (a + s[:, None] * (b - a)), axis=1))
    assert np.min(gaps, axis=0).max() <= PLANE_MM
    chords = np.linalg.norm(p[list(corners)] - np.roll(p[list(corners)], -1, axis=0), axis=1)
    assert np.all(chords >= side - PLANE_MM) and np.all(chords <= side * CURVED)


def check_obround(ab: np.ndarray, length: float, width: float) -> None:
    h = length / 2 - width / 2
    s = np.clip(ab[:, 0], -h, h)  # distance to the central segment [(-h, 0), (h, 0)]
    np.testing.assert_allclose(np.hypot(ab[:, 0] - s, ab[:, 1]), width / 2, atol=PLANE_MM)
    np.testing.assert_allclose(np.ptp(ab[:, 0]), length, atol=0.01)
    np.testing.assert_allclose(np.ptp(ab[:, 1]), width, atol=0.01)


def counter_clockwise(ab: np.ndarray) -> bool:
    x, y = ab[:, 0], ab[:, 1]
    return bool(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0)


def build(registry: Registry, task: str, anatomy: Anatomy, **params: Any) -> TaskConstraint:
    spec = registry.spec(Task, task)
    return registry.get(Task, task, spec.config(**params)).constraint(anatomy)


# ---------------------------------------------------------------- the registry


@pytest.mark.parametrize(
    ("task", "specimen", "prior"),
    [
        ("eggshell", "egg", "egg_average"),
        ("cochleostomy", "cochlea", "cochlea_promontory"),
        ("mouse_cranial_window", "mouse", "mouse_atlas"),
    ],
)
def test_task_names_its_specimen_and_every_role(
    registry: Registry, task: str, specimen: str, prior: str
) -> None:
    t = registry.get(Task, task)
    assert t.specimen == specimen
    defaults = t.default_components()
    assert set(defaults) == set(ROLES)
    assert defaults["prior"] == prior
    assert defaults["perceiver"] == "reference_stiffness"
    for role, name in defaults.items():  # wiring: every default is an installed component
        kind = config.ROLES[role]
        assert name in registry.names(kind), f"{task}: {role} {name!r} is not installed"


def test_the_mouse_carries_its_own_boundary_threshold(registry: Registry) -> None:
    def controller(task: str) -> Any:
        raw = config.apply_overrides({}, [f"task.name={task}"])
        return config.resolve(registry, raw).components["controller"].config

    mouse, egg = controller("mouse_cranial_window"), controller("eggshell")
    assert mouse.gamma_th != egg.gamma_th  # the mouse's own calibration
    assert mouse.probe_max_force_n == egg.probe_max_force_n  # same probe otherwise
    # the cross-suture circle alone holds its suture runs (the paper's procedure)
    assert mouse.held_region == egg.held_region == ""
    cross = config.resolve(
        registry,
        config.apply_overrides(
            {}, ["task.name=mouse_cranial_window", "task.shape=cross_suture_circle"]
        ),
    )
    assert cross.components["controller"].config.held_region == "over_suture"


# ---------------------------------------------------------------- eggshell


def test_egg_prior_is_the_hugelschaffer_egg(egg_anatomy: Anatomy) -> None:
    c = egg.EggAverageConfig()
    v = np.asarray(egg_anatomy.surface.vertices.xyz)
    r2, _ = egg.radius_sq(v[:, 0], c)
    np.testing.assert_allclose(v[:, 1] ** 2 + v[:, 2] ** 2, r2, atol=1e-9)
    assert np.ptp(v[:, 0]) == pytest.approx(c.length_mm)
    assert 2 * np.sqrt(r2.max()) == pytest.approx(c.breadth_mm, abs=1e-3)
    assert set(egg_anatomy.thickness_mm) == {0.32}
    assert egg_anatomy.scheme.names == ("background", "shell")
    site = egg_anatomy.landmarks[egg.WINDOW_SITE]
    assert site[2] == pytest.approx(v[:, 2].max())  # the window site is the egg's top
    # Faces wind outward: each face normal agrees with its vertices' normals.
    f = np.asarray(egg_anatomy.surface.faces)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(
        np.einsum("nd,nd->n", fn, np.asarray(egg_anatomy.surface.normals.uvw)[f[:, 0]]) > 0
    )


EGG_SHAPES = [
    {"shape": "circle", "radius_mm": 2.0},
    {"shape": "circle", "radius_mm": 3.0},
    {"shape": "circle", "radius_mm": 4.0},
    {"shape": "square", "side_mm": 4.0},
    {"shape": "triangle", "side_mm": 4.0},
]


@pytest.mark.parametrize("params", EGG_SHAPES, ids=lambda p: f"{p['shape']}-{list(p.values())[1]}")
def test_eggshell_shapes(registry: Registry, egg_anatomy: Anatomy, params: dict[str, Any]) -> None:
    t = build(registry, "eggshell", egg_anatomy, **params)
    p = check_on_s(egg_anatomy, t)
    np.testing.assert_allclose(t.thickness.depths_mm, 0.32, atol=1e-9)
    site = egg_anatomy.landmarks[egg.WINDOW_SITE]
    # Window site: normal +z exactly, long axis +x (analytic).
    ab = flat(p, site, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    assert counter_clockwise(ab)
    assert np.all(t.contour.normals.uvw[:, 2] > 0.95)
    if params["shape"] == "circle":
        check_circle(ab, p, site, params["radius_mm"])
        assert "corners" not in t.regions
    elif params["shape"] == "square":
        check_square(ab, p, params["side_mm"], t.regions["corners"])
    else:
        check_triangle(ab, p, params["side_mm"], t.regions["corners"])


def test_eggshell_bad_params_say_the_valid_range(registry: Registry) -> None:
    with pytest.raises(ValueError, match=r"radius_mm must lie in \[2, 4\] mm, got 5"):
        EggshellConfig(radius_mm=5.0)
    with pytest.raises(ValueError, match="valid: circle, square, triangle"):
        EggshellConfig(shape="hexagon")  # type: ignore[arg-type]
    with pytest.raises(
        ConfigError, match="'hexagon' is not valid; valid: circle, square, triangle"
    ):
        parse_params(EggshellConfig, {"shape": "hexagon"}, "task 'eggshell'")
    with pytest.raises(ConfigError, match=r"radius_mm must lie in \[2, 4\] mm, got 1.0"):
        parse_params(EggshellConfig, {"radius_mm": 1}, "task 'eggshell'")


# ---------------------------------------------------------------- cochleostomy


def promontory_normal(xyz: np.ndarray) -> np.ndarray:
    z = cochlea.height(xyz[:, :2])
    n = np.column_stack([z * xyz[:, 0], z * xyz[:, 1], np.full(len(z), cochlea.SIGMA_MM**2)])
    return np.asarray(n / np.linalg.norm(n, axis=1, keepdims=True))


@pytest.mark.parametrize("diameter", [0.5, 0.75, 1.0])
def test_cochleostomy_circle(registry: Registry, cochlea_anatomy: Anatomy, diameter: float) -> None:
    t = build(registry, "cochleostomy", cochlea_anatomy, diameter_mm=diameter)
    p = check_on_s(cochlea_anatomy, t)
    # The analytic surface, its normals and the thickness law of the prior's docstring.
    np.testing.assert_allclose(p[:, 2], cochlea.height(p[:, :2]), atol=1e-3)
    cos = np.einsum("nd,nd->n", t.contour.normals.uvw, promontory_normal(p))
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.5
    d_rw = np.linalg.norm(p[:, :2] - cochlea.RW_XY, axis=1)
    law = 0.3 + 0.7 * (1 - np.exp(-(d_rw**2) / (2 * 2.5**2)))
    np.testing.assert_allclose(t.thickness.depths_mm, law, atol=1e-3)
    assert t.thickness.depths_mm.min() >= 0.3 and t.thickness.depths_mm.max() <= 1.0
    site = cochlea_anatomy.landmarks[cochlea.COCHLEOSTOMY_SITE]
    rw = cochlea_anatomy.landmarks[cochlea.ROUND_WINDOW]
    ab = flat(p, site, promontory_normal(site[None, :])[0], site - rw)
    check_circle(ab, p, site, diameter / 2)
    assert counter_clockwise(ab)
    # The opening stays on the promontory, clear of the round window niche.
    niche = cochlea_anatomy.scheme.index("round_window_niche")
    assert d_rw.min() > cochlea.NICHE_RADIUS_MM
    assert (
        niche
        not in cochlea_anatomy.labels[
            np.argmin(
                np.linalg.norm(
                    cochlea_anatomy.surface.vertices.xyz[None, :, :2] - p[:, None, :2], axis=2
                ),
                axis=1,
            )
        ]
    )


def test_cochleostomy_bad_params() -> None:
    with pytest.raises(ValueError, match=r"diameter_mm must lie in \[0.5, 1.0\] mm, got 1.5"):
        CochleostomyConfig(diameter_mm=1.5)
    with pytest.raises(ValueError, match="valid: circle"):
        CochleostomyConfig(shape="square")  # type: ignore[arg-type]


def test_a_contour_off_the_mesh_names_the_point(cochlea_anatomy: Anatomy) -> None:
    site = cochlea_anatomy.landmarks[cochlea.COCHLEOSTOMY_SITE]
    with pytest.raises(InputError, match=r"contour point \d+ at .* falls off the mesh"):
        contour.window_constraint(cochlea_anatomy, site, np.array([1.0, 0, 0]), contour.circle(3.0))


# ---------------------------------------------------------------- mouse cranial window

MOUSE_SHAPES = [
    {"shape": "circle"},
    {"shape": "circle", "radius_mm": 1.0, "ap_mm": -1.5, "ml_mm": 2.0, "hemisphere": "left"},
    {"shape": "circle", "radius_mm": 3.0, "ap_mm": -2.0, "ml_mm": 1.5},  # over the midline
    {"shape": "square", "side_mm": 3.0},
    {"shape": "obround", "length_mm": 4.0, "width_mm": 2.0, "ap_mm": -2.5, "ml_mm": 2.0},
    {"shape": "cross_suture_circle"},
]


def mouse_frame(cfg: MouseCranialWindowConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The synthetic skull's window centre, normal and posterior direction, analytically.

    Bregma's tangent plane is the sphere's at Bregma; its posterior and right axes follow
    from the sphere's normal there; the offset point is cast along that normal.
    """
    sphere_c = TOP - [0.0, 0.0, SKULL_R]
    bregma = np.array([0.0, 0.0, skull_z(np.zeros((1, 2)))[0]])
    lam = np.array([0.0, -4.2, bregma[2]])
    n_b = (bregma - sphere_c) / SKULL_R
    post = (lam - bregma) - ((lam - bregma) @ n_b) * n_b
    post /= np.linalg.norm(post)
    right = np.cross(n_b, post)
    q = bregma - cfg.ap_mm * post + (1 if cfg.hemisphere == "right" else -1) * cfg.ml * right
    # Ray q + t n_b meets the sphere |x - c| = R.
    rel = q - sphere_c
    b = rel @ n_b
    t = -b + np.sqrt(b * b - (rel @ rel - SKULL_R**2))
    centre = q + t * n_b
    return centre, (centre - sphere_c) / SKULL_R, lam - bregma


@pytest.mark.parametrize("params", MOUSE_SHAPES, ids=lambda p: "-".join(map(str, p.values())))
def test_mouse_shapes_on_a_synthetic_skull(
    registry: Registry, mouse_anatomy: Anatomy, params: dict[str, Any]
) -> None:
    cfg = MouseCranialWindowConfig(**params)
    t = registry.get(Task, "mouse_cranial_window", cfg).constraint(mouse_anatomy)
    held = t.regions.get("over_suture", ()) if cfg.shape == "cross_suture_circle" else ()
    p = check_on_s(mouse_anatomy, t, tuple(held))
    centre, normal, bl = mouse_frame(cfg)
    ab = flat(p, centre, normal, bl)  # a: posterior, b: the animal's right
    assert counter_clockwise(ab)
    if cfg.shape in ("circle", "cross_suture_circle"):
        check_circle(ab, p, centre, cfg.radius)
    elif cfg.shape == "square":
        check_square(ab, p, cfg.side_mm, t.regions["corners"])
    else:
        check_obround(ab, cfg.length_mm, cfg.width_mm)
    # The shape checks above measure about the analytic centre, so the window is where it
    # was asked for: ML into the hemisphere (RAS x is the animal's right), AP from Bregma.
    side = 1 if cfg.hemisphere == "right" else -1
    assert centre[0] == pytest.approx(side * cfg.ml, abs=1e-9)
    assert centre[1] == pytest.approx(cfg.ap_mm, abs=0.15)  # the skull's tilt at Bregma
    # suture regions are exactly the points on a suture band (to one grid cell).
    in_region = np.zeros(len(p), bool)
    in_region[list(t.regions.get("suture", ()))] = True
    margin = suture_margin(p[:, :2])
    assert np.all(margin[in_region] <= 0.075) and np.all(margin[~in_region] >= -0.075)
    runs = [t.regions[k] for k in t.regions if k.startswith("suture_")]
    assert sorted(i for r in runs for i in r) == list(t.regions.get("suture", ()))
    expected = skull_thickness(p[:, :2])
    if cfg.shape == "cross_suture_circle":
        assert len(runs) >= 2  # the sagittal suture in front, coronal or lambdoid beside
        assert np.any(np.abs(p[in_region, 0]) < SUTURE_HALF_MM + 0.05)
        # held: the points within the burr's radius of a suture point, and no others
        over = np.zeros(len(p), bool)
        over[list(t.regions["over_suture"])] = True
        gap = np.linalg.norm(p[:, None] - p[None, in_region], axis=2).min(axis=1)
        assert np.array_equal(over, gap <= SUTURE_REACH_MM)
        assert over.sum() > in_region.sum()  # the reach reaches past the band
        for r in suture_runs(over):
            d = t.thickness.depths_mm[list(r)]
            assert np.ptp(d) == 0.0  # held constant where the burr passes over the suture
            assert d[0] == pytest.approx(expected[list(r)].min(), abs=1e-3)
        plain = ~over
        np.testing.assert_allclose(t.thickness.depths_mm[plain], expected[plain], atol=1e-3)
    else:
        np.testing.assert_allclose(t.thickness.depths_mm, expected, atol=1e-3)


def test_a_window_off_the_skull_is_refused(registry: Registry, mouse_anatomy: Anatomy) -> None:
    task = registry.get(Task, "mouse_cranial_window", MouseCranialWindowConfig(ml_mm=5.0))
    with pytest.raises(InputError, match=r"contour point \d+ .* falls off the mesh"):
        task.constraint(mouse_anatomy)  # the synthetic skull ends 6 mm lateral


def test_mouse_bad_params_say_the_valid_range() -> None:
    with pytest.raises(ValueError, match=r"radius_mm must lie in \[1.0, 3.0\], got 3.5"):
        MouseCranialWindowConfig(radius_mm=3.5)
    with pytest.raises(ValueError, match=r"radius_mm must lie in \[1.0, 3.0\], got 0.5"):
        MouseCranialWindowConfig(shape="cross_suture_circle", radius_mm=0.5)
    with pytest.raises(ValueError, match="valid: circle, square, obround, cross_suture_circle"):
        MouseCranialWindowConfig(shape="hexagon")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="must cross the sagittal suture"):
        MouseCranialWindowConfig(shape="cross_suture_circle", ml_mm=3.0)
    with pytest.raises(ValueError, match=r"width_mm .* must be below length_mm"):
        MouseCranialWindowConfig(shape="obround", length_mm=3.0, width_mm=3.0)
    with pytest.raises(ConfigError, match="'middle' is not valid; valid: left, right"):
        parse_params(MouseCranialWindowConfig, {"hemisphere": "middle"}, "task")


def test_mouse_defaults_per_shape() -> None:
    assert MouseCranialWindowConfig().radius == 1.5
    assert MouseCranialWindowConfig().ml == 2.5
    cross = MouseCranialWindowConfig(shape="cross_suture_circle")
    assert (cross.radius, cross.ml) == (2.5, 0.0)
    assert dataclasses.replace(cross, radius_mm=2.0).radius == 2.0


def test_suture_runs_wrap_around_the_closed_contour() -> None:
    mask = np.zeros(10, bool)
    mask[[0, 1, 5, 8, 9]] = True
    assert suture_runs(mask) == [[5], [8, 9, 0, 1]]
    assert suture_runs(np.ones(4, bool)) == [[0, 1, 2, 3]]


# ---------------------------------------------------------------- the real mouse atlas prior


@pytest.mark.slow
@pytest.mark.parametrize("params", MOUSE_SHAPES, ids=lambda p: "-".join(map(str, p.values())))
def test_mouse_shapes_on_the_atlas_prior(registry: Registry, params: dict[str, Any]) -> None:
    if "mouse_atlas" not in registry.names(PriorSource):
        pytest.skip("the mouse_atlas prior is not registered yet")
    anatomy = _atlas(registry)
    cfg = MouseCranialWindowConfig(**params)
    task = registry.get(Task, "mouse_cranial_window", cfg)
    assert isinstance(task, MouseCranialWindow)
    t = task.constraint(anatomy)
    held = t.regions.get("over_suture", ()) if cfg.shape == "cross_suture_circle" else ()
    p = check_on_s(anatomy, t, tuple(held))
    plane = task.centre_plane(contour.Surface(anatomy))
    ab = plane.flatten(p)
    assert counter_clockwise(ab)
    if cfg.shape in ("circle", "cross_suture_circle"):
        check_circle(ab, p, plane.centre, cfg.radius, ATLAS_CURVED)
    elif cfg.shape == "square":
        check_square(ab, p, cfg.side_mm, t.regions["corners"], ATLAS_CURVED)
    else:
        check_obround(ab, cfg.length_mm, cfg.width_mm)
    d = t.thickness.depths_mm
    assert d.min() > 0.05 and d.max() < 1.5  # mouse calvaria: tenths of a millimetre
    if cfg.shape == "cross_suture_circle":
        runs = [t.regions[k] for k in t.regions if k.startswith("suture_")]
        assert runs, "the cross-suture circle finds no suture on the atlas"
        over = np.zeros(len(d), bool)
        over[list(t.regions["over_suture"])] = True
        for r in suture_runs(over):
            assert np.ptp(d[list(r)]) == 0.0


_ATLAS: list[Anatomy] = []


def _atlas(registry: Registry) -> Anatomy:
    if not _ATLAS:
        _ATLAS.append(registry.get(PriorSource, "mouse_atlas").load())
    return _ATLAS[0]


def _flat_plate(thickness: Callable[[np.ndarray], np.ndarray]) -> Anatomy:
    """z = 0 over [-2, 2]^2 mm, normals +z, D = ``thickness(x)``."""
    g = np.arange(-2.0, 2.0 + 1e-9, 0.02)
    gx, gy = np.meshgrid(g, g, indexing="xy")
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    verts = np.column_stack([xy, np.zeros(len(xy))])
    nx = len(g)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(nx - 1), indexing="xy")
    a = (j * nx + i).ravel()
    faces = np.vstack(
        [np.column_stack([a, a + 1, a + nx + 1]), np.column_stack([a, a + nx + 1, a + nx])]
    )
    normals = np.tile([0.0, 0.0, 1.0], (len(verts), 1))
    marks = np.array([[0.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return Anatomy(
        name="plate",
        surface=TriangleMesh(Points(Pri, verts), faces, Directions(Pri, normals)),
        thickness_mm=thickness(xy[:, 0]),
        labels=np.zeros(len(verts), dtype=np.int64),
        scheme=MOUSE_SCHEME,
        landmarks=Landmarks((BREGMA, LAMBDA), Points(Pri, marks)),
    )


def test_a_ball_meets_the_inner_surface_first_on_its_thinner_side() -> None:
    # Unit: the contour point. Uniform D: the ball's first contact is under its centre.
    # D = 0.3 - 0.2 x: min over x of D(x) + r - sqrt(r^2 - x^2) is 0.2901 mm at x = 0.098
    # (r = 0.5), below the 0.3 under the centre; the sampled rings find it within 1 um.
    pts = np.array([[0.0, 0.0, 0.0], [0.5, 0.3, 0.0]])
    for d_of_x, expect in (
        (lambda x: np.full_like(x, 0.25), [0.25, 0.25]),
        (lambda x: 0.3 - 0.2 * x, [0.2901, 0.2901 - 0.1]),
    ):
        surface = contour.Surface(_flat_plate(d_of_x))
        hit = surface.closest(pts)
        got = contour.ball_depths(surface, hit, 0.5)
        np.testing.assert_allclose(got, expect, atol=1e-3)
        assert np.all(got <= hit.thickness_mm + 1e-12)


def test_the_priors_largest_thickness_is_sampled_along_the_contour() -> None:
    # Unit: the contour point. A prior with a range (thickness_max = D + 0.1 + 0.05 x) gives
    # the constraint its largest thickness, interpolated like D; the cross-suture circle's
    # held runs are milled as one, so each takes its run's smallest D and largest maximum.
    base = synthetic_mouse()
    xy = base.surface.vertices.xyz[:, :2]
    top = base.thickness_mm + 0.1 + 0.05 * np.abs(xy[:, 0])
    ranged = dataclasses.replace(base, thickness_max_mm=top)
    for shape in ("circle", "cross_suture_circle"):
        task = MouseCranialWindow(MouseCranialWindowConfig(shape=shape))
        plain, wide = task.constraint(base), task.constraint(ranged)
        assert plain.thickness_max is None and wide.thickness_max is not None
        np.testing.assert_array_equal(wide.thickness.depths_mm, plain.thickness.depths_mm)
        hi = wide.thickness_max.depths_mm
        p = wide.contour.points.xyz
        expect = skull_thickness(p[:, :2]) + 0.1 + 0.05 * np.abs(p[:, 0])
        if shape == "cross_suture_circle":
            over = np.zeros(len(hi), bool)
            over[list(wide.regions["over_suture"])] = True
            runs = [list(r) for r in suture_runs(over)]
            assert runs
            for r in runs:
                assert np.ptp(hi[r]) == 0.0 and hi[r][0] >= expect[r].max() - 2e-3
            free = ~over
            np.testing.assert_allclose(hi[free], expect[free], atol=2e-3)
        else:
            np.testing.assert_allclose(hi, expect, atol=2e-3)  # linear over 0.05 mm faces
        assert np.all(hi >= wide.thickness.depths_mm)
    with pytest.raises(InputError, match="thickness_max_mm"):
        dataclasses.replace(base, thickness_max_mm=base.thickness_mm - 0.01)
