"""The rig's fixed obstacles around the specimen: microscope objective, head holder, egg cradle.

They are lab hardware, not specimen truth: their poses are given relative to the holder
point ``WORKSPACE_CENTRE_R_MM`` (where the holder puts the window site) and to the
microscope's working distance, as a lab measures its fixtures once. The trajectory optimiser
checks the arm against them (``biomill_plugins.trajectory.collision``), and
``biomill_hardware.mujoco.fixtures.add_fixtures`` puts the same boxes and cylinders into the
simulated rig's MuJoCo scene.

In the scene they change nothing physical: every geom has ``contype = conaffinity = 0`` (as
every geom of ``arm.xml``: the burr-specimen interaction is the material model's external
wrench, MuJoCo's contact is off), and they sit in geom group 3, which MuJoCo's renderer hides
by default (``mjvOption.geomgroup`` shows groups 0-2), so the microscope's images do not
see them either. A test checks both.

Dimensions and their sources (mm). Where no datasheet was at hand the value is a
**modelling choice** in the range of common lab hardware, and says so.

* Microscope objective: a cylinder of 60 mm diameter around both optical axes (baseline
  24 mm, each lens a 16 mm C-mount machine-vision lens of about 30 mm diameter: 24 + 30 =
  54 mm, rounded up for the housing; modelling choice), its front face at the working
  distance (120 mm, ``MicroscopeConfig.working_distance_mm``) above the look-at point, 80 mm
  tall.
* Stereotaxic head holder (mouse): ear bars along the animal's medio-lateral axis, 3 mm
  shaft diameter, tips 5 mm either side of the midline (the mouse skull is about 10 mm wide
  at the ear canals), 60 mm long; the interaural line lies 3.8 mm posterior to Bregma
  (Paxinos & Franklin, *The Mouse Brain in Stereotaxic Coordinates*: Bregma = interaural
  +3.80 mm) and, with the skull levelled, about 3 mm below the dorsal surface at Bregma
  (modelling choice). Bite bar: 12 x 3 x 2 mm at the incisors, 8 mm anterior and 5 mm below
  Bregma; nose clamp 8 x 6 x 2 mm over the snout, 7 mm anterior, its lower face 1.5 mm below
  Bregma (modelling choices from a mouse skull of about 22 mm length).
* Egg cradle: a 50 x 36 x 20 mm block holding the egg (hen egg breadth ~42 mm, lying on its
  side) below its equator: top face 24 mm below the window site (modelling choice).

Positions of the mouse fixtures assume the default window site (AP -2.0, ML +2.5 mm from
Bregma, ``biomill_hardware.specimens.mouse.SITE_APML``) at the holder point, {Specimen} x
(ML) along {R} x and y (AP) along {R} y, as ``holder_pose`` places them up to a few degrees.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from biomill_core.arrays import FloatArray

WORKSPACE_CENTRE_R_MM: FloatArray = np.array([450.0, 0.0, 150.0])
"""The holder point in {R} (mm): where the rig's holder puts the window site, the centre of
its workspace (the simulated rig's ``biomill_hardware.mujoco.scene.WORKSPACE_CENTRE_R_MM``; a
test checks that they agree). A lab measures it once for its own rig."""

FixtureSet = Literal["none", "egg", "mouse", "cochlea"]

OBJECTIVE_DIAMETER_MM = 60.0
OBJECTIVE_HEIGHT_MM = 80.0
WORKING_DISTANCE_MM = 120.0
EAR_BAR_DIAMETER_MM = 3.0
EAR_BAR_LENGTH_MM = 60.0
EAR_BAR_TIP_ML_MM = 5.0
INTERAURAL_AP_MM = -3.8
INTERAURAL_DV_MM = -3.0
MOUSE_SITE_APML_MM = (-2.0, 2.5)
EGG_CRADLE_DROP_MM = 24.0


@dataclass(frozen=True)
class Obstacle:
    """One fixed primitive in {R} (mm): ``shape`` box (``size`` = half extents) or cylinder
    (``size`` = radius, half length) along the rotation's z axis."""

    name: str
    shape: Literal["box", "cylinder"]
    size: tuple[float, ...]
    centre_mm: FloatArray
    rotation: FloatArray


def _box(name: str, centre: FloatArray, half: tuple[float, float, float]) -> Obstacle:
    return Obstacle(name, "box", half, np.asarray(centre, dtype=np.float64), np.eye(3))


def _cylinder(name: str, a: FloatArray, b: FloatArray, radius: float) -> Obstacle:
    """A cylinder from ``a`` to ``b`` (mm)."""
    axis = np.asarray(b, dtype=np.float64) - np.asarray(a, dtype=np.float64)
    length = float(np.linalg.norm(axis))
    z = axis / length
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    rot = np.column_stack([x, np.cross(z, x), z])
    centre = 0.5 * (np.asarray(a, dtype=np.float64) + np.asarray(b, dtype=np.float64))
    return Obstacle(name, "cylinder", (radius, 0.5 * length), centre, rot)


def objective(look_at_mm: FloatArray | None = None) -> Obstacle:
    """The microscope's objective over ``look_at_mm`` (default: the holder point)."""
    c = WORKSPACE_CENTRE_R_MM if look_at_mm is None else np.asarray(look_at_mm)
    bottom = c + np.array([0.0, 0.0, WORKING_DISTANCE_MM])
    top = bottom + np.array([0.0, 0.0, OBJECTIVE_HEIGHT_MM])
    return _cylinder("objective", bottom, top, OBJECTIVE_DIAMETER_MM / 2.0)


def fixtures(kind: FixtureSet, site_r_mm: FloatArray | None = None) -> tuple[Obstacle, ...]:
    """The obstacles of the rig set up for ``kind``, the window site at ``site_r_mm``
    (default: the holder point). Always the objective; then the specimen's holder."""
    site = WORKSPACE_CENTRE_R_MM if site_r_mm is None else np.asarray(site_r_mm)
    if kind == "none":
        return ()
    out = [objective(site)]
    if kind == "mouse":
        ap, ml = MOUSE_SITE_APML_MM
        bregma = site - np.array([ml, ap, 0.0])
        ear_z = bregma[2] + INTERAURAL_DV_MM
        ear_y = bregma[1] + INTERAURAL_AP_MM
        for side, sign in (("right", 1.0), ("left", -1.0)):
            tip = np.array([bregma[0] + sign * EAR_BAR_TIP_ML_MM, ear_y, ear_z])
            end = tip + np.array([sign * EAR_BAR_LENGTH_MM, 0.0, 0.0])
            out.append(_cylinder(f"ear_bar_{side}", tip, end, EAR_BAR_DIAMETER_MM / 2.0))
        out.append(_box("bite_bar", bregma + np.array([0.0, 8.0, -5.0]), (6.0, 1.5, 1.0)))
        out.append(_box("nose_clamp", bregma + np.array([0.0, 7.0, -0.5]), (4.0, 3.0, 1.0)))
    elif kind == "egg":
        top = site[2] - EGG_CRADLE_DROP_MM
        out.append(_box("egg_cradle", np.array([site[0], site[1], top - 10.0]), (25.0, 18.0, 10.0)))
    return tuple(out)
