from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from biomill_core.errors import InputError
from biomill_core.frames import Mi, R
from biomill_core.geometry import Directions, Points
from biomill_core.values import (
    BoundaryEstimate,
    LabelledPointCloud,
    LabelScheme,
    SurfaceMap,
    TipTrace,
    Uncertainty,
    UncertaintyWeights,
    Wrench,
)


def test_uncertainty_index_omits_sigma_b_until_first_perception() -> None:
    w = UncertaintyWeights(w_g=0.2, w_d=0.5, w_b=0.3)
    before = Uncertainty(sigma_g=0.1, sigma_d=0.4, sigma_b=None, weights=w)
    after = dataclasses.replace(before, sigma_b=0.5)
    assert before.u_k == pytest.approx(0.2 * 0.1 + 0.5 * 0.4)
    assert after.u_k == pytest.approx(0.2 * 0.1 + 0.5 * 0.4 + 0.3 * 0.5)


def test_value_types_are_frozen() -> None:
    s = SurfaceMap(Points(Mi, np.zeros((2, 3))), Directions(Mi, np.tile([0.0, 0.0, -1.0], (2, 1))))
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.points = s.points  # type: ignore[misc]
    with pytest.raises(ValueError):
        s.normals.uvw[0, 0] = 1.0


def test_labelled_cloud_checks_labels_against_scheme() -> None:
    scheme = LabelScheme(("background", "shell"))
    s = SurfaceMap(Points(Mi, np.zeros((2, 3))), Directions(Mi, np.tile([0.0, 0.0, -1.0], (2, 1))))
    assert LabelledPointCloud(s, np.array([0, 1]), scheme).counts() == {"background": 1, "shell": 1}
    with pytest.raises(InputError, match=r"0\.\.1"):
        LabelledPointCloud(s, np.array([0, 2]), scheme)
    with pytest.raises(InputError, match="background"):
        LabelScheme(("shell",))


def test_nan_in_a_sensor_reading_is_refused_with_its_name() -> None:
    with pytest.raises(InputError, match="force_n: 1 non-finite"):
        Wrench(np.array([0.0, np.nan, 1.0]), np.zeros(3), 0.0)


def test_boundary_estimate_bounds_gamma() -> None:
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        BoundaryEstimate(np.array([1.2]), 1.2, 0.0, np.array([3]))


def test_tip_trace_needs_one_time_per_point_in_order() -> None:
    pts = Points(R, np.zeros((3, 3)))
    assert TipTrace(np.array([0.0, 0.01, 0.02]), pts).time_s.flags.writeable is False
    with pytest.raises(InputError, match="time_s"):
        TipTrace(np.array([0.0, 0.01]), pts)
    with pytest.raises(InputError, match="non-decreasing"):
        TipTrace(np.array([0.0, 0.02, 0.01]), pts)
    with pytest.raises(InputError, match="finite"):
        TipTrace(np.array([0.0, np.nan, 0.01]), pts)
