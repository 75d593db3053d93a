"""Task "cochleostomy": a hole drilled through the promontory's bone to the endosteum.

A drilling task, not a contour: the burr (1 mm across) plunges along its axis at the prior's
``cochleostomy_site`` (inferior of the round window) until the cap of bone under it gives
way, leaving the endosteum exposed and intact. T = {P, D_P} carries the opening's rim (a
circle of ``diameter_mm`` about the site, u from the round window towards it): its centroid
is the entry, its normal the site's (the axis must pass the access), D_P the prior's bone
thickness there. The drill controllers (plugins/controllers/drill.py) drill in layers that
shrink as the cap thins and sense breakthrough passively from the force and torque
transients (``force_breakthrough``, Coulson et al. 2008) or actively by the cap's stiffness
(``reference_stiffness``, the default: the perceiver whose experiment rows met the issue's
target on seeds 400-419 and 420-439, docs/method.md). ``component_defaults`` sets the default
perceiver's Gamma_th; with ``--set perceiver.name=force_breakthrough`` set
``controller.gamma_th`` from GAMMA_TH too, as the experiment does.

The microscope sees the whole promontory patch, so ``patch_centre`` registers it by its
summit (the prior's ``promontory_apex``), not by the centre of view; the dome's yaw comes
from the setup's nominal orientation (docs/priors.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from biomill_core.component import ComponentSpec
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Task
from biomill_core.values import Anatomy, TaskConstraint
from biomill_plugins.priors.cochlea import COCHLEOSTOMY_SITE, ROUND_WINDOW
from biomill_tasks import contour

GAMMA_TH = {"force_breakthrough": 0.5718, "reference_stiffness": 0.6352}
"""The drill's Gamma_th per perceiver, by the rule of scripts/calibrate_cochleostomy.py on
cochlea seeds 2000-2005 (docs/method.md), re-run after the feed's timing fix (2026-12-24,
sixteenth round): the midpoint between the largest index before a break and the smallest at
it, passive (drop_full 1, refinement feed 0.0025 mm/s) 0.155 / 0.988, active 0.281 / 0.990.
With the timing bug the active index had no separating threshold (0.01, the fallback)."""


@dataclass(frozen=True)
class CochleostomyConfig:
    shape: Literal["circle"] = "circle"
    diameter_mm: float = 1.0  # cochleostomies are 0.5-1.0 mm across; the burr's is 1.0
    points: int = contour.N_POINTS

    def __post_init__(self) -> None:
        if self.shape != "circle":
            raise ValueError(f"shape {self.shape!r} is not valid; valid: circle")
        if not 0.5 <= self.diameter_mm <= 1.0:
            raise ValueError(f"diameter_mm must lie in [0.5, 1.0] mm, got {self.diameter_mm}")
        if not 16 <= self.points <= 2000:
            raise ValueError(f"points must lie in [16, 2000], got {self.points}")


class Cochleostomy(Task):
    """Open the cochlea's basal turn through the promontory without breaching the endosteum."""

    def __init__(self, config: CochleostomyConfig) -> None:
        self.config = config

    @property
    def specimen(self) -> str:
        return "cochlea"

    def default_components(self) -> Mapping[str, str]:
        return {
            "prior": "cochlea_promontory",
            "reconstructor": "sgbm",
            "segmenter": "single_class",
            "registrar": "patch_centre",
            "detector": "classical_tip",
            "calibrator": "hybrid",
            "trajectory": "open_loop_spline",
            "perceiver": "reference_stiffness",
            "controller": "state_adaptive_drill",
        }

    def component_defaults(self) -> Mapping[str, Mapping[str, Any]]:
        return {"controller": {"gamma_th": GAMMA_TH["reference_stiffness"]}}

    def constraint(self, anatomy: Anatomy) -> TaskConstraint:
        marks = anatomy.landmarks
        site = marks[COCHLEOSTOMY_SITE]
        outline = contour.circle(self.config.diameter_mm / 2)
        return contour.window_constraint(
            anatomy, site, site - marks[ROUND_WINDOW], outline, self.config.points
        )


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            Task,
            "cochleostomy",
            Cochleostomy,
            CochleostomyConfig,
            "Cochleostomy: drill through the promontory along an axis to the endosteum.",
        )
    ]
