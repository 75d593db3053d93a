"""The rig's fixtures (``biomill_plugins.trajectory.obstacles``) as MuJoCo geoms.

Contact-free (``contype = conaffinity = 0``, as every geom of arm.xml) and in geom group 3,
which MuJoCo's renderer hides by default and the recorder's drawing leaves out, so adding
them changes neither the physics nor the images (``tests/test_fixtures.py``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from biomill_plugins.trajectory.obstacles import Obstacle

FIXTURE_GROUP = 3
"""MuJoCo geom group of the fixtures: hidden by the renderer's default options."""


def add_fixtures(spec: mujoco.MjSpec, obstacles: tuple[Obstacle, ...]) -> None:
    """Add ``obstacles`` to a scene as contact-free, unrendered geoms (metres)."""
    body = spec.worldbody.add_body(name="fixtures")
    for ob in obstacles:
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(ob.rotation).reshape(9))
        gtype = mujoco.mjtGeom.mjGEOM_BOX if ob.shape == "box" else mujoco.mjtGeom.mjGEOM_CYLINDER
        size = [s / 1000.0 for s in ob.size] + [0.0] * (3 - len(ob.size))
        body.add_geom(
            name=f"fx_{ob.name}",
            type=gtype,
            pos=ob.centre_mm / 1000.0,
            quat=quat,
            size=size,
            contype=0,
            conaffinity=0,
            group=FIXTURE_GROUP,
            rgba=[0.4, 0.42, 0.46, 1.0],
        )
