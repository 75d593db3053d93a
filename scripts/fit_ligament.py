"""Fit the world's reduced ligament model (hardware/material/ligament.py) to the plate FEM.

    .venv/bin/python scripts/fit_ligament.py [--json]

Solves the finite-element reference (hardware/material/ligament_fem.py, scikit-fem, a dev
dependency) for the mouse and egg plates over the grid of remaining ligaments and partly
through grooves, then fits, in this order:

1. lambda(t) = 1 / (1 + (t / t_h)^n) on the uniform rows: k(t) / k_intact = 1 - lambda (1 -
   rho), least squares in log-odds;
2. sigma = c F / (s^a t^m H^h): a from the fall-off of each uniform row's sector stresses
   within 1.5 mm of the probe (relative to the row's nearest sector), then c, m, h from the
   rows' peaks;
3. the combination over rays (``ligament.DISTANCE_POWER``, ``ligament.MOMENT_GAIN``) by a grid
   on every row, partly-through ones included: the pair with the smallest worst error;
4. the bridges' stress sigma_b = c F F_t^p s^a t^m / H^h (``ligament.BRIDGE_*``) on the peaks of
   the flaps held on bridges and the partly-through grooves (``fem.BRIDGES``,
   ``fem.PARTIAL_STRESS``), least squares in log.

It prints the constants to copy into ligament.py and each row's error. Nothing of the
controller, the experiments or their seeds enters the fit. About 20 min on one core.
"""

from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import replace

import numpy as np

from biomill_core.arrays import FloatArray
from biomill_hardware.material import ligament
from biomill_hardware.material import ligament_fem as fem
from biomill_hardware.material.params import KT_RATIO, Kind

