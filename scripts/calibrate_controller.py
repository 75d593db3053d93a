"""Calibrate state_adaptive's refinement parameters once, on specimens the experiments never use.

Eggs (default): the window experiment's circle (r = 3 mm) on seeds 3000.. (the window
experiment uses 0.., the perception calibration 1000-1007), for a coarse grid of settings
(this round, 2026-12-18, after the world's support became continuous in the ligament: the
clearing pass's depth; earlier rounds' grids and rows are in docs/method.md). The chosen
values become the defaults of StateAdaptiveConfig,
with a comment naming this script.

Mice (``--specimen mouse``): the cranial task's default circle on the scans the cranial
experiment does not use (sorted names [4:], rig seeds 4000.., as the mouse perception
calibration), for a grid of the refinement step, U_term and the clearing pass. The chosen
values become the mouse task's ``component_defaults``.

Each setting's rates are printed, then the best one (most successes, then least damage, then
least simulated time).

    .venv/bin/python scripts/calibrate_controller.py [--eggs 4] [--seed 3000] [--only ROW ...]
    .venv/bin/python scripts/calibrate_controller.py --specimen mouse [--scans 4] [--only ...]

Each egg is ~1.5-2.5 min wall on 2 shared cores, each mouse ~2.5 min.
"""

from __future__ import annotations

import argparse
import itertools
import json
from collections.abc import Mapping, Sequence
from typing import Any

from biomill_core.paths import maga2017_dir
from biomill_core.registry import Registry
from biomill_plugins.datasets.maga2017 import list_targets
from biomill_plugins.experiments.cranial import CranialConfig
from biomill_plugins.experiments.trials import run_trial, summarise
from biomill_plugins.experiments.window import Window, WindowConfig

GRID: dict[str, tuple[Any, ...]] = {"clearing_pass_mm": (0.01, 0.02, 0.03)}
MOUSE_GRID: dict[str, tuple[Any, ...]] = {
    "refine_step_mm": (0.005, 0.01),
    "u_term": (0.26, 0.3),  # 0.06 and 0.1 before sigma_g entered U_k (sigma_g 1 on every scan)
    "clearing_pass_mm": (0.0, 0.01),
}
MOUSE_SEED = 4000


def eggs(registry: Registry, sets: Sequence[str], n: int, seed: int) -> Mapping[str, Any]:
    cfg = WindowConfig(
        trials=n, seed=seed, controller=("state_adaptive",), shape_trials=0, sets=tuple(sets)
    )
    res: Mapping[str, Any] = Window(cfg).run(registry)["controllers"]["state_adaptive"]
    return res


def mice(registry: Registry, sets: Sequence[str], n: int) -> Mapping[str, Any]:
    root = maga2017_dir(None)
    # the cranial experiment's scans (the first by name) are never calibrated on
    names = sorted(r.name for r in list_targets(root))[CranialConfig().scans :][:n]
    base = ["task.name=mouse_cranial_window", "recorder.name=null", f"backend.targets_dir={root}"]
    trials = [
        run_trial(registry, [*base, *sets, f"backend.scan={name}"], MOUSE_SEED + k)
        for k, name in enumerate(names)
    ]
    out = dict(summarise(trials))
    out["per_scan"] = {name: t.outcome for name, t in zip(names, trials, strict=True)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--specimen", choices=("egg", "mouse"), default="egg")
    ap.add_argument("--eggs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=3000)
    ap.add_argument("--scans", type=int, default=4, help="mouse calibration scans (of 12)")
    ap.add_argument("--only", type=int, nargs="*", help="run only these grid rows (0-based)")
    args = ap.parse_args()
    if args.specimen == "egg" and args.seed < 3000:
        raise SystemExit("calibrate on seeds >= 3000 only (0.. are the window experiment's)")
    registry = Registry.load()
    grid = GRID if args.specimen == "egg" else MOUSE_GRID
    rows: list[dict[str, Any]] = []
    for row, values in enumerate(itertools.product(*grid.values())):
        if args.only and row not in args.only:
            continue
        setting = dict(zip(grid, values, strict=True))
        sets = [f"controller.{k}={json.dumps(v)}" for k, v in setting.items()]
        if args.specimen == "egg":
            res = eggs(registry, sets, args.eggs, args.seed)
        else:
            res = mice(registry, sets, args.scans)
        rows.append({"row": row, **setting, **{k: res[k] for k in res if k != "trials"}})
        print(json.dumps(rows[-1]), flush=True)
    best = max(
        rows,
        key=lambda r: (r["success_rate"], -r["membrane_damage_rate"], -r["sim_minutes_mean"]),
    )
    print("best:", json.dumps(best))


if __name__ == "__main__":
    main()
