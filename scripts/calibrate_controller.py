"""Calibrate state_adaptive's refinement parameters once, on eggs the experiments never use.

Runs the window experiment's circle (r = 3 mm) with state_adaptive on seeds 3000.. (the window
experiment uses 0.., the perception calibration 1000-1007) for a coarse grid of settings (this
round: holding the lag at penetrated points, and the lag gain; earlier rounds' grids and rows are in
docs/method.md), and prints each setting's rates and the best one
(most successes, then least damage, then least simulated time). The chosen values are then
fixed as the defaults of StateAdaptiveConfig, with a comment naming this script.

    .venv/bin/python scripts/calibrate_controller.py [--eggs 4] [--seed 3000]

Each egg is ~1.5-2.5 min wall on 2 shared cores.
"""

from __future__ import annotations

import argparse
import itertools
import json
from typing import Any

from biomill_core.registry import Registry
from biomill_plugins.experiments.window import Window, WindowConfig

GRID = {"hold_penetrated_lag": (False, True), "lag_gain": (1.0, 1.7)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--eggs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=3000)
    ap.add_argument("--only", type=int, nargs="*", help="run only these grid rows (0-based)")
    args = ap.parse_args()
    if args.seed < 3000:
        raise SystemExit("calibrate on seeds >= 3000 only (0.. are the window experiment's)")
    registry = Registry.load()
    rows: list[dict[str, Any]] = []
    for row, values in enumerate(itertools.product(*GRID.values())):
        if args.only and row not in args.only:
            continue
        setting = dict(zip(GRID, values, strict=True))
        sets = tuple(f"controller.{k}={json.dumps(v)}" for k, v in setting.items())
        cfg = WindowConfig(
            trials=args.eggs,
            seed=args.seed,
            controller=("state_adaptive",),
            shape_trials=0,
            sets=sets,
        )
        res = Window(cfg).run(registry)["controllers"]["state_adaptive"]
        rows.append({**setting, **{k: res[k] for k in res if k != "trials"}})
        print(json.dumps(rows[-1]), flush=True)
    best = max(
        rows,
        key=lambda r: (r["success_rate"], -r["membrane_damage_rate"], -r["sim_minutes_mean"]),
    )
    print("best:", json.dumps(best))


if __name__ == "__main__":
    main()