PARTIAL_FIT = (*fem.PARTIAL[:-1], (0.02, 180.0, 0.0))
"""The partly-through rows the combination is fitted on (an isolated through arc, the last
of ``fem.PARTIAL``, is reported but not fitted: a contour milled layer by layer has a groove
all round)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--bridges-only", action="store_true", help="step 4 alone (~12 min)")
    args = ap.parse_args()
    if args.bridges_only:
        bridge_fit, bridge_rows = fit_bridges()
        print(json.dumps({"fit": bridge_fit, "rows": bridge_rows}, indent=1))
        return
    rho = KT_RATIO[0]
    rows: list[dict[str, object]] = []
    log_t, log_odds, fall_s, fall_sig, peaks = [], [], [], [], []
    profiles: list[tuple[Kind, fem.PlateCase, fem.LigamentProfile, float, bool]] = []
    for kind, case0 in fem.PLATES.items():
        case = replace(case0, foundation_n_mm3=fem.foundation_for(case0, rho))
        k0 = fem.solve(case, fem.uniform(np.inf)).stiffness_n_mm
        cases = [("uniform", t, 0.0, 0.0, True) for t in fem.T_GRID_MM[1:]]
        cases += [("partial", t, a, c, True) for t, a, c in PARTIAL_FIT]
        cases += [("partial", *fem.PARTIAL[-1], False)]
        for name, t, a, c, fit_it in cases:
            prof = fem.uniform(t) if name == "uniform" else fem.partly_through(t, a, c)
            r = fem.solve(case, prof)
            ratio = r.stiffness_n_mm / k0
            row: dict[str, object] = {
                "kind": kind,
                "case": name,
                "t_um": t * 1e3,
                "arc_deg": a,
                "centre_deg": c,
                "fem_ratio": ratio,
                "fem_peak_mpa_per_n": r.peak_stress_mpa_per_n,
            }
            rows.append(row)
            profiles.append((kind, case, prof, ratio, fit_it))
            if name == "uniform" and t > 0:
                lam = (1.0 - ratio) / (1.0 - rho)
                log_t.append(np.log(t))
                log_odds.append(np.log(lam / (1.0 - lam)))
                by = np.array(r.stress_by_distance)
                s0 = by[:, 0].min()
                near = by[:, 0] <= 1.5
                fall_s += list(np.log(by[near, 0] / s0))
                fall_sig += list(np.log(by[near, 1] / by[np.argmin(by[:, 0]), 1]))
                peaks.append((t, case.thickness_mm, s0, r.peak_stress_mpa_per_n))
            print(kind, name, t, a, c, f"{ratio:.4f}", flush=True)
    slope, icpt = np.polyfit(log_t, log_odds, 1)
    n = -float(slope)
    t_h = float(np.exp(icpt / n))
    a_s = -float(np.polyfit(fall_s, fall_sig, 1)[0])
    x = np.array([[1.0, -np.log(t), -np.log(h)] for t, h, _, _ in peaks])
    y = np.array([np.log(p) + a_s * np.log(s0) for _, _, s0, p in peaks])
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    peak_err = np.expm1(y - x @ coef)
    ligament.HINGE_MM, ligament.EXPONENT = t_h, n
    best: tuple[float, float, float] | None = None
    for p, g in itertools.product((1.0, 1.5, 2.0, 2.5, 3.0), (0.0, 1.0, 2.0, 3.0)):
        ligament.DISTANCE_POWER, ligament.MOMENT_GAIN = p, g
        worst = max(
            abs(fem.reduced_ratio(c, pr, k)[0] / ref - 1.0)
            for k, c, pr, ref, fit_it in profiles
            if fit_it
        )
        if best is None or worst < best[0]:
            best = (worst, p, g)
    assert best is not None
    ligament.DISTANCE_POWER, ligament.MOMENT_GAIN = best[1], best[2]
    for (k, c, pr, ref, _), row in zip(profiles, rows, strict=True):
        red = fem.reduced_ratio(c, pr, k)[0]
        row["reduced_ratio"] = red
        row["error"] = red / ref - 1.0
    bridge_fit, bridge_rows = fit_bridges()
    rows += bridge_rows
    fit = {
        **bridge_fit,
        "HINGE_MM": t_h,
        "EXPONENT": n,
        "DISTANCE_POWER": best[1],
        "MOMENT_GAIN": best[2],
        "worst_error_fitted_rows": best[0],
        "STRESS_COEFF": float(np.exp(coef[0])),
        "STRESS_DISTANCE_POWER": a_s,
        "STRESS_T_POWER": float(coef[1]),
        "STRESS_PLATE_POWER": float(coef[2]),
        "stress_peak_errors": [round(float(e), 3) for e in peak_err],
    }
    if args.json:
        print(json.dumps({"fit": fit, "rows": rows}, indent=1))
        return
    for key, v in fit.items():
        print(f"{key} = {v}")
    for row in rows:
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()})


def fit_bridges() -> tuple[dict[str, object], list[dict[str, object]]]:
    """Step 4 (see the module): the fitted ``ligament.BRIDGE_*`` and each row's error."""
    from scipy.optimize import least_squares

    cases: list[tuple[Kind, str, float, float, tuple[float, ...], float, fem.BridgeTerms]] = []
    for kind, case0 in fem.PLATES.items():
        case = replace(case0, foundation_n_mm3=fem.foundation_for(case0, KT_RATIO[0]))
        grid: list[tuple[str, float, float, tuple[float, ...], fem.LigamentProfile]] = [
            ("partial", t, a, (c,), fem.partly_through(t, a, c, past_mm=0.005))
            for t, a, c in fem.PARTIAL_STRESS
        ]
        grid += [("bridge", t, w, cs, fem.bridges(t, w, cs)) for t, w, cs in fem.BRIDGES]
        for name, t, w, cs, prof in grid:
            ref = fem.solve(case, prof).peak_stress_mpa_per_n
            cases.append((kind, name, t, w, cs, ref, fem.bridge_terms(case, prof, kind, t)))
            print(kind, name, t, w, cs, f"{ref:.0f}", flush=True)

    def residuals(theta: FloatArray) -> FloatArray:
        (
            ligament.BRIDGE_COEFF,
            ligament.BRIDGE_SHARE_POWER,
            ligament.BRIDGE_DISTANCE_POWER,
            ligament.BRIDGE_T_POWER,
            ligament.BRIDGE_PLATE_POWER,
        ) = (float(np.exp(theta[0])), *map(float, theta[1:]))
        return np.array([np.log(fem.reduced_peak_stress(b) / ref) for *_, ref, b in cases])

    sol = least_squares(residuals, np.array([np.log(100.0), 2.0, -1.5, -0.4, 1.0]))
    err = np.expm1(residuals(sol.x))
    rows: list[dict[str, object]] = [
        {
            "kind": k,
            "case": name,
            "t_um": t * 1e3,
            "arc_deg": w,
            "centres_deg": list(cs),
            "fem_peak_mpa_per_n": ref,
            "error": float(e),
        }
        for (k, name, t, w, cs, ref, _), e in zip(cases, err, strict=True)
    ]
    fit: dict[str, object] = {
        "BRIDGE_COEFF": ligament.BRIDGE_COEFF,
        "BRIDGE_SHARE_POWER": ligament.BRIDGE_SHARE_POWER,
        "BRIDGE_DISTANCE_POWER": ligament.BRIDGE_DISTANCE_POWER,
        "BRIDGE_T_POWER": ligament.BRIDGE_T_POWER,
        "BRIDGE_PLATE_POWER": ligament.BRIDGE_PLATE_POWER,
        "bridge_rms_log_error": float(np.sqrt(np.mean(np.log1p(err) ** 2))),
        "bridge_within_30_percent": int(np.sum(np.abs(err) < 0.3)),
        "bridge_within_50_percent": int(np.sum(np.abs(err) < 0.5)),
        "bridge_rows": len(err),
    }
    return fit, rows


if __name__ == "__main__":
    main()
