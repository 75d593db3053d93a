from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from biomill_core.errors import InputError, RegistrationFailed
from biomill_core.frames import Mi, Pri
from biomill_core.geometry import Directions, Points, Transform
from biomill_core.values import Image, LabelledPointCloud, SurfaceMap
from biomill_plugins.priors.egg import EggAverage, EggAverageConfig
from biomill_plugins.registration.patch import PatchCentre, PatchCentreConfig
from biomill_plugins.segmentation.single_class import SingleClass, SingleClassConfig


def _view(yaw_deg: float) -> tuple[LabelledPointCloud[Mi], Transform[Pri, Mi]]:
    """The egg's top 12 x 12 mm as a microscope 120 mm above would see it."""
    egg = EggAverage(EggAverageConfig()).load()
    site = egg.landmarks["window_site"]
    v = egg.surface.vertices.xyz
    keep = (np.abs(v[:, 0] - site[0]) < 6) & (np.abs(v[:, 1] - site[1]) < 6) & (v[:, 2] > 0)
    # Camera looks down -z of {Pri}: x_cam = x, y_cam = -y, z_cam = 120 - z, then a yaw.
    flip = Rotation.from_euler("x", 180, degrees=True)
    rot = Rotation.from_euler("z", yaw_deg, degrees=True) * flip
    t = Transform.from_rt(Pri, Mi, rot, rot.apply(-site) + np.array([0.3, -0.2, 120.0]))
    pts = t.apply(Points(Pri, v[keep]))
    n = t.rotate(Directions(Pri, egg.surface.normals.uvw[keep]))
    cloud = LabelledPointCloud(SurfaceMap(pts, n), np.ones(len(pts), np.int64), egg.scheme)
    return cloud, t


@pytest.mark.parametrize("yaw", [0.0, 30.0, 100.0])
def test_patch_centre_puts_the_site_under_the_microscope_with_the_long_axis(yaw: float) -> None:
    egg = EggAverage(EggAverageConfig()).load()
    cloud, truth = _view(yaw)
    res = PatchCentre(PatchCentreConfig()).register(egg, cloud)
    site = Points(Pri, egg.landmarks["window_site"][None])
    err = np.linalg.norm(res.transform.apply(site).xyz - truth.apply(site).xyz)
    assert err < 0.6  # the centre of view is within a fraction of a mm of the true site
    # The long axis maps onto the true long axis up to its unobservable sign.
    axis = egg.landmarks["sharp_pole"] - egg.landmarks["blunt_pole"]
    a_res = res.transform.rotation.apply(axis)
    a_true = truth.rotation.apply(axis)
    cos = abs(a_res @ a_true) / np.linalg.norm(a_res) / np.linalg.norm(a_true)
    assert cos > np.cos(np.radians(5.0))
    assert res.fitness > 0.9


def test_patch_centre_refuses_too_small_a_view() -> None:
    egg = EggAverage(EggAverageConfig()).load()
    cloud, _ = _view(0.0)
    few = LabelledPointCloud(
        SurfaceMap(
            Points(Mi, cloud.surface.points.xyz[:50]),
            Directions(Mi, cloud.surface.normals.uvw[:50]),
        ),
        np.ones(50, np.int64),
        egg.scheme,
    )
    with pytest.raises(RegistrationFailed, match="target points"):
        PatchCentre(PatchCentreConfig()).register(egg, few)


def test_single_class_labels_everything_with_one_class() -> None:
    egg = EggAverage(EggAverageConfig()).load()
    img = Image(np.zeros((4, 6, 3), np.uint8))
    mask = SingleClass(SingleClassConfig()).segment(img, egg.scheme)
    assert mask.labels.shape == (4, 6) and np.all(mask.labels == 1)
    from biomill_core.values import LabelScheme

    rich = LabelScheme(("background", "a", "b"))
    assert np.all(SingleClass(SingleClassConfig()).segment(img, rich).labels == 1)
    assert np.all(SingleClass(SingleClassConfig(label="b")).segment(img, rich).labels == 2)
    with pytest.raises(InputError, match="valid: a, b"):
        SingleClass(SingleClassConfig(label="background")).segment(img, rich)
