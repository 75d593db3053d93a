"""Calibrate the world's two fitted numbers against Table IV: the thrust line load p and the
amplitude a of the arm's gear transmission error.

The paper's Table IV (eggs, open-loop circles r = 2 mm) gives, at commanded depths
0.06 / 0.09 / 0.12 mm, the mean depth error 0.000 / 0.005 / 0.008 mm (commanded minus
realised, positive = shallower) and the RMSE 0.027 / 0.027 / 0.025 mm. This script mills those
circles in the full MuJoCo world (``biomill_hardware.stats.open_loop_depth_errors``: servoed
arm with its gears' error, runout, compliance, thrust) on eggs the experiments never use
(seeds ``--seed ..``, default 1000-1005), for (p, a) on a grid, and prints the pair whose six
figures are closest (least squares) to the paper's. p moves the means (deeper thrust
deflection), a the point-wise scatter (it has zero mean over the robot's configurations).
The chosen values then go, fixed, into ``biomill_hardware.material.params.LINE_LOAD_N_PER_MM``
and ``biomill_hardware.mujoco.robot.TRANSMISSION_ERROR_RAD``.

    .venv/bin/python scripts/calibrate_line_load.py [--eggs 6] [--seed 1000]
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from biomill_hardware.mujoco import robot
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
    ap.add_argument("--p", type=float, nargs="+", default=[2, 2.5, 3, 4])
    ap.add_argument("--a", type=float, nargs="+", default=[0.0, 5e-5, 1e-4, 1.2e-4, 1.5e-4])
    args = ap.parse_args()
    seeds = list(range(args.seed, args.seed + args.eggs))
    rows = []
    for a in args.a:
        robot.TRANSMISSION_ERROR_RAD = a  # read at rig construction (TransmissionError.of_robot)
        for p in args.p:
            res = errors_at(p, seeds)
            cost = sum(
                (res[d][0] - TABLE_IV_MEAN_MM[d]) ** 2 + (res[d][1] - TABLE_IV_RMSE_MM[d]) ** 2
                for d in COMMANDED_DEPTHS_MM
            )
            row = {"p": p, "a_rad": a, "cost": cost}
            rows.append({**row, **{f"{d:.2f}": res[d] for d in COMMANDED_DEPTHS_MM}})
            print(json.dumps(rows[-1]), flush=True)
    best = min(rows, key=lambda r: r["cost"])
    print(json.dumps({"best": best, "seeds": [seeds[0], seeds[-1]]}))


if __name__ == "__main__":
    main()
