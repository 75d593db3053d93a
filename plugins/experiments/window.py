"""``biomill experiment window``: the paper's Table V (Experiment IV) in simulation.

Eggshell windows, r = 3 mm, ``trials`` specimens, each milled by every controller on the same
specimen seeds; then squares and triangles with L = 4 mm (``shape_trials`` each) by the
proposed controller. Outcomes come from the simulator's truth (the backend's evaluator).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any

from annotated_types import Ge, Le

from biomill_core.component import ComponentSpec
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Experiment
from biomill_core.registry import Registry
from biomill_plugins.experiments.campaign import CampaignOptions, Job, run_campaign, write_result
from biomill_plugins.experiments.trials import summarise, table


@dataclass(frozen=True)
class WindowConfig(CampaignOptions):
    """``sets`` are extra ``role.param=value`` overrides applied to every run."""

    trials: Annotated[int, Ge(1), Le(100_000)] = 20
    seed: int = 0  # specimens 0..; parameters are calibrated on seeds >= 1000 only
    controller: tuple[str, ...] = ("open_loop", "state_adaptive")
    radius_mm: float = 3.0
    shape_trials: Annotated[int, Ge(0), Le(100_000)] = 5
    shape_controller: str = "state_adaptive"
    calibrator: str = ""  # empty: the task's default (the paper's hybrid)
    sets: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.trials < 1 or self.shape_trials < 0:
            raise ValueError("trials must be >= 1 and shape_trials >= 0")


class Window(Experiment):
    """Open-loop vs state-adaptive window creation on the same simulated eggs."""

    def __init__(self, config: WindowConfig) -> None:
        self.config = config

    def _base(self) -> list[str]:
        c = self.config
        base = ["task.name=eggshell", "recorder.name=null"]
        if c.calibrator:
            base.append(f"calibrator.name={c.calibrator}")
        return [*base, *c.sets]

    def run(self, registry: Registry) -> Mapping[str, Any]:
        c = self.config
        circle = [*self._base(), "task.shape=circle", f"task.radius_mm={c.radius_mm}"]
        groups: dict[str, list[Job]] = {
            name: [
                Job(
                    f"{name}/{c.seed + i}",
                    (*circle, f"controller.name={name}"),
                    c.seed + i,
                    share=f"circle/{c.seed + i}",  # one egg's stages before control, once
                )
                for i in range(c.trials)
            ]
            for name in c.controller
        }
        shape_seeds = [c.seed + 500 + i for i in range(c.shape_trials)]
        for shape in ("square", "triangle") if c.shape_trials else ():
            sets = (
                *self._base(),
                f"task.shape={shape}",
                "task.side_mm=4.0",
                f"controller.name={c.shape_controller}",
            )
            groups[shape] = [Job(f"{shape}/{s}", sets, s) for s in shape_seeds]
        done = run_campaign(registry, "window", c, [j for js in groups.values() for j in js])
        per = {g: summarise([done[j.key] for j in js]) for g, js in groups.items()}
        shapes = {
            g: {"controller": c.shape_controller, **per[g]} for g in groups if g not in c.controller
        }
        result = {
            "controllers": {g: per[g] for g in c.controller},
            "shapes": shapes,
            "radius_mm": c.radius_mm,
        }
        write_result(c, result)
        return result

    def report(self, result: Mapping[str, Any]) -> str:
        out = [table(result["controllers"], f"circle r={result['radius_mm']} mm")]
        if result["shapes"]:
            out.append(table(result["shapes"], "L = 4 mm shapes"))
        return "\n\n".join(out)


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            Experiment,
            "window",
            Window,
            WindowConfig,
            "Table V: eggshell windows, open loop vs state adaptive, same specimens.",
        )
    ]
