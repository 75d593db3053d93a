"""The rig's fixtures in the MuJoCo scene change neither its physics nor its images."""

from __future__ import annotations

import mujoco
import numpy as np

from biomill_hardware.mujoco.fixtures import FIXTURE_GROUP, add_fixtures, fixtures
from biomill_hardware.mujoco.robot import READY_Q, Servo, _unobserved_stages
from biomill_hardware.mujoco.scene import build_scene


def _run(scene_model: mujoco.MjModel, scene_data: mujoco.MjData) -> np.ndarray:
    servo = Servo(scene_model, scene_data)
    servo.hold(READY_Q)
    servo.command(READY_Q + 0.01)
    servo.run(200)
    return np.array(scene_data.qpos)


def test_fixtures_add_geoms_but_no_contact_rendering_or_physics() -> None:
    plain = build_scene()
    obstacles = fixtures("mouse")
    fitted = build_scene([lambda spec: add_fixtures(spec, obstacles)])
    assert fitted.model.ngeom == plain.model.ngeom + len(obstacles)
    ids = [fitted.model.geom(f"fx_{o.name}").id for o in obstacles]
    assert np.all(fitted.model.geom_contype[ids] == 0)
    assert np.all(fitted.model.geom_conaffinity[ids] == 0)
    assert np.all(fitted.model.geom_group[ids] == FIXTURE_GROUP)
    assert mujoco.MjvOption().geomgroup[FIXTURE_GROUP] == 0  # hidden by default rendering
    # the contact stage stays provably empty and the trajectory is bit-identical
    assert _unobserved_stages(fitted.model) == _unobserved_stages(plain.model)
    assert np.array_equal(_run(plain.model, plain.data), _run(fitted.model, fitted.data))


def test_fixture_sets_name_their_parts() -> None:
    assert [o.name for o in fixtures("egg")] == ["objective", "egg_cradle"]
    names = {o.name for o in fixtures("mouse")}
    assert {"objective", "ear_bar_left", "ear_bar_right", "bite_bar", "nose_clamp"} == names
    assert fixtures("none") == ()
