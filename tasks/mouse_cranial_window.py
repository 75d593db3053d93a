"""Task "mouse_cranial_window": a cranial window over the mouse's dorsal cortex (paper Sec. VI-E).

Placement is stereotaxic, in mm from Bregma: ``ap_mm`` positive anterior (negative is posterior
of Bregma, towards Lambda), ``ml_mm`` >= 0 lateral into ``hemisphere``. The offsets are taken
in the plane tangent to S at Bregma and cast onto S along Bregma's normal. At the window's
centre the AP axis is the Bregma -> Lambda direction projected into the local tangent plane
(u, pointing posterior) and ML is v = n x u (pointing to the animal's right).

Shapes: ``circle``, ``square`` (sides along AP and ML), ``obround`` (long axis along AP), and
``cross_suture_circle``, the large circle centred near the midline that crosses the sagittal
suture. Every contour point whose class on S is a suture (``SUTURES``: sagittal, coronal,
lambdoid, interfrontal, or any class whose name contains "suture") is listed in
``regions["suture"]``, and each run of consecutive suture points in ``regions["suture_K"]``.

For the cross-suture circle the paper holds the tool depth constant "when passing through
these regions" and mills them last (Sec. VI-E). The burr passes over a suture while its
centre is within its radius of it (``SUTURE_REACH_MM``), so ``regions["over_suture"]`` is
every contour point within that distance of a suture point, and D_P is held constant across
each of its runs at the run's smallest prior thickness: CT thickness at and beside a
suture's gap is unreliable (on development scan C57BL6_J_ the atlas read 0.29-0.39 mm over
0.5 mm either side of one suture crossing, the scan 0.25-0.28), and the smallest value keeps
the open-loop depth short of the dura. Its controller holds ``over_suture`` at that depth
until the rest is through, then refines it alone (``held_region``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from biomill_core.arrays import FloatArray, IntArray
from biomill_core.component import ComponentSpec
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Task
from biomill_core.values import Anatomy, TaskConstraint
from biomill_plugins.datasets.maga2017 import BREGMA, LAMBDA
from biomill_tasks import contour

# The paper's burr is 1 mm across (r_d = 0.5 mm, OpenLoopConfig.burr_radius_mm): its edge
# mills a suture while its centre passes within r_d of the suture's band.
SUTURE_REACH_MM = 0.5

MOUSE_GAMMA_TH = 0.4944  # printed 0.4944 (local balanced accuracy 0.860, global 0.957), 2026-12-18

# Mouse-specific controller settings (an extension beside the shared, egg-calibrated ones):
# 5 um steps where a thrust drop shows a point through and everywhere in refinement, the lag
# following the yield there, no through clearing, a 60 um clearing reach and a last probe
# round. Adopted by a rule written before its runs on calibration scans 4000-4003: fewer
# membrane damages than the shared settings' 3 of 4 (docs/method.md, twelfth round). The
# clearing's 10 um neighbour reach, by the twentieth round's rule on the same scans: 1 dura
# damage against 2, 7 successes as before (docs/method.md).
MOUSE_CONTROLLER = {
    "through_lag_follows_yield": True,
    "through_step_mm": 0.005,
    "through_clearing_mm": 0.0,
    "clearing_pass_mm": 0.06,
    "final_probe": True,
    "refine_step_mm": 0.005,
    "neighbour_reach_mm": 0.01,
    # P2, by the rule on the calibration scans (docs/method.md, twenty-first round)
    "intact_step_mm": 0.015,
    "reprobe_before_abort": True,
    "through_lag_zero": True,
}

# The mouse prior's thickness lowered to the least of the atlas and six scans that no
# experiment, calibration or development set uses (the depth cap stays the atlas's D + 0.15
# mm). Adopted by the twenty-third round's third rule on the calibration scans: 1 dura
# damage against P2's 2, 7 successes as before (docs/method.md).
MOUSE_PRIOR: dict[str, Any] = {
    "population": ("CAST_EIJ_", "CBA_CAJ_", "FVB_NJ_", "MRL_MPJ_", "NOD_SHILTJ_", "NZW_LACJ_"),
    "population_cap": "atlas",
}

Shape = Literal["circle", "square", "obround", "cross_suture_circle"]
SHAPES: tuple[str, ...] = ("circle", "square", "obround", "cross_suture_circle")


@dataclass(frozen=True)
class MouseCranialWindowConfig:
    shape: Shape = "circle"
    radius_mm: float | None = None  # circles, 1.0-3.0; None: 1.5, or 2.5 for cross_suture_circle
    side_mm: float = 3.0  # square, 2.0-5.0
    length_mm: float = 4.0  # obround along AP, 3.0-6.0
    width_mm: float = 2.0  # obround along ML, 1.5-4.0 and below length_mm
    ap_mm: float = -2.0  # from Bregma, anterior positive; -6.0 to 3.0
    ml_mm: float | None = None  # from the midline, 0.0-5.0; None: 2.5, or 0.0 for cross-suture
    hemisphere: Literal["left", "right"] = "right"
    points: int = contour.N_POINTS
    # Our extension: D_P as the depth at which the paper's ball burr (r_d 0.5 mm) meets the
    # prior's inner surface anywhere under it, not the thickness under its centre (0: off).
    # Behind Lambda the skull thins by ~0.25 mm within 0.5 mm across the groove: on
    # development scan C57BL6_J_ the flank cut the dura while 0.28 mm lay under the centre.
    footprint_radius_mm: float = 0.0

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"shape {self.shape!r} is not valid; valid: {', '.join(SHAPES)}")
        if self.hemisphere not in ("left", "right"):
            raise ValueError(f"hemisphere {self.hemisphere!r} is not valid; valid: left, right")
        _in_range("radius_mm", self.radius, 1.0, 3.0)
        _in_range("side_mm", self.side_mm, 2.0, 5.0)
        _in_range("length_mm", self.length_mm, 3.0, 6.0)
        _in_range("width_mm", self.width_mm, 1.5, 4.0)
        _in_range("ap_mm", self.ap_mm, -6.0, 3.0)
        _in_range("ml_mm", self.ml, 0.0, 5.0)
        _in_range("points", self.points, 16, 2000)
        _in_range("footprint_radius_mm", self.footprint_radius_mm, 0.0, 2.0)
        if self.width_mm >= self.length_mm:
            raise ValueError(
                f"obround width_mm ({self.width_mm}) must be below length_mm ({self.length_mm})"
            )
        if self.shape == "cross_suture_circle" and self.ml >= self.radius:
            raise ValueError(
                f"cross_suture_circle must cross the sagittal suture: ml_mm ({self.ml}) must be "
                f"below radius_mm ({self.radius})"
            )

    @property
    def radius(self) -> float:
        if self.radius_mm is not None:
            return self.radius_mm
        return 2.5 if self.shape == "cross_suture_circle" else 1.5

    @property
    def ml(self) -> float:
        if self.ml_mm is not None:
            return self.ml_mm
        return 0.0 if self.shape == "cross_suture_circle" else 2.5


def _in_range(name: str, value: float, lo: float, hi: float) -> None:
    if not lo <= value <= hi:
        raise ValueError(f"{name} must lie in [{lo}, {hi}], got {value}")


def suture_runs(is_suture: np.ndarray) -> list[list[int]]:
    """Runs of consecutive True indices on a closed contour (a run may wrap past index 0)."""
    n = len(is_suture)
    if is_suture.all():
        return [list(range(n))]
    start = int(np.argmin(is_suture))  # begin at a non-suture point so no run is split
    runs: list[list[int]] = []
    for k in range(n):
        i = (start + k) % n
        if is_suture[i]:
            if not runs or runs[-1][-1] != (i - 1) % n:
                runs.append([])
            runs[-1].append(i)
    return runs


class MouseCranialWindow(Task):
    """Open the skull over the cortex without touching the dura."""

    def __init__(self, config: MouseCranialWindowConfig) -> None:
        self.config = config

    @property
    def specimen(self) -> str:
        return "mouse"

    def default_components(self) -> Mapping[str, str]:
        return {
            "prior": "mouse_atlas",
            "reconstructor": "sgbm",
            "segmenter": "classical",
            "registrar": "semantic_icp",
            "detector": "classical_tip",
            "calibrator": "hybrid",
            "trajectory": "open_loop_spline",
            "perceiver": "reference_stiffness",
            "controller": "state_adaptive",
        }

    def component_defaults(self) -> Mapping[str, Mapping[str, Any]]:
        # Gamma_th on the controller's default probe: scripts/calibrate_perception.py
        # --specimen mouse (the 12 scans the cranial experiment does not use; docs/method.md).
        held = {"held_region": "over_suture"} if self.config.shape == "cross_suture_circle" else {}
        return {
            "prior": MOUSE_PRIOR,
            "controller": {"gamma_th": MOUSE_GAMMA_TH, **MOUSE_CONTROLLER, **held},
        }

    def outline(self) -> contour.Outline:
        c = self.config
        if c.shape == "square":
            return contour.square(c.side_mm)
        if c.shape == "obround":
            return contour.obround(c.length_mm, c.width_mm)
        return contour.circle(c.radius)

    def centre_plane(self, surface: contour.Surface) -> contour.TangentPlane:
        """The tangent plane at the window's centre, u posterior (AP), v right (ML)."""
        c, marks = self.config, surface.anatomy.landmarks
        bregma, lam = marks[BREGMA], marks[LAMBDA]
        at_bregma = surface.closest(bregma[None, :])
        n_b = at_bregma.normals[0]
        posterior = contour.tangent_plane(surface, bregma, lam - bregma).u
        right = np.cross(n_b, posterior)  # n x posterior = anterior x n: the animal's right
        side = 1.0 if c.hemisphere == "right" else -1.0
        q = at_bregma.points[0] - c.ap_mm * posterior + side * c.ml * right
        centre = surface.cast(q[None, :], n_b, max_gap_mm=max(2.0, abs(c.ap_mm) + c.ml)).points
        return contour.tangent_plane(surface, centre[0], lam - bregma)

    def constraint(self, anatomy: Anatomy) -> TaskConstraint:
        surface = contour.Surface(anatomy)
        hit, corners = contour.cast_outline(
            surface, self.centre_plane(surface), self.outline(), self.config.points
        )
        is_suture = np.isin(hit.labels, suture_classes(anatomy))
        runs = suture_runs(is_suture) if is_suture.any() else []
        regions: dict[str, list[int]] = {"corners": list(corners)} if corners else {}
        if runs:
            regions["suture"] = sorted(i for run in runs for i in run)
            regions.update({f"suture_{k}": run for k, run in enumerate(runs)})
        thickness: FloatArray = np.array(hit.thickness_mm)
        top = None if hit.thickness_max_mm is None else np.array(hit.thickness_max_mm)
        if self.config.footprint_radius_mm > 0.0:
            thickness = contour.ball_depths(surface, hit, self.config.footprint_radius_mm)
        if self.config.shape == "cross_suture_circle" and runs:
            over = within(hit.points, is_suture, SUTURE_REACH_MM)
            regions["over_suture"] = np.flatnonzero(over).tolist()
            for run in suture_runs(over):
                thickness[run] = thickness[run].min()  # the held run is milled as one
                if top is not None:
                    top[run] = top[run].max()
        return contour.to_constraint(hit, regions, thickness, top)


def within(points: FloatArray, mask: np.ndarray, reach_mm: float) -> np.ndarray:
    """Which of ``points`` (N, 3) lie within ``reach_mm`` of a point where ``mask`` is True."""
    d = np.linalg.norm(points[:, None, :] - points[None, mask, :], axis=2)
    out: np.ndarray = d.min(axis=1) <= reach_mm
    return out


SUTURES = ("sagittal", "coronal", "lambdoid", "interfrontal")  # the mouse_atlas scheme's names


def suture_classes(anatomy: Anatomy) -> IntArray:
    """Label indices of the prior's suture classes: a name in ``SUTURES`` or with "suture"."""
    names = anatomy.scheme.names
    return np.array([i for i, n in enumerate(names) if n in SUTURES or "suture" in n], np.int64)


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            Task,
            "mouse_cranial_window",
            MouseCranialWindow,
            MouseCranialWindowConfig,
            "Mouse cranial window (circle, square, obround or cross-suture circle) from Bregma.",
        )
    ]
