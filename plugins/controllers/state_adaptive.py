"""The paper's state-adaptive autonomous milling controller (Sec. V).

M = {S, G, delta, S_0} with S = {S_open, S_perc, S_refi, S_term}, S_0 = S_open, and x_k =
(d_k, Gamma_trans_k, U_k). One ``step`` is one execution step k:

S_open  mill the next layer of tau_open (spindle on); then
        g1: min(D_P - d_k) <= Delta d_p(U_k)  ->  S_perc   (also once tau_open is finished)
S_perc  spindle off; probe the intact locations; Gamma_i, Gamma_trans, sigma_b; then
        g2: Gamma_trans >= Gamma_th  and  U_k < U_th^term  ->  S_term
        g3: Gamma_trans <  Gamma_th  or   U_k >= U_th^term  ->  S_refi
S_refi  d_refi^(l+1) = d_refi^(l) + Delta d_r where Gamma_i < Gamma_th (eq. refinement_update),
        Hanning-smoothed, penetrated regions clamped to their executed depth; mill one pass
        towards it; g4: ||d_k - d_refi^(l)||_inf >= Delta d_r  ->  S_perc
S_term  (entry, our extension) clearing up to ``clearing_pass_mm`` deeper (with the thrust
        clamp: in Delta d_r steps where no thrust drop was seen, then
        ``through_clearing_mm`` at the points it showed through); spindle off

Uncertainty (normalised to [0, 1]; U_k = w_g sigma_g + w_d sigma_d + w_b sigma_b, eq. Uk):
- sigma_g = min(1, e_g / e_g_ref), e_g the plan's residual registration+calibration error;
  constant over the run, as the paper says.
- sigma_d = cv_D * max_i(d_k,i / D_P,i) * (1 - Gamma_trans): grows as milling approaches the
  prior thickness, shrinks as probing shows how much support is already lost.
- sigma_b from eq. sigmab, absent (and omitted from U_k) until the first perception.
Delta d_p(U_k) = Delta d_p^0 + margin_gain * U_k grows with U_k.

Our extensions (not in the paper, docs/method.md; config switches): ``surface_correction``
refers d_k to a touched surface instead of the reconstructed one: a contact survey of the
path before S_open (``survey_spacing_mm``), or with the survey off the first perception's
inset contacts, both through ``surface_offsets``; probe points sit on the path's
``WindowQuadric``; ``spark_out_passes`` repeats each refinement pass at the same target; and
``lag_compensation`` commands each pass (open-loop layers after the first, and refinements)
deeper by the deflection the last pass showed at each point, from the encoders' yield
(held at its last intact value where penetrated, ``hold_penetrated_lag``); and
``clearing_pass_mm``, S_term's entry action (above); and ``through_thrust_ratio``, which
clamps a single path point once its milling thrust falls below that share of its highest
earlier refinement thrust (a per-point breakthrough signal; docs/method.md, ninth round).

The paper's cross-suture procedure (Sec. VI-E): with ``held_region`` the plan's region of
that name (the task's points over its sutures) keeps its open-loop depth through refinement
until every other point is penetrated, and is then refined alone in steps of at most
``through_step_mm`` (each phase with its own ``max_refinements``).

Safety: depth never exceeds D_P + ``max_over_prior_mm`` anywhere, or the prior's largest
thickness + it where the prior has one (``MillingPlan.thickness_bound``), below the measured
and the planned surface alike; the refinement that would
is refused and the run ends in S_term with the fault recorded (the run loop then retracts).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Literal, NamedTuple

import numpy as np
from annotated_types import Ge, Gt, Le, Lt
from numpy.typing import NDArray
from scipy.ndimage import convolve1d, minimum_filter1d

from biomill_core.arrays import FloatArray, IntArray
from biomill_core.component import ComponentSpec
from biomill_core.context import ControlContext, MillingState
from biomill_core.errors import HardwareFault, InputError
from biomill_core.frames import R
from biomill_core.geometry import Directions, Points
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import BoundaryPerceiver, MillingController, Recorder, Rig
from biomill_core.values import (
    BoundaryEstimate,
    DepthProfile,
    MillingPlan,
    MillingSample,
    ProbeResponse,
    Uncertainty,
    UncertaintyWeights,
    Wrench,
)
from biomill_plugins.probing import ContactSettings, NoContact, approach, probe


@dataclass(frozen=True)
class StateAdaptiveConfig:
    """The controller's fixed parameters (calibrated once, then fixed for all experiments)."""

    # Ranges (biomill_core.checks); no value may switch a guard off.
    feed_mm_s: Annotated[float, Gt(0.0), Le(5.0)] = 0.5
    w_g: Annotated[float, Ge(0.0), Le(1.0)] = 0.2
    w_d: Annotated[float, Ge(0.0), Le(1.0)] = 0.3
    w_b: Annotated[float, Ge(0.0), Le(1.0)] = 0.5
    e_g_ref_mm: Annotated[float, Gt(0.0), Le(5.0)] = (
        0.2  # residual geometric error that counts as sigma_g = 1
    )
    thickness_cv: Annotated[float, Ge(0.0), Le(1.0)] = (
        0.1  # relative spread of true thickness around the prior
    )
    margin_gain_mm: Annotated[float, Ge(0.0), Le(1.0)] = (
        0.1  # Delta d_p(U) = Delta d_p^0 + gain * U
    )
    # on the Gamma scale of the tasks' perceiver, reference_stiffness (relative_stiffness:
    # 0.6365); scripts/calibrate_perception.py, seeds 1000-1007, 2026-12-18 (docs/method.md)
    gamma_th: Annotated[float, Ge(0.0), Le(1.0)] = 0.6623
    # 0.06 from scripts/calibrate_controller.py on seeds 3000-3003 with sigma_g = 0, plus
    # w_g x the largest sigma_g of those eggs (1.0: e_g 0.203-0.208 mm), by the rule written
    # before sigma_g was read (docs/method.md, sixteenth round)
    u_term: Annotated[float, Gt(0.0), Le(1.0)] = 0.26
    refine_step_mm: Annotated[float, Gt(0.0), Le(0.1)] = (
        0.01  # Delta d_r; scripts/calibrate_controller.py, seeds 3000-3003
    )
    n_probes: Annotated[int, Ge(2), Le(256)] = (
        16  # N_p; scripts/calibrate_controller.py, seeds 3000-3003
    )
    probe_inset_mm: Annotated[float, Gt(0.0), Le(5.0)] = (
        0.8  # shift inward from the path, clear of the groove
    )
    probe_depth_mm: Annotated[float, Gt(0.0), Le(0.1)] = (
        0.008  # d_m: ~0.8 N on intact shell through the VS-050-class arm
    )
    # Bounded so that no contact or probe can take more than a few thousand moves (tests/
    # test_config_fuzz.py: 1e-12 mm steps or a 1e12 s confirmation hung the probe)
    probe_step_mm: Annotated[float, Ge(1e-4), Le(0.01)] = 0.0004
    approach_offset_mm: Annotated[float, Gt(0.0), Le(2.0)] = 0.2  # Delta d_c
    # coarse contact search; the fine one uses probe_step_mm
    approach_step_mm: Annotated[float, Ge(1e-4), Le(0.05)] = 0.002
    # Delta d_c above a location's previous contact
    reprobe_offset_mm: Annotated[float, Gt(0.0), Le(1.0)] = 0.03
    contact_threshold_n: Annotated[float, Gt(0.0), Le(1.0)] = 0.05
    contact_confirm_s: Annotated[float, Ge(0.0), Le(1.0)] = 0.02
    probe_max_force_n: Annotated[float, Gt(0.0), Le(5.0)] = 1.0
    hanning_points: Annotated[int, Le(201)] = 9
    # the depth cap below D_P (or the prior's largest thickness); the thinnest skull the paper
    # names is 0.27 mm
    max_over_prior_mm: Annotated[float, Ge(0.0), Le(0.3)] = 0.15
    max_refinements: Annotated[int, Ge(1), Le(1000)] = 30
    # guard against a jammed or off-plan burr: about twice the highest thrust of normal passes
    # in the simulated world (5.1 N on the demo egg, 2026-12-14); a real rig takes it from the
    # handpiece and burr ratings
    max_milling_force_n: Annotated[float, Gt(0.0), Le(30.0)] = 10.0
    # Our extension (docs/method.md): refer depths to a touched surface (the survey below, or
    # without it the first perception's contacts), not to the reconstructed one.
    surface_correction: bool = True
    # weight of the path normals in the local quadric fit
    surface_slope_weight: Annotated[float, Ge(0.0), Le(100.0)] = 1.0
    max_surface_offset_mm: Annotated[float, Ge(0.0), Le(0.5)] = (
        0.15  # a larger measured offset is clipped (bad contact)
    )
    # Hanning window over the contacts' interpolated offsets
    surface_smoothing_points: Annotated[int, Ge(1), Le(201)] = 25
    # Our extension: before S_open, touch the planned surface every survey_spacing_mm along
    # the path and refer every depth, open-loop layers included, to the contacts (0: use the first
    # perception's inset contacts instead). The arm's gear error varies over millimetres
    # and the inset points (0.8 mm inward) do not see the path's share of it.
    # along the path (47 points on the 3 mm circle)
    survey_spacing_mm: Annotated[float, Ge(0.0), Le(10.0)] = 0.4
    survey_offset_mm: Annotated[float, Gt(0.0), Le(1.0)] = 0.12  # Delta d_c of the survey
    # Hanning window over the survey's interpolated offsets
    survey_smoothing_points: Annotated[int, Ge(1), Le(201)] = 3
    # share of survey contacts that may find no surface within their travel and are
    # interpolated instead (mouse 4003: one of 47, on a 33 deg flank, aborted the run)
    survey_max_misses: Annotated[float, Ge(0.0), Le(0.5)] = 0.1
    # repeats of each refinement pass at the same target; 0 since the held lag: the same 4/4
    # calibration eggs in 37.8 sim min, not 47.0 (docs/method.md, fifth round)
    spark_out_passes: Annotated[int, Ge(0), Le(10)] = 0
    # Our extension: S_term's entry action mills the whole path once this much deeper. Gamma_i
    # rises once a segment's flap has lost its support, before the last micrometres of its
    # groove are through (docs/method.md). scripts/calibrate_controller.py, seeds 3000-3003,
    # 2026-12-18 (support continuous in the ligament): 0.01 / 0.02 / 0.03 gave 0 / 0 / 1 of 4
    clearing_pass_mm: Annotated[float, Ge(0.0), Le(0.2)] = 0.03
    # repeats of the clearing pass, each deeper where intact by the yield the one before
    # showed; at penetrated points a repeat is a spark-out (2 changed nothing on egg 3000;
    # 3 with the lag at through points too overcut egg 3001)
    clearing_passes: Annotated[int, Ge(0), Le(10)] = 1
    # Our extension: command each pass deeper by the deflection the last pass showed at each
    # point: the servo's yield the encoders report (commanded minus reported, along the
    # normal) x lag_gain, at most ``max_lag_mm`` (hard spots lag, docs/method.md).
    lag_compensation: bool = True
    # The tool and the shell yield too, unseen by the encoders, under the same thrust: the
    # floor's error after S_open regresses on the yield with slope 1.67 (egg 3000), but where
    # the floor is through the yield is the walls' and the gain is overcut: 1.0 calibrated by
    # scripts/calibrate_controller.py, seeds 3000-3003 (docs/method.md)
    lag_gain: Annotated[float, Ge(0.0), Le(5.0)] = 1.0
    max_lag_mm: Annotated[float, Ge(0.0), Le(0.2)] = 0.05
    lag_smoothing_points: Annotated[int, Ge(1), Le(201)] = 3  # Hanning window, the lag
    # At a point judged penetrated, the lag stops updating (its yield is the walls' rubbing).
    # Held: it keeps the lag of its last intact pass, so the pass re-mills it at the command
    # that executed its depth (the paper's clamp); not held: no lag there, which left hard
    # spots' bridges. scripts/calibrate_controller.py, seeds 3000-3003 (docs/method.md)
    hold_penetrated_lag: bool = True
    # At a point through by its own thrust, the lag follows the last pass's yield instead: the
    # held intact lag exceeds the tool's deflection under the thrust that is left, and every
    # re-milling pass at the clamped depth went deeper by the difference (14 um on one mouse
    # pass, docs/method.md, tenth round).
    through_lag_follows_yield: bool = False
    # With it: no deflection compensation at all at points a thrust drop showed through. The
    # yield of the pass that broke through is still that of the bone it cut, and re-passes
    # at their clamped depth with that lag cut 5-6 um deeper each (development mouse 5002's
    # square, docs/method.md, twenty-first round); nothing is left under them to hold the burr
    # up.
    through_lag_zero: bool = False
    # Our extension: a path point whose axial thrust in a refinement pass falls below this
    # share of its highest thrust in the passes before is judged through and clamped like a
    # penetrated segment (0: off, the paper's per-segment clamp). A probe's
    # Gamma_i sees a whole segment's support; its floor can vary by 20-50 um along the segment
    # (docs/method.md, ninth round), more than a dura allows.
    # 0.91: the midpoint of the intact 1st percentile (0.983) and the newly-through median
    # (0.833) of the thrust ratio on calibration eggs 3000-3003 and mice 4000-4003 (docs).
    through_thrust_ratio: Annotated[float, Ge(0.0), Lt(1.0)] = 0.91
    # With it: after the thrust-guided clearing, one pass this much deeper at the points a
    # drop showed through (the drop comes with the ball partly through: 5-21 um bridges).
    # scripts' rule on eggs 3000-3003 (docs/method.md, ninth round): 0.01 gave 4 of 4
    through_clearing_mm: Annotated[float, Ge(0.0), Le(0.05)] = 0.01
    # With it: the step in a segment where a point's thrust has shown it through, and in the
    # thrust-guided clearing. Its floor lies within tens of um of the through point's, and a
    # step of Delta d_r overcut 10-16 um at the pass that broke through (a fifth to a third of
    # the mouse path's points, docs/method.md, tenth round); the mouse dura allows 15.
    through_step_mm: Annotated[float, Gt(0.0), Le(0.05)] = 0.01
    # In the thrust-guided clearing, no point goes more than this below the shallowest depth
    # at which a point within ``neighbour_points`` of it was flagged through (0: off). The
    # flanks of a through groove keep a point's thrust up (mouse 5001: 0.9 N before and 24 um
    # past through, no drop), while its neighbours' drops say where the inner table lies.
    neighbour_reach_mm: Annotated[float, Ge(0.0), Le(0.05)] = 0.0
    neighbour_points: Annotated[int, Ge(1), Le(20)] = 3
    # Our extension: after the clearing, probe every location once more (_final_probe).
    final_probe: bool = False
    # How far past contact the final probe presses (0: d_m, probe_depth_mm). A surgeon
    # presses the flap until it moves; on a flap that has lost its support d_m pushes only
    # ~0.3 N, about what its last bridges take (docs/sim-world.md), and the dura tears only
    # past ~55 um over a 0.1 mm gap (MEMBRANE_FAILURE_STRAIN).
    final_probe_depth_mm: Annotated[float, Ge(0.0), Le(0.05)] = 0.0
    # The paper's cross-suture procedure (Sec. VI-E): the plan region of this name (the task
    # names it, "over_suture" for the cross-suture circle) keeps its depth while the rest is
    # refined, until every other point is penetrated; then it alone is refined, in steps of
    # at most through_step_mm (the paper's localized depth control); each phase gets
    # max_refinements. "": nothing held; a plan without the region holds nothing either.
    held_region: str = ""
    # Our extension: Delta d_r is the paper's "conservative increment ... under remaining
    # sigma_b"; where a segment's probe still reads full support (Gamma_i below
    # intact_gamma) the step is intact_step_mm instead (0: off). On development mouse 5000's
    # square no segment read Gamma_i >= 0.1 with less than ~20 um of bone left under it, and
    # 5 um steps took ~16 refinements through the 120 -> 30 um before (docs/method.md,
    # twenty-first round).
    intact_step_mm: Annotated[float, Ge(0.0), Le(0.05)] = 0.0
    intact_gamma: Annotated[float, Ge(0.0), Le(1.0)] = 0.1
    # With it: the intact step only where it stays above the prior's thickness less its
    # spread, D_P (1 - thickness_cv). Gamma_i sees its segment's support, not the thinnest
    # point in it: development mouse 5000's cross-suture circle read Gamma_i 0 with 4 um
    # left under point 130, and the 15 um step cut 15 um past it (docs/method.md).
    intact_within_prior: bool = False
    # Our extension: when every location is penetrated but U_k >= U_term, probe every
    # location once more (penetrated ones too, once a run) before stopping for the operator.
    # Their retained Gamma_i date from when each first crossed Gamma_th, while the rest was
    # still being refined; their spread is what holds sigma_b up (development mouse 5001's
    # obround stopped so with its flap free, docs/method.md, twenty-first round).
    reprobe_before_abort: bool = False
    # With it: the refinement smooths each point's step, not the depth profile. Smoothing
    # the depths never takes a point deeper than the weighted mean of its neighbours' depths
    # plus the step, so a point deeper than its neighbours (beside a held run, or a clamped
    # segment) stalls: development mouse 5000's cross-suture circle left 70-290 um under
    # points with Gamma_i 0 for 20 refinements (docs/method.md, twenty-first round).
    smooth_increments: bool = False
    # With it: during the first phase the refinement's smoothing does not see the held run
    # (``refinement_target``'s ``apart``). Held at its open-loop depth, the run pulled its
    # neighbours' smoothed targets up to it: development mouse 5000's cross-suture circle,
    # with the population prior, gained ~1 um a refinement behind Lambda with 0.2-0.27 mm
    # left (docs/method.md, twenty-third round).
    held_apart: bool = False

    def __post_init__(self) -> None:
        if self.n_probes < 2:
            raise ValueError(f"n_probes must be >= 2 (sigma_b needs a spread), got {self.n_probes}")
        if self.hanning_points < 3 or self.hanning_points % 2 == 0:
            raise ValueError(f"hanning_points must be odd and >= 3, got {self.hanning_points}")
        if not 0.0 < self.gamma_th < 1.0:
            raise ValueError(f"gamma_th must lie in (0, 1), got {self.gamma_th}")
        if min(self.feed_mm_s, self.refine_step_mm, self.probe_depth_mm) <= 0:
            raise ValueError("feed_mm_s, refine_step_mm and probe_depth_mm must be > 0")
        if not 0 < self.probe_step_mm <= self.approach_step_mm:
            raise ValueError(
                f"probe_step_mm must lie in (0, approach_step_mm = {self.approach_step_mm}], "
                f"got {self.probe_step_mm}"
            )
        if min(self.approach_offset_mm, self.reprobe_offset_mm) <= 0:
            raise ValueError("approach_offset_mm and reprobe_offset_mm must be > 0")
        if self.surface_smoothing_points < 1 or self.surface_smoothing_points % 2 == 0:
            raise ValueError(
                "surface_smoothing_points must be odd and >= 1, "
                f"got {self.surface_smoothing_points}"
            )
        if self.survey_spacing_mm < 0:
            raise ValueError(f"survey_spacing_mm must be >= 0, got {self.survey_spacing_mm}")
        if self.survey_offset_mm <= 0:
            raise ValueError(f"survey_offset_mm must be > 0, got {self.survey_offset_mm}")
        if self.survey_smoothing_points < 1 or self.survey_smoothing_points % 2 == 0:
            raise ValueError(
                f"survey_smoothing_points must be odd and >= 1, got {self.survey_smoothing_points}"
            )
        if self.lag_smoothing_points < 1 or self.lag_smoothing_points % 2 == 0:
            raise ValueError(
                f"lag_smoothing_points must be odd and >= 1, got {self.lag_smoothing_points}"
            )
        if self.max_lag_mm < 0 or self.lag_gain < 0:
            raise ValueError("max_lag_mm and lag_gain must be >= 0")
        if self.clearing_pass_mm < 0 or self.clearing_passes < 0:
            raise ValueError("clearing_pass_mm and clearing_passes must be >= 0")
        if 0.0 < self.intact_step_mm < self.refine_step_mm:
            raise ValueError(
                f"intact_step_mm must be 0 (off) or >= refine_step_mm = {self.refine_step_mm}, "
                f"got {self.intact_step_mm}"
            )
        if self.intact_step_mm > 0.0 and self.intact_gamma >= self.gamma_th:
            raise ValueError(
                f"intact_gamma must lie below gamma_th = {self.gamma_th}, got {self.intact_gamma}"
            )
        if self.spark_out_passes < 0:
            raise ValueError(f"spark_out_passes must be >= 0, got {self.spark_out_passes}")
        if self.surface_slope_weight < 0 or self.max_surface_offset_mm <= 0:
            raise ValueError("surface_slope_weight must be >= 0 and max_surface_offset_mm > 0")

    @property
    def weights(self) -> UncertaintyWeights:
        return UncertaintyWeights(self.w_g, self.w_d, self.w_b)

    @property
    def contact(self) -> ContactSettings:
        # Coarse steps over the approach offset, then the contact again in probe-sized steps:
        # K_start is measured in the first micrometres past contact.
        return ContactSettings(
            threshold_n=self.contact_threshold_n,
            confirm_s=self.contact_confirm_s,
            step_mm=self.approach_step_mm,
            max_force_n=self.probe_max_force_n,
            fine_step_mm=self.probe_step_mm,
        )

    @property
    def probing(self) -> ContactSettings:
        return ContactSettings(
            threshold_n=self.contact_threshold_n,
            confirm_s=self.contact_confirm_s,
            step_mm=self.probe_step_mm,
            max_force_n=self.probe_max_force_n,
        )


