"""Running many procedures the same way: one run per (configuration, seed), outcome rates.

Shared by the window and cranial experiments. Every method sees the same specimens: a trial's
specimen depends only on its seed, never on the method.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from biomill_core import recording
from biomill_core.config import RunConfig, apply_overrides, resolve
from biomill_core.registry import Registry
from biomill_core.runloop import (
    CONTROL_ROLES,
    RunReport,
    build,
    run_procedure,
    run_procedures,
    with_control_of,
)
from biomill_plugins.experiments.stats import clopper_pearson

OUTCOMES = ("success", "membrane_damage", "incomplete", "aborted", "error")
"""``error``: the trial raised (a defect, not an outcome of the method); its message is its
fault."""


@dataclass(frozen=True)
class Trial:
    """One run's result."""

    seed: int
    outcome: str
    refinement_iterations: int
    sim_minutes: float
    wall_seconds: float
    fault: str | None
    states: tuple[str, ...]
    evaluation: dict[str, Any] | None = None
    """The evaluator's figures (simulation: overcut, damage events, ligament breaks)."""

    def row(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "outcome": self.outcome,
            "refinement_iterations": self.refinement_iterations,
            "sim_minutes": self.sim_minutes,
            "wall_seconds": self.wall_seconds,
            "fault": self.fault,
            "states": list(self.states),
            "evaluation": None
            if self.evaluation is None
            else {
                k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                for k, v in self.evaluation.items()
            },
        }

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> Trial:
        """A trial read back from its :meth:`row` (a results file)."""
        ev = row.get("evaluation")
        return cls(
            seed=int(row["seed"]),
            outcome=str(row["outcome"]),
            refinement_iterations=int(row["refinement_iterations"]),
            sim_minutes=float(row["sim_minutes"]),
            wall_seconds=float(row["wall_seconds"]),
            fault=row.get("fault"),
            states=tuple(row.get("states", ())),
            evaluation=None
            if ev is None
            else {k: (float("nan") if v is None else v) for k, v in ev.items()},
        )

    @classmethod
    def failed(cls, seed: int, error: str) -> Trial:
        return cls(seed, "error", 0, 0.0, 0.0, error, ())

    def outcome_at(self, damage_tol_mm: float) -> str:
        """The outcome had the spinning burr cut the membrane only past ``damage_tol_mm``
        below the inner boundary (the controller never sees the tolerance, so the run itself
        is the same): how the outcome depends on that modelling choice."""
        ev = self.evaluation
        if ev is None or "max_overcut_mm" not in ev:
            return self.outcome
        damaged = ev["max_overcut_mm"] > damage_tol_mm or ev.get("probe_damage_events", 0) > 0
        if damaged:
            return "membrane_damage"
        if self.fault is not None:
            return "aborted"
        return "success" if ev.get("detachable") else "incomplete"


def run_trial(registry: Registry, overrides: Sequence[str], seed: int) -> Trial:
    return trial_of(seed, run_report(registry, overrides, seed)[1])


def run_report(
    registry: Registry, overrides: Sequence[str], seed: int
) -> tuple[RunConfig, RunReport]:
    """One procedure of a campaign: its config and its report (a signal stops the campaign)."""
    cfg = resolve(registry, apply_overrides({}, [*overrides, f"seed={seed}"]))
    components = build(registry, cfg)
    components.recorder.properties(recording.describe(cfg))
    report = run_procedure(components, cfg.seed)
    if report.interrupted is not None:
        raise KeyboardInterrupt  # the run stopped safely; the campaign stops, unrecorded
    return cfg, report


def run_shared(registry: Registry, variants: Sequence[Sequence[str]], seed: int) -> list[Trial]:
    """Runs of one specimen that differ only in ``CONTROL_ROLES``, their stages before
    control run once (``run_procedures``); the trials in ``variants`` order."""
    cfgs = [resolve(registry, apply_overrides({}, [*o, f"seed={seed}"])) for o in variants]
    first = cfgs[0]
    shared = [r for r in first.components if r not in CONTROL_ROLES]
    for cfg in cfgs[1:]:
        differ = [r for r in shared if cfg.components.get(r) != first.components[r]]
        if cfg.task != first.task or differ:
            raise ValueError(
                "runs that share their stages may differ only in "
                f"{', '.join(CONTROL_ROLES)}; these differ in {', '.join(differ) or 'task'}"
            )
    built = build(registry, first)
    variants_c = [built, *(with_control_of(registry, built, cfg) for cfg in cfgs[1:])]
    for cfg, comp in zip(cfgs, variants_c, strict=True):
        comp.recorder.properties(recording.describe(cfg))
    reports = run_procedures(variants_c, first.seed)
    if any(r.interrupted is not None for r in reports):
        raise KeyboardInterrupt
    return [trial_of(seed, r) for r in reports]


def trial_of(seed: int, report: RunReport, evaluation: dict[str, Any] | None = None) -> Trial:
    """A campaign's row of one run; ``evaluation`` replaces the report's (judged further)."""
    return Trial(
        seed=seed,
        outcome=report.outcome,
        refinement_iterations=report.refinement_iterations,
        sim_minutes=report.sim_seconds / 60.0,
        wall_seconds=report.wall_seconds,
        fault=report.fault,
        states=tuple(s.value for s in report.states),
        evaluation=report.evaluation if evaluation is None else evaluation,
    )


def summarise(trials: Sequence[Trial]) -> dict[str, Any]:
    """Rates as fractions in [0, 1], means over all trials, and the trials themselves."""
    n = len(trials)
    count = {o: sum(t.outcome == o for t in trials) for o in OUTCOMES}
    rate = {o: count[o] / n if n else 0.0 for o in OUTCOMES}
    return {
        "success_rate": rate["success"],
        "membrane_damage_rate": rate["membrane_damage"],
        "incomplete_rate": rate["incomplete"],
        "aborted_rate": rate["aborted"],
        "error_rate": rate["error"],
        # 95 % Clopper-Pearson intervals; the unit of sampling is the trial (one specimen)
        **{f"{o}_ci95": list(clopper_pearson(count[o], n)) for o in OUTCOMES},
        "refinement_iterations_mean": float(np.mean([t.refinement_iterations for t in trials]))
        if n
        else 0.0,
        "sim_minutes_mean": float(np.mean([t.sim_minutes for t in trials])) if n else 0.0,
        "wall_seconds_mean": float(np.mean([t.wall_seconds for t in trials])) if n else 0.0,
        "trials": n,
        "per_trial": [t.row() for t in trials],
    }


def table(rows: dict[str, dict[str, Any]], title: str) -> str:
    head = f"{title:<22} {'n':>3} {'success [95 % CI]':>17} {'damage':>8} {'incompl.':>8}"
    head += f" {'aborted':>8} {'iters':>6} {'sim min':>8}"
    lines = [head]
    for name, r in rows.items():
        lo, hi = r.get("success_ci95", (0.0, 1.0))
        ci = f"{r['success_rate']:.0%} [{lo:.0%}-{hi:.0%}]"
        lines.append(
            f"{name:<22} {r['trials']:>3} {ci:>17} "
            f"{r['membrane_damage_rate']:>8.0%} {r['incomplete_rate']:>8.0%} "
            f"{r['aborted_rate']:>8.0%} {r['refinement_iterations_mean']:>6.2f} "
            f"{r['sim_minutes_mean']:>8.1f}"
        )
    return "\n".join(lines)
