"""The calibration experiment: its JSON schema on one small trial, and calibration safety
(spindle off, nothing milled, no commanded point deeper in the specimen than the approach
offset) watched over every move the experiment makes."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest

from biomill_core.errors import HardwareFault
from biomill_core.frames import R
from biomill_core.geometry import Directions, Points
from biomill_core.registry import Registry
from biomill_hardware.mujoco.backend import MujocoBackend, MujocoConfig, truth_of
from biomill_plugins.experiments.calibration import (
    CalibrationExperiment,
    CalibrationExperimentConfig,
)
from biomill_plugins.experiments.sim_truth import height_above_surface
from biomill_plugins.probing import ContactSettings, approach


def test_contact_approach_refuses_a_running_spindle() -> None:
    rig = MujocoBackend(MujocoConfig()).connect("egg", 3)
    try:
        rig.spindle.set_running(True)
        with pytest.raises(HardwareFault, match="spindle"):
            approach(
                rig,
                Points(R, np.array([[450.0, 0.0, 150.0]])),
                Directions(R, np.array([[0.0, 0.0, 1.0]])),
                0.4,
                0.5,
                ContactSettings(),
            )
    finally:
        rig.close()


@pytest.mark.slow
def test_one_small_trial_gives_the_schema_and_stays_safe(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = CalibrationExperimentConfig(
        trials=1, points=4, detector="classical_tip", calibration_samples=12, specimens=("egg",)
    )
    moves: list[tuple[np.ndarray, bool]] = []
    segments: list[np.ndarray] = []
    rigs: list[Any] = []
    connect = MujocoBackend.connect

    def spying_connect(self: MujocoBackend, specimen: str, seed: int) -> Any:
        rig = connect(self, specimen, seed)
        follow = rig.arm.follow

        def spy(path: Points[R], speed_mm_s: float) -> None:
            knots = np.vstack([rig.arm.tip().xyz, path.xyz])
            for a, b in itertools.pairwise(knots):  # the commanded segments
                k = max(2, int(np.linalg.norm(b - a) / 0.05) + 1)
                segments.append(a + np.linspace(0.0, 1.0, k)[:, None] * (b - a))
            follow(path, speed_mm_s)
            moves.append((rig.arm.tip().xyz[0].copy(), rig.spindle.running))

        monkeypatch.setattr(rig.arm, "follow", spy)
        rigs.append((rig, truth_of(rig)))
        return rig

    monkeypatch.setattr(MujocoBackend, "connect", spying_connect)
    exp = CalibrationExperiment(cfg)
    result = exp.run(Registry.load())

    assert set(result) >= {"calibrators", "paired_t_p", "contacts", "trials"}
    assert result["contacts"] == 8 and result["trials"] == 1
    assert set(result["calibrators"]) == {"vision_only", "hybrid"}
    for r in result["calibrators"].values():
        assert set(r) == {"mae_mm", "rmse_mm", "seconds", "per_point"}
        assert set(r["mae_mm"]) == {"mean", "std"}
        assert len(r["per_point"]) == 4 and all(math.isfinite(x) for x in r["per_point"])
        assert r["rmse_mm"] >= r["mae_mm"]["mean"] > 0.0 and r["seconds"] > 0.0
    assert result["paired_t_p"] is None  # one trial: no paired test (the unit is the trial)
    assert "hybrid" in exp.report(result)

    # Safety over every move: spindle off, nothing removed, the burr (r_d = 0.5 mm) never
    # deeper than the approach offset (0.4 mm calibration, 0.6 mm reference) below the
    # surface: its centre's height above the true surface stays above r_d - offset.
    assert result["setup"]["removed_mm3"] == [0.0]
    ((_, truth),) = rigs
    tips = np.array([m[0] for m in moves])
    assert not any(m[1] for m in moves)
    commanded = height_above_surface(truth, np.vstack(segments))
    assert commanded.min() > 0.5 - 0.6
    # Where the burr really was after each move (loaded, deflected): the contacts pressed it
    # only micrometres into the surface (vertical height >= r_d on any slope when touching).
    assert height_above_surface(truth, tips).min() > 0.5 - 0.05


def test_the_paired_test_samples_trials_not_path_points() -> None:
    # Three trials of 20 points: hybrid better by 0.01 mm at every point of two trials and
    # worse by 0.005 at the third. Per point that would be 60 samples and p ~ 1e-5; per
    # trial it is three, and no evidence.
    from biomill_plugins.experiments.calibration import _paired_p

    rng = np.random.default_rng(1)
    vision = 0.1 + 0.001 * rng.standard_normal((3, 20))
    hybrid = vision - np.array([[0.01], [0.01], [-0.005]])
    p = _paired_p(vision, hybrid)
    assert p is not None and p > 0.3
    strong = _paired_p(vision, vision - 0.01 - 0.001 * rng.random((3, 20)))
    assert strong is not None and strong < 0.01
