"""The ligament under a milled groove, reduced: its share of the support and its fracture.

Fitted to the plate finite-element reference (``ligament_fem.py``) by
``scripts/fit_ligament.py``; the fit, its grid and its errors are in docs/sim-world.md. The
ligament t is what is left under the groove's floor above the through tolerance (below it the
mineral carries no load, ``params.THROUGH_TOL_MM``).
"""

from __future__ import annotations

import numpy as np

from biomill_core.arrays import FloatArray

HINGE_MM = 0.0384
"""t at which a ligament has lost half of its support (fitted, mouse and egg plates)."""
EXPONENT = 1.34
"""How fast the support goes with t: lambda = 1 / (1 + (t / HINGE_MM)^EXPONENT) (fitted;
a guided notch ligament's bending stiffness goes as t^1.5, a plate edge's moment as t^2.5)."""
DISTANCE_POWER = 1.5
"""Each stretch of ligament weighs by its length over s^DISTANCE_POWER, s its distance from
the probe (fitted to the partly-through grooves: the nearest boundary governs)."""
MOMENT_GAIN = 2.0
"""Where a fraction F of that weight is milled through, the rest's support s = 1 - lambda
counts as s^(1 + MOMENT_GAIN F): a flap held on one side must be held in bending, which a
thin ligament cannot (fitted to the partly-through grooves)."""

STRESS_COEFF = 0.385
STRESS_DISTANCE_POWER = 1.06
STRESS_T_POWER = 1.20
STRESS_PLATE_POWER = 0.67
"""sigma = STRESS_COEFF F / (s^a t^m H^h), MPa with F in N and s, t, H in mm: the peak bending
stress in a ligament t a distance s from the probe in a plate H thick (fitted: a and the
fall-off along the contour, then the peaks)."""


BRIDGE_COEFF = 533.0
BRIDGE_SHARE_POWER = 1.96
BRIDGE_DISTANCE_POWER = -1.26
BRIDGE_T_POWER = -0.461
BRIDGE_PLATE_POWER = -0.737
"""sigma_b = BRIDGE_COEFF F F_t^p s^a t^m / H^h, MPa (F N; s, t, H mm): the bending stress
in what still holds a flap whose groove is through along a share F_t of it (weighted as the
support is), s the ligament's distance from the probe: a flap held on a few bridges turns on
them, and they take the load that the rest of the ring shared (fitted to the FEM's bridges
and partly-through grooves, docs/sim-world.md)."""


def _loss(t: FloatArray) -> FloatArray:
    with np.errstate(divide="ignore", over="ignore"):
        out: FloatArray = 1.0 / (1.0 + (np.clip(t, 0.0, None) / HINGE_MM) ** EXPONENT)
    return out


def support_loss(t_mm: FloatArray | float, plate_mm: FloatArray | float) -> FloatArray:
    """lambda in [0, 1] of ligaments ``t_mm`` in a plate ``plate_mm`` thick (both above the
    through tolerance; 0: through, inf: no groove), rescaled so that an unmilled plate
    (t = plate) loses nothing."""
    t = np.asarray(t_mm, dtype=np.float64)
    h = np.asarray(plate_mm, dtype=np.float64)
    lam, lam_h = _loss(t), _loss(h)
    out: FloatArray = np.clip((lam - lam_h) / (1.0 - lam_h), 0.0, 1.0)
    return out


def stress_mpa(
    force_n: float,
    distance_mm: FloatArray | float,
    t_mm: FloatArray | float,
    plate_mm: FloatArray | float,
) -> FloatArray:
    """Peak bending stress (MPa) in ligaments ``t_mm`` of a plate ``plate_mm`` thick at
    ``distance_mm`` from a probe pressing with ``force_n``."""
    s = np.clip(np.asarray(distance_mm, dtype=np.float64), 0.05, None)
    t = np.clip(np.asarray(t_mm, dtype=np.float64), 1e-4, None)
    h = np.clip(np.asarray(plate_mm, dtype=np.float64), 1e-3, None)
    out: FloatArray = (
        STRESS_COEFF
        * force_n
        / (s**STRESS_DISTANCE_POWER * t**STRESS_T_POWER * h**STRESS_PLATE_POWER)
    )
    return out


def breaking_load_n(
    strength_mpa: float,
    distance_mm: FloatArray | float,
    t_mm: FloatArray | float,
    plate_mm: FloatArray | float,
) -> FloatArray:
    """The probe force at which a ligament ``t_mm`` at ``distance_mm`` breaks."""
    out: FloatArray = strength_mpa / stress_mpa(1.0, distance_mm, t_mm, plate_mm)
    return out


def bridge_stress_mpa(
    force_n: float,
    through_share: float,
    distance_mm: FloatArray | float,
    t_mm: FloatArray | float,
    plate_mm: FloatArray | float,
) -> FloatArray:
    """Peak bending stress (MPa) in ligaments ``t_mm`` that still hold a flap whose groove is
    through along ``through_share`` of it (``BRIDGE_COEFF``), at ``distance_mm`` from a probe
    pressing with ``force_n``."""
    s = np.clip(np.asarray(distance_mm, dtype=np.float64), 0.05, None)
    t = np.clip(np.asarray(t_mm, dtype=np.float64), 1e-4, None)
    h = np.clip(np.asarray(plate_mm, dtype=np.float64), 1e-3, None)
    out: FloatArray = (
        BRIDGE_COEFF
        * force_n
        * float(np.clip(through_share, 0.0, 1.0)) ** BRIDGE_SHARE_POWER
        * s**BRIDGE_DISTANCE_POWER
        * t**BRIDGE_T_POWER
        / h**BRIDGE_PLATE_POWER
    )
    return out
