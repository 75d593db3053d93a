from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from biomill_core.component import ComponentSpec
from biomill_core.config import apply_overrides, resolve
from biomill_core.errors import ConfigError, UsageError
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import MillingController, Task
from biomill_core.registry import Registry
from biomill_plugins import recorders

from doubles import DoublesPlugin, ScriptedController, SquareConfig, SquareTask, StepsConfig


@pytest.fixture()
def registry() -> Registry:
    return Registry.load([DoublesPlugin(), recorders], entry_points=False)


def test_task_defaults_fill_every_role(registry: Registry) -> None:
    cfg = resolve(registry, {"task": {"name": "square", "side_mm": 2}, "seed": 5})
    assert cfg.seed == 5
    assert cfg.task.config.side_mm == 2.0  # an integer widens to a float
    assert cfg.components["controller"].name == "fake"
    assert cfg.components["recorder"].name == "null"


class TunedSquare(SquareTask):
    def component_defaults(self) -> Mapping[str, Mapping[str, Any]]:
        return {"controller": {"steps": 3}}  # the scripted controller's, "calibrated" for it


class TunedPlugin:
    __name__ = "tuned"

    @hookimpl
    def biomill_components(self) -> list[ComponentSpec[Any, Any]]:
        return [
            ComponentSpec(Task, "tuned", TunedSquare, SquareConfig, "Calibrated square."),
            ComponentSpec(MillingController, "other", ScriptedController, StepsConfig, "Other."),
        ]


def test_a_tasks_calibrated_parameters_apply_and_the_config_overrides_them() -> None:
    registry = Registry.load([DoublesPlugin(), TunedPlugin(), recorders], entry_points=False)
    assert resolve(registry, {"task": "square"}).components["controller"].config.steps == 2
    assert resolve(registry, {"task": "tuned"}).components["controller"].config.steps == 3
    raw = apply_overrides({"task": "tuned"}, ["controller.steps=7"])
    assert resolve(registry, raw).components["controller"].config.steps == 7
    # another controller than the task's default does not get the task's values
    raw = apply_overrides({"task": "tuned"}, ["controller.name=other"])
    assert resolve(registry, raw).components["controller"].config.steps == 2


def test_overrides_set_params_and_names(registry: Registry) -> None:
    raw = apply_overrides(
        {"task": "square"}, ["controller.steps=7", "recorder.name=list", "seed=2"]
    )
    cfg = resolve(registry, raw)
    assert cfg.components["controller"].config.steps == 7
    assert cfg.components["recorder"].name == "list"
    assert cfg.seed == 2


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (
            {"task": "square", "colour": 1},
            "unknown config key 'colour'; valid: seed, task, backend",
        ),
        (
            {"task": "square", "controller": {"stepz": 1}},
            "unknown key 'stepz' for controller 'fake'; valid: name, steps, fault_at",
        ),
        (
            {"task": "square", "controller": {"steps": "many"}},
            "controller 'fake': steps: expected an integer, got 'many'",
        ),
        ({"task": "square", "controller": {"steps": 1.5}}, "expected an integer"),
        (
            {"task": "square", "registrar": "semantic_icp"},
            "unknown registrar 'semantic_icp'; valid: fake",
        ),
        ({"task": "circle"}, "unknown task 'circle'; valid: square"),
        ({"task": {"name": "square", "side_mm": 9.0}}, "side_mm must lie in 0.1-4.0 mm"),
        ({}, "a task is required; valid: square"),
    ],
)
def test_bad_config_names_the_valid_choices(registry: Registry, raw: dict, message: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(UsageError) as info:
        resolve(registry, raw)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_malformed_set_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        apply_overrides({}, ["controller.steps"])


def test_a_runs_resolved_config_reads_back_to_the_same_run(tmp_path: Path) -> None:
    import json

    from biomill_core.cli import read_config, resolved_config

    registry = Registry.load()
    first = resolve(
        registry,
        apply_overrides(
            {},
            [
                "task.name=mouse_cranial_window",
                "task.shape=obround",
                "seed=7",
                "controller.feed_mm_s=0.4",
            ],
        ),
    )
    path = tmp_path / "result.json"
    path.write_text(json.dumps({"outcome": "x", "config": resolved_config(first)}))
    again = resolve(registry, read_config(path))
    assert again == first
    assert (
        again.components["controller"].config.gamma_th
        == first.components["controller"].config.gamma_th
    )  # the task's calibrated value travels too


@pytest.mark.parametrize(
    "path", sorted((Path(__file__).parents[1] / "configs").rglob("*.toml")), ids=str
)
def test_every_shipped_config_resolves(path: Path) -> None:
    from biomill_core.config import read_toml

    cfg = resolve(Registry.load(), read_toml(path))
    assert cfg.task.name == path.stem  # configs/<set>/<task>.toml
