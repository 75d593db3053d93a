"""The rig's fixtures in the MuJoCo scene change neither its physics nor its images."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from biomill_hardware.mujoco.fixtures import FIXTURE_GROUP, add_fixtures
from biomill_hardware.mujoco.robot import READY_Q, Servo, _unobserved_stages
from biomill_hardware.mujoco.scene import WORKSPACE_CENTRE_R_MM, build_scene
from biomill_plugins.trajectory.obstacles import WORKSPACE_CENTRE_R_MM as HOLDER_R_MM
from biomill_plugins.trajectory.obstacles import fixtures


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


def test_the_planners_holder_point_is_the_rigs() -> None:
    assert np.array_equal(HOLDER_R_MM, WORKSPACE_CENTRE_R_MM)


def test_fixture_sets_name_their_parts() -> None:
    assert [o.name for o in fixtures("egg")] == ["objective", "egg_cradle"]
    names = {o.name for o in fixtures("mouse")}
    assert {"objective", "ear_bar_left", "ear_bar_right", "bite_bar", "nose_clamp"} == names
    assert fixtures("none") == ()


@pytest.mark.slow  # one small render of an egg scene, twice: ~60 s on a loaded machine
def test_the_microscope_does_not_see_the_fixtures() -> None:
    from biomill_hardware.mujoco.microscope import MicroscopeConfig, add_microscope
    from biomill_hardware.specimens import make_specimen

    centre = tuple(float(v) for v in WORKSPACE_CENTRE_R_MM)
    truth = make_specimen("egg", 0, holder_r_mm=centre)  # type: ignore[arg-type]
    small = MicroscopeConfig(width=160, height=120, hfield_max_vertices=20_000)
    images = []
    for with_fixtures in (False, True):
        boxes: list[object] = []

        def add(spec: mujoco.MjSpec, box: list[object] = boxes) -> None:
            box.append(add_microscope(spec, truth, small))

        extra = [lambda spec: add_fixtures(spec, fixtures("egg"))] if with_fixtures else []
        scene = build_scene([*extra, add])
        mujoco.mj_forward(scene.model, scene.data)
        renderer = mujoco.Renderer(scene.model, 120, 160)
        renderer.update_scene(scene.data, boxes[0].cam_names[0])  # type: ignore[attr-defined]
        images.append(renderer.render().copy())
        renderer.close()
    assert images[0].std() > 1.0  # the specimen is in view
    assert np.array_equal(images[0], images[1])
