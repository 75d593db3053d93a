"""Calibrate the boundary-perception thresholds once, on eggs the experiment never uses.

Runs the protocol of ``biomill experiment perception`` (plugins/experiments/perception.py) on
eggs of seeds ``--seed .. --seed + --eggs - 1`` (default 1000-1007; the experiment uses 0-19)
and prints:
* Gamma_th for relative_stiffness: the paper uses one Gamma_th both per location (Gamma_i)
  and for the whole structure (Gamma_trans), so the threshold maximises the mean of the local
  and the global balanced accuracies (balanced accuracy: the mean of the true-positive and
  true-negative rates), among the midpoints between neighbouring observed values;
* the absolute-stiffness threshold (N/mm) of absolute_stiffness_vote [lin2025]: the threshold
  on K_end chosen the same way (a location is penetrated when K_end < threshold);
* Gamma_th for reference_stiffness, chosen as for relative_stiffness, each state judged with
  its egg's probes so far (the reference is the first state's).
The chosen values then go, fixed, into the defaults of PerceptionExperimentConfig.gamma_th,
.reference_gamma_th, AbsoluteConfig.threshold_n_per_mm and StateAdaptiveConfig.gamma_th (the
controller's perceiver is reference_stiffness).

    MUJOCO_GL=egl .venv/bin/python scripts/calibrate_perception.py [--eggs 8] [--seed 1000]

``--specimen mouse`` runs the protocol on the mouse scans the cranial experiment does not use
(it takes the first ``CranialConfig.scans`` by name; these are the rest), rig seeds ``--seed``
.. (default 4000), the groove a circle of ``--radius`` (default 1.5 mm, the mouse task's)
about ``MOUSE_SITE_MM``, ``--probes`` locations ``--inset`` inward. It also prints how the
knee of the unsupported flap (the first force past which the stiffness drops) compares
with the probes' forces, and how many probe readings pushed a loose flap past the safe force.

    MUJOCO_GL=egl .venv/bin/python scripts/calibrate_perception.py --specimen mouse \
        [--inset 0.8] [--probes 8] [--radius 1.5] [--max-force 1.0]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from numpy.typing import NDArray

from biomill_core.interfaces import BoundaryPerceiver
from biomill_core.paths import maga2017_dir
from biomill_plugins.datasets.maga2017 import list_targets
from biomill_plugins.experiments.cranial import CranialConfig
from biomill_plugins.experiments.perception import (
    PerceptionExperimentConfig,
    StateRecord,
    histories,
    run_egg,
    run_mouse,
)
from biomill_plugins.perception.stiffness import (
    AbsoluteConfig,
    ReferenceStiffness,
    RelativeConfig,
    RelativeStiffness,
    start_end_stiffness,
)


def best_threshold(
    values: NDArray[np.float64], positive: NDArray[np.bool_], positive_above: bool
) -> float:
    """The cut between sorted neighbouring values with the best balanced accuracy."""
    v = np.unique(values)
    cuts = np.r_[v[0] - 1e-6, 0.5 * (v[1:] + v[:-1]), v[-1] + 1e-6]
    best, best_cut = -1.0, float(cuts[0])
    for cut in cuts:
        pred = values >= cut if positive_above else values < cut
        tpr = np.mean(pred[positive]) if positive.any() else 0.0
        tnr = np.mean(~pred[~positive]) if (~positive).any() else 0.0
        score = 0.5 * (tpr + tnr)
        if score > best:
            best, best_cut = float(score), float(cut)
    return best_cut


def balanced(predicted: NDArray[np.bool_], truth: NDArray[np.bool_]) -> float:
    """Mean of the true-positive and true-negative rates (a rate with no cases counts 1)."""
    tpr = float(predicted[truth].mean()) if bool(truth.any()) else 1.0
    tnr = float((~predicted[~truth]).mean()) if bool((~truth).any()) else 1.0
    return 0.5 * (tpr + tnr)


def gammas(
    perceiver: BoundaryPerceiver, records: list[StateRecord]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Every location's Gamma_i and every state's Gamma_trans, each state judged with its
    egg's probes so far, as a controller gathers them."""
    ests = [perceiver.estimate(h, []) for h in histories(records)]
    local: NDArray[np.float64] = np.concatenate([e.gamma_i for e in ests])
    glob: NDArray[np.float64] = np.array([e.gamma_trans for e in ests])
    return local, glob