# ---------------------------------------------------------------- the pieces, testable alone


def g1(thickness: FloatArray, depth: FloatArray, margin_mm: float) -> bool:
    return bool(np.min(thickness - depth) <= margin_mm)


def g2(gamma_trans: float, u_k: float, gamma_th: float, u_term: float) -> bool:
    return gamma_trans >= gamma_th and u_k < u_term


def g3(gamma_trans: float, u_k: float, gamma_th: float, u_term: float) -> bool:
    return gamma_trans < gamma_th or u_k >= u_term


def g4(depth: FloatArray, refinement_start: FloatArray, step_mm: float) -> bool:
    return bool(np.max(np.abs(depth - refinement_start)) >= step_mm - 1e-9)


def probe_indices(n_path: int, n_probes: int) -> list[int]:
    """N_p path points spread evenly along the contour."""
    return [round(i * n_path / n_probes) % n_path for i in range(n_probes)]


def segment_of(n_path: int, probes: list[int], closed: bool) -> FloatArray:
    """For every path point, the probe whose segment it lies in (nearest along the path)."""
    idx = np.arange(n_path)
    d = np.abs(idx[:, None] - np.asarray(probes)[None, :])
    if closed:
        d = np.minimum(d, n_path - d)
    seg: FloatArray = np.argmin(d, axis=1)
    return seg


