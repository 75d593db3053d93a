"""Calibrate the cochleostomy's breakthrough thresholds on cochlea seeds 2000-2005.

The rule, written before the first run (docs/method.md, "Cochleostomy: calibration"):

1. Each calibration seed is drilled by ``state_adaptive_drill`` with the perceiver under
   calibration and detection off (passive: ``drop_full`` 1 and Gamma_th 1; active: Gamma_th
   1), through the same pipeline as the experiment, until three perceptions after the cap
   broke out (fracture). Every perception is labelled from the truth: before the break
   (negative) or the first one after it (positive).
2. The perceiver's index (passive: the joint fall of thrust and torque; active: Gamma of
   ``reference_stiffness``) gives n- = the largest index over the negatives and p+ = the
   smallest over the positives. The threshold on the index is their midpoint if n- < p+,
   else p+ (catch every breakthrough; early stops are then accepted).
3. Passive: Gamma_th stays 0.5 and drop_full = 2 x threshold. Active: Gamma_th = threshold.
   (2 x threshold exceeds drop_full's range, so in practice drop_full 1 and Gamma_th = the
   threshold for both; docs/method.md, "Calibration".)

Usage: ``calibrate_cochleostomy.py [PERCEIVER ...] [--set=KEY=VALUE ...]`` (the overrides
apply to every run, e.g. ``--set=controller.refine_feed_mm_s=0.005``). Prints the labelled
indices and the chosen values as JSON. An evaluator's script: it reads
the simulator's truth, which no plugin does.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from biomill_core.config import apply_overrides, resolve
from biomill_core.context import MillingState
from biomill_core.registry import Registry
from biomill_core.runloop import build, run_procedure
from biomill_hardware.mujoco.backend import workpiece_of
from biomill_plugins.controllers.drill import StateAdaptiveDrill

SEEDS = range(2000, 2006)
COMMON = ["task.name=cochleostomy", "recorder.name=null", "calibrator.name=oracle_calibrator"]
SETS = {
    # detection off: the feed is not watched either (the watch only ends a detecting layer)
    "force_breakthrough": [
        "perceiver.name=force_breakthrough",
        "perceiver.drop_full=1.0",
        "controller.gamma_th=1.0",
        "controller.watch_feed=false",
    ],
    "reference_stiffness": ["perceiver.name=reference_stiffness", "controller.gamma_th=1.0"],
}


def labelled(
    registry: Registry, perceiver: str, seed: int, extra: list[str]
) -> list[tuple[float, bool]]:
    """(index, cap broken) of every perception of one run; ``extra``: more overrides."""
    sets = [*COMMON, *SETS[perceiver], *extra, f"seed={seed}"]
    cfg = resolve(registry, apply_overrides({}, sets))
    comp = build(registry, cfg)
    seen: list[tuple[float, bool]] = []
    after = [0]
    base_step = StateAdaptiveDrill.step

    def step(self: StateAdaptiveDrill, context: Any, rig: Any, perc: Any, rec: Any) -> None:
        judging = context.state is MillingState.PERC
        base_step(self, context, rig, perc, rec)
        if judging and context.boundary is not None:
            broken = bool(workpiece_of(rig).cap_broken)
            seen.append((float(context.boundary.gamma_trans), broken))
            after[0] += broken
            if after[0] >= 3 and not context.state.terminal:
                context.enter(MillingState.TERM)

    StateAdaptiveDrill.step = step  # type: ignore[method-assign,assignment]
    try:
        run_procedure(comp, seed)
    finally:
        StateAdaptiveDrill.step = base_step  # type: ignore[method-assign]
    return seen


def threshold(rows: list[list[tuple[float, bool]]]) -> dict[str, Any]:
    neg = [g for run in rows for g, b in run if not b]
    pos = [next(g for g, b in run if b) for run in rows if any(b for _, b in run)]
    n_max = max(neg) if neg else 0.0
    p_min = min(pos) if pos else 1.0
    th = 0.5 * (n_max + p_min) if n_max < p_min else p_min
    return {"negatives_max": n_max, "positives_min": p_min, "threshold": th, "runs": len(rows)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("perceivers", nargs="*", metavar="PERCEIVER", help=", ".join(SETS))
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override for every run"
    )
    args = parser.parse_args()
    unknown = [p for p in args.perceivers if p not in SETS]
    if unknown:
        parser.error(f"unknown perceiver {unknown[0]!r}; valid: {', '.join(SETS)}")
    registry = Registry.load()
    extra: list[str] = args.set
    which: list[str] = args.perceivers or list(SETS)
    out: dict[str, Any] = {}
    for name in which:
        rows = []
        for s in SEEDS:
            rows.append(labelled(registry, name, s, extra))
            print(
                json.dumps({name: s, "seen": [[round(g, 3), b] for g, b in rows[-1]]}), flush=True
            )
        res = threshold(rows)
        if name == "force_breakthrough":
            res["drop_full"] = float(np.clip(2.0 * res["threshold"], 0.01, 1.0))
        else:
            res["gamma_th"] = float(np.clip(res["threshold"], 0.01, 1.0))
        res["per_seed"] = {
            str(s): [[round(g, 4), b] for g, b in run] for s, run in zip(SEEDS, rows, strict=True)
        }
        out[name] = res
        print(json.dumps({name: {k: v for k, v in res.items() if k != "per_seed"}}), flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
