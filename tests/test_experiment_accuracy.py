"""Exp II (accuracy): the groove measurement, and a tiny run of both planners end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest

from biomill_core.interfaces import Experiment
from biomill_core.registry import Registry
from biomill_hardware.specimens import make_specimen
from biomill_plugins.experiments.accuracy import HOLDER, AccuracyConfig, lateral_errors
from biomill_plugins.trajectory.bench import shape_xy


def _groove(truth: object, centre: np.ndarray, radius: float) -> np.ndarray:
    """The true surface with a 0.09 mm deep, 1 mm wide round-bottomed circular groove."""
    g = truth.grid  # type: ignore[attr-defined]
    x, y = g.axes()
    rr = np.hypot(x[None, :] - centre[0], y[:, None] - centre[1])
    lateral = np.abs(rr - radius)
    depth = np.where(lateral < 0.3, 0.09 - lateral**2 / 1.0, 0.0)  # a ball's section
    top: np.ndarray = truth.outer_z_mm - np.maximum(depth, 0.0)  # type: ignore[attr-defined]
    return top


def test_lateral_error_ignores_a_shift_and_sees_a_wrong_radius() -> None:
    truth = make_specimen("egg", 0, holder_r_mm=HOLDER)
    site = np.asarray(truth.landmarks["window_site"])[:2]
    template = shape_xy("circle", 2.0) + site
    shifted = lateral_errors(_groove(truth, site + np.array([0.03, -0.02]), 2.0), truth, template)
    assert float(np.mean(shifted)) < 0.003  # the registration removes a translation
    wider = lateral_errors(_groove(truth, site, 2.02), truth, template)
    assert float(np.mean(wider)) == pytest.approx(0.02, abs=0.004)


@pytest.mark.slow  # ~12 s alone, ~30 s beside other work on 2 cores
def test_accuracy_reports_both_planners_on_a_tiny_configuration() -> None:
    registry = Registry.load()
    config = AccuracyConfig(
        specimens=1,
        shapes=("circle",),
        depths_mm=(0.09,),
        circle_radius_mm=1.0,
        depth_circle_mm=1.0,
        skip_window=True,
    )
    exp = registry.get(Experiment, "accuracy", config)
    result = exp.run(registry)
    assert set(result["planners"]) == {"open_loop_spline", "casadi_nlp"}
    assert result["specimens"] == 1
    assert "0.06" in result["paper"]["depth_error_mm"]
    for row in result["planners"].values():
        lat = row["lateral_error_mm"]
        assert 0.0 < lat["mean"] < 0.1 and lat["max"] >= lat["mean"]
        assert set(lat["per_shape"]) == {"circle"}
        dep = row["depth_error_mm"]["0.09"]
        assert math.isfinite(dep["mean"]) and 0.0 < dep["rmse"] < 0.1
        assert "fitted to Table V" in row["depth_error_note"]
    assert "casadi_nlp" in exp.report(result)