def refinement_target(
    start: FloatArray,
    gamma_by_point: FloatArray,
    gamma_th: float,
    step_mm: FloatArray | float,
    window: int,
    closed: bool,
    increments: bool = False,
    apart: NDArray[np.bool_] | None = None,
) -> FloatArray:
    """eq. refinement_update, Hanning-smoothed; penetrated points keep their executed depth.
    ``step_mm`` is Delta d_r, or one per point. ``increments``: smooth the step instead of
    the depth profile, so that a point deeper than its neighbours still advances. ``apart``:
    points that keep their depth this pass and that the others' smoothing does not see (a
    normalised convolution over the rest): a held run is not milled yet, so its depth says
    nothing about where its neighbours should go."""
    penetrated = gamma_by_point >= gamma_th
    if apart is not None:
        penetrated = penetrated | apart
    w = np.hanning(window + 2)[1:-1]
    mode: Literal["wrap", "nearest"] = "wrap" if closed else "nearest"

    def smoothed(values: FloatArray) -> FloatArray:
        if apart is None or not apart.any():
            out: FloatArray = convolve1d(values, w / w.sum(), mode=mode)
            return out
        seen = (~apart).astype(np.float64)
        num = convolve1d(values * seen, w, mode=mode)
        den = convolve1d(seen, w, mode=mode)
        return np.where(den > 0.0, num / np.maximum(den, 1e-300), values)

    if increments:
        inc = smoothed(np.where(penetrated, 0.0, step_mm))
        moved: FloatArray = np.where(penetrated, start, start + inc)
        return moved
    raw = np.where(penetrated, start, start + step_mm)
    smooth = smoothed(raw)
    target: FloatArray = np.where(penetrated, start, np.maximum(smooth, start))
    return target


