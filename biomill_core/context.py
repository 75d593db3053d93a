"""The evolving state of one run, kept apart from the immutable components (Drake's Context)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numpy.typing import NDArray

from biomill_core.arrays import FloatArray
from biomill_core.values import (
    BoundaryEstimate,
    MillingPlan,
    MillingSample,
    ProbeResponse,
    Uncertainty,
)


class MillingState(Enum):
    """The controller's operational states S (paper Sec. V-A), plus the fault exit."""

    OPEN = "S_open"
    PERC = "S_perc"
    REFI = "S_refi"
    TERM = "S_term"
    ABORTED = "aborted"

    @property
    def terminal(self) -> bool:
        return self in (MillingState.TERM, MillingState.ABORTED)


@dataclass
class ControlContext:
    """x_k = (d_k, Gamma_trans_k, U_k) and the bookkeeping around it, mutated by ``step``.

    ``depth_mm`` is the cumulative milled depth d_k at each path point (mm);
    ``refinement_start_mm`` is d_refi^(l), the profile at the start of refinement l, and
    ``refinement_target_mm`` the smoothed, clamped profile that refinement l mills towards.
    ``gamma_by_index`` keeps the latest Gamma_i of each probe location (path index), so
    penetrated locations keep theirs when they are no longer probed. ``layer`` is the next
    open-loop layer j. ``probes`` and ``milling`` (F/T samples taken while milling, for
    passive perceivers) are the evidence gathered so far; ``passes`` counts milling passes.
    """

    plan: MillingPlan
    state: MillingState = MillingState.OPEN
    k: int = 0
    depth_mm: FloatArray = field(default_factory=lambda: np.zeros(0))
    refinement_start_mm: FloatArray | None = None
    refinement_target_mm: FloatArray | None = None
    gamma_by_index: dict[int, float] = field(default_factory=dict)
    layer: int = 0
    probes: list[ProbeResponse] = field(default_factory=list)
    milling: list[MillingSample] = field(default_factory=list)
    passes: int = 0
    boundary: BoundaryEstimate | None = None
    uncertainty: Uncertainty | None = None
    refinement_iterations: int = 0
    surface_offset_mm: FloatArray | None = None  # measured minus planned surface, per path point
    lag_mm: FloatArray | None = None  # the burr's deflection behind its command, per path point
    thrust_n: FloatArray | None = None  # the last full refinement pass's axial thrust, per point
    through_points: NDArray[np.bool_] | None = None  # points judged through by a thrust drop
    held_since: int | None = None  # refinements done when a held region's turn came
    reprobed: bool = False  # every location probed once more before stopping (once a run)
    states: list[MillingState] = field(default_factory=list)
    fault: str | None = None

    def __post_init__(self) -> None:
        if self.depth_mm.size == 0:
            self.depth_mm = np.zeros(len(self.plan.surface_path))
        if not self.states:
            self.states.append(self.state)

    def enter(self, state: MillingState) -> None:
        self.state = state
        self.states.append(state)
