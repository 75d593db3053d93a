"""Calibrate the world's one fitted number, the thrust line load p, against Table IV.

The paper's Table IV (eggs, open-loop circles r = 2 mm) gives the mean depth error at
commanded depths 0.06 / 0.09 / 0.12 mm: 0.000 / 0.005 / 0.008 mm (commanded minus realised,
positive = shallower). This script mills those circles in the full MuJoCo world
(``biomill_hardware.stats.open_loop_depth_errors``: servoed arm, runout, compliance, thrust)
on eggs the experiments never use (seeds ``--seed ..``, default 1000-1005), for line loads p
on a grid, and prints the p whose three mean errors are closest (least squares) to the
paper's. The RMSE at that p is printed as a check, not fitted. The chosen value then goes,
fixed, into ``biomill_hardware.material.params.LINE_LOAD_N_PER_MM``.

    .venv/bin/python scripts/calibrate_line_load.py [--eggs 6] [--seed 1000]
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from biomill_hardware.specimens import make_specimen
from biomill_hardware.stats import COMMANDED_DEPTHS_MM, open_loop_depth_errors

TABLE_IV_MEAN_MM = {0.06: 0.000, 0.09: 0.005, 0.12: 0.008}
TABLE_IV_RMSE_MM = {0.06: 0.027, 0.09: 0.027, 0.12: 0.025}


def errors_at(p: float, seeds: list[int]) -> dict[float, tuple[float, float]]:
    out = {}
    for d in COMMANDED_DEPTHS_MM:
        errs = []
        for s in seeds:
            truth = make_specimen("egg", s)
            material = dataclasses.replace(truth.material, line_load_n_per_mm=p)
            errs.append(open_loop_depth_errors(dataclasses.replace(truth, material=material), d, s))
        e = np.concatenate(errs)
        out[d] = (float(np.mean(e)), float(np.sqrt(np.mean(e**2))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--eggs", type=int, default=6)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--grid", type=float, nargs="+", default=[0.5, 1, 2, 3, 4, 5, 6, 8])
    args = ap.parse_args()
    seeds = list(range(args.seed, args.seed + args.eggs))
    rows = []
    for p in args.grid:
        res = errors_at(p, seeds)
        cost = sum((res[d][0] - TABLE_IV_MEAN_MM[d]) ** 2 for d in COMMANDED_DEPTHS_MM)
        rows.append({"p": p, "cost": cost, **{f"{d:.2f}": res[d] for d in COMMANDED_DEPTHS_MM}})
        print(json.dumps(rows[-1]), flush=True)
    best = min(rows, key=lambda r: r["cost"])
    print(json.dumps({"best_p_n_per_mm": best["p"], "seeds": [seeds[0], seeds[-1]], **best}))


if __name__ == "__main__":
    main()