def shared_threshold(
    local: NDArray[np.float64],
    penetrated: NDArray[np.bool_],
    glob: NDArray[np.float64],
    detachable: NDArray[np.bool_],
) -> float:
    """The one Gamma_th (local and global, as the paper) with the best mean of the two
    balanced accuracies, among the midpoints between neighbouring observed values."""
    cuts = np.unique(np.r_[local, glob])
    cuts = 0.5 * (cuts[1:] + cuts[:-1])
    score = [balanced(local >= c, penetrated) + balanced(glob >= c, detachable) for c in cuts]
    return float(cuts[int(np.argmax(score))])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--specimen", choices=("egg", "mouse"), default="egg")
    ap.add_argument("--eggs", type=int, default=8)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--inset", type=float, help="probe inset, mm (default: the experiment's)")
    ap.add_argument("--probes", type=int, help="probe locations (default: egg 6, mouse 8)")
    ap.add_argument("--radius", type=float, help="groove radius, mm (egg 3.0, mouse 1.5)")
    ap.add_argument("--max-force", type=float, help="probe force limit, N (default 1.0)")
    args = ap.parse_args()
    mouse = args.specimen == "mouse"
    base = PerceptionExperimentConfig()
    cfg = PerceptionExperimentConfig(
        n_probes=args.probes or (8 if mouse else base.n_probes),
        sectors=8 if mouse else base.sectors,
        contour_radius_mm=args.radius or (1.5 if mouse else base.contour_radius_mm),
        probe_inset_mm=args.inset if args.inset is not None else base.probe_inset_mm,
        # the vault slopes by up to ~30 deg at the window's flank: a 0.5 mm ball touches its
        # uphill side up to ~80 um above the cell under its centre
        approach_offset_mm=0.1 if mouse else base.approach_offset_mm,
        probe_max_force_n=args.max_force or base.probe_max_force_n,
    )
    window = AbsoluteConfig().window
    records: list[StateRecord] = []
    if mouse:
        names = sorted(r.name for r in list_targets(maga2017_dir(None)))[CranialConfig().scans :]
        seed0 = 4000 if args.seed is None else args.seed
        for j, name in enumerate(names):
            records.extend(run_mouse(seed0 + j, name, cfg))
    else:
        seed0 = 1000 if args.seed is None else args.seed
        names = [str(s) for s in range(seed0, seed0 + args.eggs)]
        for s in range(seed0, seed0 + args.eggs):
            records.extend(run_egg(s, cfg))
    k = np.array([start_end_stiffness(p, window)[1] for r in records for p in r.probes])
    t: NDArray[np.bool_] = np.array([p for r in records for p in r.penetrated], dtype=bool)
    neg: NDArray[np.bool_] = np.logical_not(t)
    dt: NDArray[np.bool_] = np.array([r.detachable for r in records], dtype=bool)
    g, gt = gammas(RelativeStiffness(RelativeConfig()), records)
    gamma_th = shared_threshold(g, t, gt, dt)
    rg, rt = gammas(ReferenceStiffness(RelativeConfig()), records)
    ref_th = shared_threshold(rg, t, rt, dt)
    out = {
        "specimen": args.specimen,
        "specimens": names,
        "seeds": [seed0, seed0 + len(names) - 1],
        "probe_inset_mm": cfg.probe_inset_mm,
        "probe_max_force_n": cfg.probe_max_force_n,
        "probe_damage_events": int(sum(r.probe_damage_events for r in records)),
        "probes": len(t),
        "penetrated": int(t.sum()),
        "gamma_th": round(gamma_th, 4),
        "gamma_th_local_balanced_accuracy": round(balanced(g >= gamma_th, t), 4),
        "gamma_th_global_balanced_accuracy": round(balanced(gt >= gamma_th, dt), 4),
        "states": len(gt),
        "detachable_states": int(dt.sum()),
        "reference_gamma_th": round(ref_th, 4),
        "reference_local_balanced_accuracy": round(balanced(rg >= ref_th, t), 4),
        "reference_global_balanced_accuracy": round(balanced(rt >= ref_th, dt), 4),
        "reference_gamma_intact_median": float(np.median(rg[neg])) if bool(neg.any()) else None,
        "reference_gamma_penetrated_median": float(np.median(rg[t])) if bool(t.any()) else None,
        "absolute_threshold_n_per_mm": round(best_threshold(k, t, False), 3),
        "gamma_intact_median": float(np.median(g[neg])) if bool(neg.any()) else None,
        "gamma_penetrated_median": float(np.median(g[t])) if bool(t.any()) else None,
        "k_end_intact_median": float(np.median(k[neg])) if bool(neg.any()) else None,
        "k_end_penetrated_median": float(np.median(k[t])) if bool(t.any()) else None,
    }
    out.update(knee_forces(records, window))
    print(json.dumps(out))


def knee_forces(records: list[StateRecord], window: float) -> dict[str, float | None]:
    """Force at the end of the probes at penetrated locations, and the share of those whose
    K_end fell below half their location's first K_end (the knee passed within the probe)."""
    first: dict[tuple[int, int], float] = {}
    f_end, dropped = [], []
    for r in records:
        for p, pen in zip(r.probes, r.penetrated, strict=True):
            k_end = start_end_stiffness(p, window)[1]
            k0 = first.setdefault((r.seed, p.path_index), k_end)
            if pen:
                f_end.append(float(p.force_n.max()))
                dropped.append(k_end < 0.5 * k0)
    if not f_end:
        return {"penetrated_probe_force_max_median_n": None, "penetrated_knee_seen": None}
    return {
        "penetrated_probe_force_max_median_n": round(float(np.median(f_end)), 3),
        "penetrated_probe_force_max_max_n": round(float(np.max(f_end)), 3),
        "penetrated_knee_seen": round(float(np.mean(dropped)), 3),
    }


if __name__ == "__main__":
    main()