@dataclass(frozen=True)
class WindowQuadric:
    """z = f(x, y), a quadric in the window's frame ({R} origin ``centre``, axes ``basis``
    with z along the mean path normal), least-squares fitted to the planned path's heights
    and, weighted by ``slope_weight``, its slopes (from the normals). The window's surface is
    smooth at this scale, so the fit averages out the per-point reconstruction noise of the
    path, normals included."""

    centre: FloatArray
    basis: FloatArray
    q: FloatArray

    @classmethod
    def fit(cls, points: FloatArray, normals: FloatArray, slope_weight: float) -> WindowQuadric:
        centre = points.mean(axis=0)
        nbar = normals.mean(axis=0)
        nbar /= float(np.linalg.norm(nbar))
        helper = np.array([1.0, 0.0, 0.0]) if abs(nbar[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        ex = np.cross(nbar, helper)
        ex /= float(np.linalg.norm(ex))
        ey = np.cross(nbar, ex)
        basis = np.stack([ex, ey, nbar], axis=1)
        x, y, z = ((points - centre) @ basis).T
        nl = normals @ basis
        one, zero = np.ones_like(x), np.zeros_like(x)
        w = slope_weight
        a = np.vstack(
            [
                np.column_stack([x * x, x * y, y * y, x, y, one]),
                w * np.column_stack([2 * x, y, zero, one, zero, zero]),
                w * np.column_stack([zero, x, 2 * y, zero, one, zero]),
            ]
        )
        b = np.concatenate([z, -w * nl[:, 0] / nl[:, 2], -w * nl[:, 1] / nl[:, 2]])
        return cls(centre, basis, np.linalg.lstsq(a, b, rcond=None)[0])

    def local(self, xyz: FloatArray) -> FloatArray:
        out: FloatArray = (np.atleast_2d(xyz) - self.centre) @ self.basis
        return out

    def _f(self, u: FloatArray, v: FloatArray) -> FloatArray:
        q = self.q
        out: FloatArray = q[0] * u * u + q[1] * u * v + q[2] * v * v + q[3] * u + q[4] * v + q[5]
        return out

    def height_off(self, xyz: FloatArray) -> FloatArray:
        """How far each point ({R}) lies above the quadric along the window's axis."""
        loc = self.local(xyz)
        out: FloatArray = loc[:, 2] - self._f(loc[:, 0], loc[:, 1])
        return out

    def project(self, xyz: FloatArray) -> FloatArray:
        """The quadric's point under (or over) each point, along the window's axis ({R})."""
        loc = self.local(xyz)
        loc[:, 2] = self._f(loc[:, 0], loc[:, 1])
        out: FloatArray = loc @ self.basis.T + self.centre
        return out

    def normal(self, xyz: FloatArray) -> FloatArray:
        """Unit outward normals ({R}) of the quadric at the points' (x, y)."""
        loc = self.local(xyz)
        u, v, q = loc[:, 0], loc[:, 1], self.q
        n = np.column_stack([-(2 * q[0] * u + q[1] * v + q[3]), -(q[1] * u + 2 * q[2] * v + q[4])])
        n = np.column_stack([n, np.ones(len(u))])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        out: FloatArray = n @ self.basis.T
        return out


def probe_point(
    quad: WindowQuadric,
    p: FloatArray,
    n: FloatArray,
    depth_mm: float,
    centroid: FloatArray,
    inset_mm: float,
) -> FloatArray:
    """The probe location (1, 3) for path point ``p``: ``inset_mm`` inward, across the
    window's plane, of where the groove's floor lies at ``depth_mm`` along -``n``, then onto
    the quadric. Where the path's normal leans off the window's axis (a mouse window's rim,
    ~13 deg) the floor lies d sin(lean) inward of the surface point, 0.08 mm at 0.35 mm:
    measured from the surface point, the probe would sit that much nearer the groove."""
    axis = quad.basis[:, 2]
    floor = p - depth_mm * n
    inward = centroid - p
    inward -= (inward @ axis) * axis
    inward /= max(float(np.linalg.norm(inward)), 1e-9)
    out: FloatArray = quad.project((floor + inset_mm * inward)[None])
    return out


def along_path(
    n_path: int, at: list[int], values: FloatArray, closed: bool, window: int
) -> FloatArray:
    """``values`` known at path points ``at``, linearly interpolated to all ``n_path`` points
    (periodically when ``closed``) and Hanning-smoothed over ``window`` points."""
    order = np.argsort(at)
    idx = np.asarray(at, dtype=float)[order]
    val = np.asarray(values, dtype=np.float64)[order]
    grid = np.arange(n_path, dtype=float)
    wnd = np.hanning(window + 2)[1:-1]
    wnd /= wnd.sum()
    if closed:
        prof = np.interp(grid, np.r_[idx - n_path, idx, idx + n_path], np.r_[val, val, val])
        out: FloatArray = convolve1d(prof, wnd, mode="wrap")
    else:
        out = convolve1d(np.interp(grid, idx, val), wnd, mode="nearest")
    return out


def surface_offsets(
    points: FloatArray,
    normals: FloatArray,
    probe_idx: list[int],
    contacts: FloatArray,
    closed: bool,
    window: int,
    slope_weight: float = 1.0,
) -> FloatArray:
    """Measured-minus-planned surface height at every path point (mm, along the mean normal).

    The planned path's residual r(p) = p - f(p) off its ``WindowQuadric`` f is reconstruction
    error where the specimen is smooth; the contacts s_k show how far the real surface lies
    off the quadric, t_k = s_k - f(s_k). t is interpolated along the path (periodically when
    closed) and Hanning-smoothed (``window`` points), and the offset is t(p) - r(p).
    """
    if len(probe_idx) != len(contacts) or len(probe_idx) < 2:
        raise InputError("surface_offsets: one contact per probe index, at least 2")
    quad = WindowQuadric.fit(points, normals, slope_weight)
    smooth = along_path(len(points), probe_idx, quad.height_off(contacts), closed, window)
    offset: FloatArray = smooth - quad.height_off(points)
    return offset


def uncertainty(
    c: StateAdaptiveConfig, plan: MillingPlan, depth: FloatArray, b: BoundaryEstimate | None
) -> Uncertainty:
    sigma_g = min(1.0, plan.geometric_error_mm / c.e_g_ref_mm)
    progress = float(np.max(np.maximum(depth, 0.0) / plan.thickness.depths_mm))
    gamma_trans = 0.0 if b is None else b.gamma_trans
    sigma_d = min(1.0, c.thickness_cv * progress * (1.0 - gamma_trans))
    sigma_b = None if b is None else min(1.0, b.sigma_b)
    return Uncertainty(sigma_g, sigma_d, sigma_b, c.weights)


class _Pass(NamedTuple):
    """What one milling pass showed at every path point."""

    yield_mm: FloatArray
    thrust_n: FloatArray


# ---------------------------------------------------------------- the controller


class StateAdaptive(MillingController):
    """The uncertainty-aware finite-state controller with active boundary perception."""

    def __init__(self, config: StateAdaptiveConfig) -> None:
        self.config = config

    def start(self, plan: MillingPlan) -> ControlContext:
        if plan.tau_layer is None or plan.layer_depths_mm is None:
            raise InputError("state_adaptive needs a plan with layers (tau_layer, layer_depths_mm)")
        ctx = ControlContext(plan)
        ctx.depth_mm = np.full(len(plan.surface_path), plan.layer_depths_mm[0].min())
        ctx.uncertainty = uncertainty(self.config, plan, ctx.depth_mm, None)
        return ctx

    def step(
        self, context: ControlContext, rig: Rig, perceiver: BoundaryPerceiver, recorder: Recorder
    ) -> None:
        before = context.state
        if before is MillingState.OPEN:
            self._open(context, rig, recorder)
        elif before is MillingState.PERC:
            self._perceive(context, rig, perceiver, recorder)
        elif before is MillingState.REFI:
            self._refine(context, rig)
        context.k += 1
        self._log(context, recorder)

    # S_open ---------------------------------------------------------------------------
    def _open(self, ctx: ControlContext, rig: Rig, rec: Recorder) -> None:
        plan, c = ctx.plan, self.config
        assert plan.tau_layer is not None and plan.layer_depths_mm is not None
        if ctx.layer == 0 and c.surface_correction and c.survey_spacing_mm > 0:
            self._survey(ctx, rig, rec)
        j = ctx.layer
        layer = plan.tau_layer == j
        if np.any(layer):
            rig.spindle.set_running(True)
            pts = plan.tau_open.xyz[layer]
            idx = plan.tau_index[layer]
            normals = plan.surface_path.normals.uvw[idx]
            if ctx.surface_offset_mm is not None:
                # the layers' depths, like every later one, below the measured surface
                pts = pts + ctx.surface_offset_mm[idx, None] * normals
            if c.lag_compensation and ctx.lag_mm is not None:
                pts = pts - ctx.lag_mm[idx, None] * normals
            self._keep_lag(ctx, self._mill(ctx, rig, pts, idx).yield_mm)
        ctx.depth_mm = np.maximum(ctx.depth_mm, plan.layer_depths_mm[j])
        ctx.layer += 1
        u = uncertainty(c, plan, ctx.depth_mm, None)
        ctx.uncertainty = u
        margin = plan.initial_margin_mm + c.margin_gain_mm * u.u_k
        done = ctx.layer >= plan.layer_depths_mm.shape[0]
        if g1(plan.thickness.depths_mm, ctx.depth_mm, margin) or done:
            ctx.enter(MillingState.PERC)

    def _survey(self, ctx: ControlContext, rig: Rig, rec: Recorder) -> None:
        """Touch the planned surface every ``survey_spacing_mm`` along the path (spindle off)
        and keep the measured-minus-planned heights as the surface offsets."""
        c, plan = self.config, ctx.plan
        path = plan.surface_path
        rig.spindle.set_running(False)
        xyz = path.points.xyz
        ring = np.vstack([xyz, xyz[:1]]) if path.closed else xyz
        length = float(np.sum(np.linalg.norm(np.diff(ring, axis=0), axis=1)))
        count = min(len(path), max(4, round(length / c.survey_spacing_mm)))
        idx = probe_indices(len(path), count)
        found, touched = [], []
        for i in idx:
            p, n = xyz[i], path.normals.uvw[i]
            try:
                contact = approach(
                    rig,
                    Points(R, p[None]),
                    Directions(R, n[None]),
                    c.survey_offset_mm,
                    plan.burr_radius_mm,
                    c.contact,
                    # as far as the largest offset the survey keeps (larger ones are clipped)
                    c.survey_offset_mm + c.max_surface_offset_mm,
                )
            except NoContact:
                # A surface out of reach lies below the plan: interpolating from the touched
                # neighbours errs shallow. Many misses mean a calibration fault.
                continue
            found.append(contact.surface_point.xyz[0])
            touched.append(i)
        missed = len(idx) - len(touched)
        if missed > c.survey_max_misses * len(idx):
            raise HardwareFault(
                f"survey: {missed} of {len(idx)} contacts found no surface within their travel "
                f"(more than survey_max_misses = {c.survey_max_misses} of them): check the "
                "calibration and the registration"
            )
        # Between contacts the planned path's own reconstruction noise is cancelled (its
        # residual off the window quadric); interpolating the contacts' height differences
        # instead kept it: a 35 um step between two path points of egg 3002 (docs/method.md)
        off = surface_offsets(
            xyz,
            path.normals.uvw,
            touched,
            np.array(found),
            path.closed,
            c.survey_smoothing_points,
            c.surface_slope_weight,
        )
        self._keep_surface_offsets(ctx, off, rec)

    def _keep_surface_offsets(self, ctx: ControlContext, off: FloatArray, rec: Recorder) -> None:
        """Measured-minus-planned surface heights become the depth reference (a larger one is
        clipped: a bad contact), and are logged."""
        limit = self.config.max_surface_offset_mm
        ctx.surface_offset_mm = np.clip(off, -limit, limit)
        rec.curve(
            "perception/surface_offset_mm", list(range(len(off))), ctx.surface_offset_mm.tolist()
        )

    # S_perc ---------------------------------------------------------------------------
    def _perceive(
        self, ctx: ControlContext, rig: Rig, perceiver: BoundaryPerceiver, rec: Recorder
    ) -> None:
        c, plan = self.config, ctx.plan
        rig.spindle.set_running(False)
        if perceiver.needs_probes:
            self._probe(ctx, rig, rec)
        # Penetrated locations keep their last response (and so their Gamma_i); the
        # perceiver aggregates over every location in its own way (mean, or a strict vote).
        # A passive perceiver judges the F/T samples of the milling passes instead.
        est = perceiver.estimate(ctx.probes, ctx.milling)
        for i, g in zip(est.path_indices.tolist(), est.gamma_i.tolist(), strict=True):
            ctx.gamma_by_index[i] = g
        ctx.boundary = est
        u = uncertainty(c, plan, ctx.depth_mm, ctx.boundary)
        ctx.uncertainty = u
        if g2(ctx.boundary.gamma_trans, u.u_k, c.gamma_th, c.u_term):
            self._clear(ctx, rig)
            if c.final_probe:
                self._final_probe(ctx, rig, rec)
            ctx.enter(MillingState.TERM)
            return
        # The cross-suture procedure's two phases each get max_refinements: the guard is
        # against a phase that never ends, and the held run starts where the rest ended.
        held_turn = self._held_turn(ctx)
        if held_turn and ctx.held_since is None:
            ctx.held_since = ctx.refinement_iterations
        if ctx.refinement_iterations - (ctx.held_since or 0) >= c.max_refinements:
            which = f" of the held {c.held_region!r}" if held_turn else ""
            ctx.fault = f"no termination after {c.max_refinements} refinements{which}"
            ctx.enter(MillingState.ABORTED)
            return
        if (
            c.reprobe_before_abort
            and not ctx.reprobed
            and min(ctx.gamma_by_index.values()) >= c.gamma_th
        ):
            ctx.reprobed = True
            ctx.probes.extend(self._probe_all(ctx, rig, rec, c.probe_depth_mm))
            self._perceive(ctx, rig, perceiver, rec)  # decide again on the fresh responses
            return
        if min(ctx.gamma_by_index.values()) >= c.gamma_th:
            # every location is penetrated, so refinement would mill nothing and no location
            # is left to probe: U_k can no longer fall. Hand over to the operator.
            ctx.fault = (
                f"every location is penetrated but U_k = {u.u_k:.3f} >= U_term = {c.u_term}: "
                "no refinement or probe can lower it; stopped for the operator"
            )
            ctx.enter(MillingState.ABORTED)
            return
        assert g3(ctx.boundary.gamma_trans, u.u_k, c.gamma_th, c.u_term)
        self._begin_refinement(ctx)

    def _probe(self, ctx: ControlContext, rig: Rig, rec: Recorder) -> None:
        """Probe the intact locations (spindle off); the first time, also measure the
        surface offsets along the path from the contacts."""
        c, plan = self.config, ctx.plan
        path = plan.surface_path
        centroid = path.points.xyz.mean(axis=0)
        # Probe points and directions come from the window's quadric, not from single path
        # points: a path normal tilted by reconstruction noise (~10 deg seen) puts a point
        # 0.8 mm inward ~0.15 mm off the surface, beyond the contact search.
        quad = WindowQuadric.fit(path.points.xyz, path.normals.uvw, c.surface_slope_weight)
        fresh = []
        previous = {p.path_index: p for p in ctx.probes}
        for i in probe_indices(len(path), c.n_probes):
            if ctx.gamma_by_index.get(i, 0.0) >= c.gamma_th:
                continue  # penetrated earlier: keep its Gamma_i, do not probe again
            fresh.append(self._probe_at(ctx, rig, rec, i, quad, centroid, previous.get(i)))
        ctx.probes.extend(fresh)
        if c.surface_correction and ctx.surface_offset_mm is None:
            # The first perception touches every location while its surface is intact.
            off = surface_offsets(
                path.points.xyz,
                path.normals.uvw,
                [p.path_index for p in fresh],
                np.array([p.location.xyz[0] for p in fresh]),
                path.closed,
                c.surface_smoothing_points,
                c.surface_slope_weight,
            )
            self._keep_surface_offsets(ctx, off, rec)

    def _probe_at(
        self,
        ctx: ControlContext,
        rig: Rig,
        rec: Recorder,
        i: int,
        quad: WindowQuadric,
        centroid: FloatArray,
        before: ProbeResponse | None,
        depth_mm: float | None = None,
    ) -> ProbeResponse:
        """One probe at location ``i`` (``depth_mm`` from contact, d_m unless given; spindle
        off)."""
        c, plan = self.config, ctx.plan
        path = plan.surface_path
        # The probe point sits on the remaining structure: the milled depth there is 0.
        at = probe_point(
            quad,
            path.points.xyz[i],
            quad.normal(path.points.xyz[i][None])[0],
            float(plan.thickness.depths_mm[i]),
            centroid,
            c.probe_inset_mm,
        )
        normal = Directions(R, quad.normal(at))
        if before is not None:
            # The probe point lies clear of the groove, so its surface has not moved since
            # the last contact there: approach it from just above that contact.
            nominal, offset = before.location, c.reprobe_offset_mm
        else:
            nominal, offset = Points(R, at), c.approach_offset_mm
        contact = approach(rig, nominal, normal, offset, plan.burr_radius_mm, c.contact)
        d_m = c.probe_depth_mm if depth_mm is None else depth_mm
        resp = probe(rig, contact, normal, d_m, i, c.probing)
        rec.curve(f"perception/probe_{i}", resp.displacement_mm.tolist(), resp.force_n.tolist())
        return resp

    def _final_probe(self, ctx: ControlContext, rig: Rig, rec: Recorder) -> None:
        """S_term's exit check (``final_probe``): every location probed once more at the
        perception's load, penetrated ones too, as a surgeon presses the flap to see it loose;
        the load breaks what thin ligament the clearing left."""
        self._probe_all(ctx, rig, rec, self.config.final_probe_depth_mm or None)

    def _probe_all(
        self, ctx: ControlContext, rig: Rig, rec: Recorder, depth_mm: float | None
    ) -> list[ProbeResponse]:
        """Every location probed once (``depth_mm`` past contact, d_m if None; spindle off)."""
        path = ctx.plan.surface_path
        slope_weight = self.config.surface_slope_weight
        quad = WindowQuadric.fit(path.points.xyz, path.normals.uvw, slope_weight)
        centroid = path.points.xyz.mean(axis=0)
        previous = {p.path_index: p for p in ctx.probes}
        rig.spindle.set_running(False)
        return [
            self._probe_at(ctx, rig, rec, i, quad, centroid, previous.get(i), depth_mm)
            for i in probe_indices(len(path), self.config.n_probes)
        ]

    def _penetrated(self, ctx: ControlContext) -> NDArray[np.bool_]:
        """Path points judged through: in a penetrated segment, or by their own thrust."""
        out: NDArray[np.bool_] = self._gamma_by_point(ctx) >= self.config.gamma_th
        if ctx.through_points is not None:
            out = out | ctx.through_points
        return out

    def _gamma_by_point(self, ctx: ControlContext) -> FloatArray:
        """Every path point's Gamma_i: that of the probe whose segment it lies in."""
        path = ctx.plan.surface_path
        probes = sorted(ctx.gamma_by_index)
        seg = segment_of(len(path), probes, path.closed)
        return np.array([ctx.gamma_by_index[probes[s]] for s in seg])

    def _held(self, ctx: ControlContext) -> NDArray[np.bool_]:
        """The path points of ``held_region`` (none if it is unset or the plan lacks it)."""
        held = np.zeros(len(ctx.plan.surface_path), dtype=bool)
        if self.config.held_region:
            held[list(ctx.plan.regions.get(self.config.held_region, ()))] = True
        return held

    def _held_turn(self, ctx: ControlContext) -> bool:
        """Whether the held region's turn has come: every other point penetrated (by its
        segment's Gamma_i or its own thrust drop), and some of it held."""
        held = self._held(ctx)
        if not held.any() or not ctx.gamma_by_index:
            return False
        return bool(np.all(self._penetrated(ctx)[~held]))

    def _step(self, ctx: ControlContext) -> FloatArray | float:
        """Delta d_r; ``intact_step_mm`` in segments whose Gamma_i reads full support; and
        ``through_step_mm`` in the segments with a point through by its thrust."""
        c = self.config
        if not ctx.gamma_by_index:
            return c.refine_step_mm
        step: FloatArray | float = c.refine_step_mm
        if c.intact_step_mm > 0.0:
            intact = self._gamma_by_point(ctx) < c.intact_gamma
            if c.intact_within_prior:
                offset = ctx.surface_offset_mm if ctx.surface_offset_mm is not None else 0.0
                deepest = np.maximum(ctx.depth_mm, ctx.depth_mm - offset) + c.intact_step_mm
                intact &= deepest <= ctx.plan.thickness.depths_mm * (1.0 - c.thickness_cv)
            step = np.where(intact, c.intact_step_mm, c.refine_step_mm)
        if ctx.through_points is None or not ctx.through_points.any():
            return step
        path = ctx.plan.surface_path
        seg = segment_of(len(path), sorted(ctx.gamma_by_index), path.closed)
        near = np.isin(seg, np.unique(seg[ctx.through_points]))
        return np.where(near, c.through_step_mm, step)

    def _begin_refinement(self, ctx: ControlContext) -> None:
        c, plan = self.config, ctx.plan
        path = plan.surface_path
        gamma_point = self._gamma_by_point(ctx)
        if ctx.through_points is not None:  # a point through by its thrust is penetrated
            gamma_point = np.where(ctx.through_points, 1.0, gamma_point)
        step = self._step(ctx)
        held = self._held(ctx)
        apart: NDArray[np.bool_] | None = None
        if held.any():
            if self._held_turn(ctx):
                step = np.minimum(step, c.through_step_mm)  # the held run's turn, finely
            else:
                gamma_point = np.where(held, 1.0, gamma_point)  # held at its depth
                apart = held if c.held_apart else None
        start = ctx.depth_mm.copy()
        target = refinement_target(
            start,
            gamma_point,
            c.gamma_th,
            step,
            c.hanning_points,
            path.closed,
            c.smooth_increments,
            apart,
        )
        limit = plan.thickness_bound.depths_mm + c.max_over_prior_mm
        # The limit holds below the measured surface and below the planned one alike; below
        # the measured one only, mouse 4003 milled on to dura damage instead of stopping with
        # bone left where its plan lay 0.1 mm high (docs/method.md, eleventh round).
        offset = ctx.surface_offset_mm if ctx.surface_offset_mm is not None else 0.0
        if np.any(np.maximum(target, target - offset) > limit + 1e-9):
            bound = "D_P" if plan.thickness_max is None else "the prior's largest thickness"
            ctx.fault = (
                f"refinement would exceed {bound} + {c.max_over_prior_mm} mm without "
                "termination evidence; stopped"
            )
            ctx.enter(MillingState.ABORTED)
            return
        ctx.refinement_start_mm = start
        ctx.refinement_target_mm = target
        ctx.refinement_iterations += 1
        ctx.enter(MillingState.REFI)

    # S_refi ---------------------------------------------------------------------------
    def _refine(self, ctx: ControlContext, rig: Rig) -> None:
        c, plan = self.config, ctx.plan
        assert ctx.refinement_start_mm is not None and ctx.refinement_target_mm is not None
        target = ctx.refinement_target_mm
        pts, idx = self._loop(ctx, target + self._pass_lag(ctx))
        rig.spindle.set_running(True)
        # Spark-out passes repeat the same target and engage only what the first one left:
        # neither their lower thrust (not evidence of breakthrough, so not recorded) nor
        # their smaller yield predicts the next full pass.
        done = self._mill(ctx, rig, pts, idx)
        self._keep_lag(ctx, done.yield_mm)
        self._thrust_drop(ctx, done.thrust_n, target - ctx.refinement_start_mm)
        for _ in range(c.spark_out_passes):
            self._mill(ctx, rig, pts, idx, record=False)
        ctx.depth_mm = np.maximum(ctx.depth_mm, target)
        ctx.uncertainty = uncertainty(c, plan, ctx.depth_mm, ctx.boundary)
        reached = g4(ctx.depth_mm, ctx.refinement_start_mm, c.refine_step_mm)
        # A smoothed target may stay below Delta d_r everywhere; reaching it ends the pass too.
        if reached or np.all(ctx.depth_mm >= target - 1e-9):
            ctx.enter(MillingState.PERC)

    def _clear(self, ctx: ControlContext, rig: Rig) -> None:
        """``clearing_passes`` passes ``clearing_pass_mm`` deeper along the whole path, within
        the depth limit, each compensated by the yield of the pass before where intact. With
        ``through_thrust_ratio``, passes of Delta d_r instead, each only where no thrust drop
        has shown the point through yet, until every point has or ``clearing_pass_mm`` is
        reached."""
        c, plan = self.config, ctx.plan
        if c.clearing_pass_mm <= 0 or c.clearing_passes == 0:
            return
        limit = plan.thickness_bound.depths_mm + c.max_over_prior_mm
        offset = ctx.surface_offset_mm if ctx.surface_offset_mm is not None else 0.0
        # the limit below the measured surface and the planned one alike, as in refinement
        cap = np.minimum(ctx.depth_mm + c.clearing_pass_mm, np.minimum(limit, limit + offset))
        cap = np.maximum(cap, ctx.depth_mm)
        rig.spindle.set_running(True)
        if c.through_thrust_ratio > 0.0:
            for _ in range(int(np.ceil(c.clearing_pass_mm / c.through_step_mm - 1e-9))):
                through = ctx.through_points
                step = np.minimum(ctx.depth_mm + c.through_step_mm, cap)
                target = step if through is None else np.where(through, ctx.depth_mm, step)
                target = np.maximum(np.minimum(target, self._neighbour_cap(ctx)), ctx.depth_mm)
                if np.all(target <= ctx.depth_mm + 1e-9):
                    break
                pts, idx = self._loop(ctx, target + self._pass_lag(ctx))
                done = self._mill(ctx, rig, pts, idx)
                self._keep_lag(ctx, done.yield_mm)
                self._thrust_drop(ctx, done.thrust_n, target - ctx.depth_mm)
                ctx.depth_mm = target
            through = ctx.through_points
            if c.through_clearing_mm > 0 and through is not None and through.any():
                deepest = np.minimum(limit, limit + offset)
                step = np.minimum(ctx.depth_mm + c.through_clearing_mm, deepest)
                final = np.where(through, np.maximum(step, ctx.depth_mm), ctx.depth_mm)
                pts, idx = self._loop(ctx, final + self._pass_lag(ctx))
                self._keep_lag(ctx, self._mill(ctx, rig, pts, idx).yield_mm)
                ctx.depth_mm = np.maximum(ctx.depth_mm, final)
        else:
            for _ in range(c.clearing_passes):
                pts, idx = self._loop(ctx, cap + self._pass_lag(ctx))
                self._keep_lag(ctx, self._mill(ctx, rig, pts, idx).yield_mm)
            ctx.depth_mm = cap
        rig.spindle.set_running(False)

    def _neighbour_cap(self, ctx: ControlContext) -> FloatArray | float:
        """``neighbour_reach_mm`` below the shallowest through-flagged depth within
        ``neighbour_points`` of each point (inf where none is, or the switch is off)."""
        c, through = self.config, ctx.through_points
        if c.neighbour_reach_mm <= 0.0 or through is None or not through.any():
            return np.inf
        flagged = np.where(through, ctx.depth_mm, np.inf)
        size = 2 * c.neighbour_points + 1
        if ctx.plan.surface_path.closed:
            near = minimum_filter1d(flagged, size, mode="wrap")
        else:
            near = minimum_filter1d(flagged, size, mode="nearest")
        out: FloatArray = near + c.neighbour_reach_mm
        return out

    def _loop(self, ctx: ControlContext, depth_mm: FloatArray) -> tuple[FloatArray, IntArray]:
        """One pass along the path at ``depth_mm`` below the measured surface: in from above
        the first point, along the path (closed: back to the first), out upwards, so there is
        no plunge mid-groove. Returns the points ({R}) and their path indices (-1: in, out,
        and a closed pass's return to its first point, where the burr meets what it cut as
        it began)."""
        plan = ctx.plan
        # d_k is the depth below the measured surface: where it lies above the planned one
        # (offset > 0) the burr goes that much less deep in the plan's terms.
        offset = ctx.surface_offset_mm if ctx.surface_offset_mm is not None else 0.0
        centres = plan.burr_centres(DepthProfile(depth_mm - offset)).xyz
        order = np.arange(len(centres))
        if plan.surface_path.closed:
            order = np.r_[order, 0]
        lift = plan.burr_radius_mm + plan.safety_mm
        above = centres[0] + lift * plan.surface_path.normals.uvw[0]
        pts = np.vstack([above, centres[order], centres[order[-1]] + (above - centres[0])])
        index = np.r_[np.arange(len(centres)), [-1] if plan.surface_path.closed else []]
        return pts, np.r_[-1, index, -1].astype(np.int64)

    def _pass_lag(self, ctx: ControlContext) -> FloatArray | float:
        """The deflection compensation of a pass after S_open. At penetrated points it is the
        held lag (``hold_penetrated_lag``, ``_keep_lag``), or else zero: their yield is the
        walls' rubbing, and a lag following it overcuts a through floor on every pass."""
        c = self.config
        if not c.lag_compensation or ctx.lag_mm is None:
            return 0.0
        lag = ctx.lag_mm
        if c.through_lag_zero and ctx.through_points is not None:
            lag = np.where(ctx.through_points, 0.0, lag)
        if not ctx.gamma_by_index or c.hold_penetrated_lag:
            return lag  # nothing known through yet, or held at penetrated points
        return np.where(self._penetrated(ctx), 0.0, lag)

    def _thrust_drop(self, ctx: ControlContext, thrust_n: FloatArray, step_mm: FloatArray) -> None:
        """Mark the points whose thrust fell below ``through_thrust_ratio`` of their highest
        thrust in the passes before. Only passes that went at least a fifth of Delta d_r
        deeper there are compared; the thrust hardly depends on the step (passes from 3 to 29
        um deep read within 1 %, docs/method.md)."""
        c = self.config
        if c.through_thrust_ratio <= 0.0:
            return
        now = np.where(step_mm >= 0.2 * c.refine_step_mm, thrust_n, np.nan)
        if ctx.through_points is None:
            ctx.through_points = np.zeros(len(now), dtype=bool)
        if ctx.thrust_n is None:
            ctx.thrust_n = now
            return
        with np.errstate(invalid="ignore"):
            ratio = now / ctx.thrust_n
            drop = np.isfinite(ratio) & (ctx.thrust_n > 0) & (ratio < c.through_thrust_ratio)
        ctx.through_points = ctx.through_points | drop
        # against the highest intact thrust so far: a drop spread over passes counts too
        ctx.thrust_n = np.where(ctx.through_points, ctx.thrust_n, np.fmax(ctx.thrust_n, now))

    def _keep_lag(self, ctx: ControlContext, yield_mm: FloatArray) -> None:
        """The next pass's deflection compensation from this pass's per-point yield."""
        c = self.config
        if not c.lag_compensation:
            return
        raw = np.clip(c.lag_gain * yield_mm, 0.0, c.max_lag_mm)
        w = np.hanning(c.lag_smoothing_points + 2)[1:-1]
        closed = ctx.plan.surface_path.closed
        lag = convolve1d(raw, w / w.sum(), mode="wrap" if closed else "nearest")
        if c.hold_penetrated_lag and ctx.gamma_by_index and ctx.lag_mm is not None:
            held = self._penetrated(ctx)
            if c.through_lag_follows_yield and ctx.through_points is not None:
                held = held & ~ctx.through_points
            lag = np.where(held, ctx.lag_mm, lag)
        ctx.lag_mm = lag

    def _mill(
        self, ctx: ControlContext, rig: Rig, pts: FloatArray, idx: IntArray, record: bool = True
    ) -> _Pass:
        """One spinning pass through ``pts`` ({R}; ``idx`` the path point of each, -1 for the
        moves in and out), guarded by the milling force limit. The F/T stream of the pass,
        averaged over the readings nearest each of the N_p sampling locations, becomes that
        pass's ``MillingSample``s (the evidence of a passive perceiver) when ``record``.
        Returns the servo's mean yield along the path normal at every path point (mm, > 0:
        the burr was held above its command; 0 where no sample fell) and the mean axial
        thrust there (N; NaN where no reading fell)."""
        c = self.config
        start = rig.arm.tip().xyz[0]
        t0 = rig.now_s()
        rig.arm.follow(Points(R, pts), c.feed_mm_s, c.max_milling_force_n)
        readings = rig.force_torque.stream(t0)
        trace = rig.arm.stream(t0)
        # the arm moves at constant speed from where it was: arc length from the clock
        poly = np.vstack([start[None], pts])
        s_vert = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))]
        vertex_idx = np.r_[-1, idx]  # vertex 0 is the start: no path point
        first = _first_visits(vertex_idx)

        def nearest(times: FloatArray) -> IntArray:
            """The path point nearest each reading along the pass; -1 off the path's own
            segments (the moves in and out) and where the pass comes back to a point it
            has cut (a closed loop's return to its start). Both read the plunge or the
            burr's own fresh groove: a closed pass's first point read a quarter of its
            neighbours' thrust and yield or less, a false through and a short lag."""
            s_t = c.feed_mm_s * (times - t0)
            hi = np.clip(np.searchsorted(s_vert, s_t), 1, len(s_vert) - 1)
            lo = hi - 1
            k = np.where((s_t - s_vert[lo]) < (s_vert[hi] - s_t), lo, hi)
            on_path = (vertex_idx[lo] >= 0) & (vertex_idx[hi] >= 0) & first[k]
            out: IntArray = np.where(on_path, vertex_idx[k], -1)
            return out

        n_path = len(ctx.plan.surface_path)
        normals = ctx.plan.surface_path.normals.uvw
        yield_mm = np.zeros(n_path)
        if len(trace.time_s):
            at = nearest(trace.time_s)
            s_t = np.clip(c.feed_mm_s * (trace.time_s - t0), 0.0, s_vert[-1])
            cmd = np.column_stack([np.interp(s_t, s_vert, poly[:, j]) for j in range(3)])
            ok = at >= 0
            y_n = np.einsum("ij,ij->i", trace.points.xyz[ok] - cmd[ok], normals[at[ok]])
            total = np.bincount(at[ok], weights=y_n, minlength=n_path)
            count = np.bincount(at[ok], minlength=n_path)
            yield_mm = np.where(count > 0, total / np.maximum(count, 1), 0.0)
        at_f = nearest(np.array([w.time_s for w in readings]))
        if len(readings):
            ok_f = at_f >= 0
            axial = -np.array([w.force_n[2] for w in readings])[ok_f]  # {Tool} z: out of the tool
            count_f = np.bincount(at_f[ok_f], minlength=n_path)
            total_f = np.bincount(at_f[ok_f], weights=axial, minlength=n_path)
            thrust = np.where(count_f > 0, total_f / np.maximum(count_f, 1), np.nan)
        else:
            thrust = np.full(n_path, np.nan)
        if not record:
            return _Pass(yield_mm, thrust)
        for m in probe_indices(n_path, c.n_probes):
            near = [w for w, a in zip(readings, at_f.tolist(), strict=True) if a == m]
            if near:
                mean = Wrench(
                    np.mean([w.force_n for w in near], axis=0),
                    np.mean([w.torque_nmm for w in near], axis=0),
                    float(np.mean([w.time_s for w in near])),
                )
                ctx.milling.append(MillingSample(m, ctx.passes, mean))
        ctx.passes += 1
        return _Pass(yield_mm, thrust)

    def _log(self, ctx: ControlContext, rec: Recorder) -> None:
        rec.text("controller/state", ctx.state.value)
        rec.scalar("controller/state_index", float(list(MillingState).index(ctx.state)))
        u = ctx.uncertainty
        if u is not None:
            rec.scalar("controller/U_k", u.u_k)
            rec.scalar("controller/sigma_g", u.sigma_g)
            rec.scalar("controller/sigma_d", u.sigma_d)
            if u.sigma_b is not None:
                rec.scalar("controller/sigma_b", u.sigma_b)
        rec.curve(
            "controller/depth_profile_mm", list(range(len(ctx.depth_mm))), ctx.depth_mm.tolist()
        )
        if ctx.boundary is not None:
            rec.scalar("perception/gamma_trans", ctx.boundary.gamma_trans)
            rec.curve(
                "perception/gamma_i",
                ctx.boundary.path_indices.tolist(),
                ctx.boundary.gamma_i.tolist(),
            )


def _first_visits(vertex_idx: IntArray) -> NDArray[np.bool_]:
    """Whether each vertex of a pass (its path index, -1 for none) lies in the first run of
    consecutive vertices with its index: a later run comes back over the burr's own cut."""
    starts = np.r_[True, vertex_idx[1:] != vertex_idx[:-1]]
    run = np.cumsum(starts) - 1
    first_run = np.zeros(int(starts.sum()), dtype=bool)
    first_run[np.unique(vertex_idx[starts], return_index=True)[1]] = True
    out: NDArray[np.bool_] = first_run[run] & (vertex_idx >= 0)
    return out


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            MillingController,
            "state_adaptive",
            StateAdaptive,
            StateAdaptiveConfig,
            "The paper's uncertainty-aware FSM: open loop, probing, refinement, termination.",
        )
    ]
