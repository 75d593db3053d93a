"""``biomill experiment cranial``: the paper's Experiment V (in vivo mouse cranial windows), in
simulation.

Every geometry of the mouse task (circle, obround, square and the large circle across the
sagittal suture) is milled autonomously on each of the first ``scans`` CT scans of
``targets`` (maga2017 layout; or of those named by ``scan``), with the task's default
components (the paper's pipeline: stereo, segmentation, semantic registration, hybrid
calibration, state-adaptive control).
Outcomes come from each scan's truth (the backend's evaluator). The paper: 15 of 15 windows
succeeded, 8.0-46.5 min each.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from biomill_core.component import ComponentSpec
from biomill_core.config import apply_overrides, resolve
from biomill_core.errors import InputError
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Experiment
from biomill_core.paths import maga2017_dir
from biomill_core.registry import Registry
from biomill_plugins.datasets.maga2017 import list_targets
from biomill_plugins.experiments.campaign import CampaignOptions, Job, run_campaign, write_result
from biomill_plugins.experiments.trials import summarise, table

GEOMETRIES = ("circle", "obround", "square", "cross_suture_circle")
DURA_TOLERANCES_MM = (0.005, 0.010, 0.015, 0.030)
"""Dura-cut tolerances the outcome is re-scored at (the world's is 15 um, a modelling choice:
``params.DAMAGE_TOL_FRACTION`` x ``MEMBRANE_MM``)."""


@dataclass(frozen=True)
class CranialConfig(CampaignOptions):
    """``targets``: maga2017-layout directory ("" = the shared one); ``scan``: only these of
    its scans, by name (default: every one); ``scans``: how many of them (in name order, 0 =
    all); ``geometry``: which window shapes; ``sets``: extra ``role.param=value`` overrides
    applied to every run. Rig seeds are ``seed`` + a scan's place in the name order of the
    chosen ones, so a calibration or development set is chosen by name without a directory
    of its own."""

    targets: str = ""
    scan: tuple[str, ...] = ()
    scans: int = 4
    geometry: tuple[str, ...] = GEOMETRIES
    controller: str = "state_adaptive"
    seed: int = 2000  # rig seeds (holder pose, noise); never used to calibrate parameters
    sets: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.scans < 0:
            raise ValueError(f"scans must be >= 0 (0 = all), got {self.scans}")
        if self.scans and len(set(self.scan)) > self.scans:
            raise ValueError(
                f"scans {self.scans} keeps only the first {self.scans} of the"
                f" {len(set(self.scan))} scans named; name fewer or set scans to 0"
            )
        bad = [g for g in self.geometry if g not in GEOMETRIES]
        if bad or not self.geometry:
            raise ValueError(f"geometry {bad or '()'} is not valid; valid: {', '.join(GEOMETRIES)}")


def _unseen(registry: Registry, base: list[str], names: list[str]) -> dict[str, tuple[str, ...]]:
    """Per scan, the override that leaves it out of the prior's population (none where the
    population does not name it): a prior learned from the specimen would have seen its
    truth, so each scan is milled with the population less itself (leave one out)."""
    prior = resolve(registry, apply_overrides({}, base)).components["prior"].config
    population: tuple[str, ...] = getattr(prior, "population", ())
    out: dict[str, tuple[str, ...]] = {}
    for name in names:
        if name in population:
            rest = ", ".join(f'"{s}"' for s in population if s != name)
            out[name] = (f"prior.population=[{rest}]",)
    return out


class Cranial(Experiment):
    """Mouse cranial windows of every geometry on real CT scans."""

    def __init__(self, config: CranialConfig) -> None:
        self.config = config

    def run(self, registry: Registry) -> Mapping[str, Any]:
        c = self.config
        root = maga2017_dir(c.targets or None)
        names = sorted(r.name for r in list_targets(root))
        if not names:
            raise InputError(f"no targets in {str(root)!r}")
        unknown = sorted(set(c.scan) - set(names))
        if unknown:
            raise InputError(
                f"scan {', '.join(unknown)} is not in {str(root)!r}; valid: {', '.join(names)}"
            )
        names = [n for n in names if n in c.scan] if c.scan else names
        names = names[: c.scans] if c.scans else names
        base = [
            "task.name=mouse_cranial_window",
            f"controller.name={c.controller}",
            "recorder.name=null",
            f"backend.targets_dir={root}",
            *c.sets,
        ]
        unseen = _unseen(registry, base, names)
        jobs = {
            (g, name): Job(
                f"{g}/{name}",
                (*base, *unseen.get(name, ()), f"task.shape={g}", f"backend.scan={name}"),
                c.seed + k,
            )
            for g in c.geometry
            for k, name in enumerate(names)
        }
        done = run_campaign(registry, "cranial", c, list(jobs.values()))
        geometries: dict[str, Any] = {}
        for g in c.geometry:
            trials = [done[jobs[g, name].key] for name in names]
            per_scan = {name: t.outcome for name, t in zip(names, trials, strict=True)}
            geometries[g] = {**summarise(trials), "per_scan": per_scan}
        every = list(done.values())
        sensitivity = {
            f"{tol * 1e3:.0f}um": {
                "success": sum(t.outcome_at(tol) == "success" for t in every),
                "membrane_damage": sum(t.outcome_at(tol) == "membrane_damage" for t in every),
                "trials": len(every),
            }
            for tol in DURA_TOLERANCES_MM
        }
        result = {
            "geometries": geometries,
            "targets": len(names),
            "scans": names,
            "dura_tolerance_sensitivity": sensitivity,
        }
        write_result(c, result)
        return result

    def report(self, result: Mapping[str, Any]) -> str:
        return table(result["geometries"], f"cranial, {result['targets']} scans")


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            Experiment,
            "cranial",
            Cranial,
            CranialConfig,
            "Experiment V: mouse cranial windows of every geometry on the CT scans.",
        )
    ]
