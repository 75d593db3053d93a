"""Declared config ranges: every value that could switch a guard off, hang a safe stop or park
the tool in the specimen is refused before anything moves, with one message naming it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

import pytest
from annotated_types import Ge, Gt, Interval, Le

from biomill_core.checks import check_config
from biomill_core.config import apply_overrides, resolve
from biomill_core.errors import ConfigError
from biomill_core.registry import Registry
from biomill_plugins.experiments import trials, window
from biomill_plugins.experiments.trials import Trial


@dataclass(frozen=True)
class Inner:
    k: Annotated[float, Interval(gt=0.0, le=1.0)] = 0.5


@dataclass(frozen=True)
class Example:
    speed: Annotated[float, Gt(0.0), Le(10.0)] = 1.0
    count: Annotated[int, Ge(1)] = 3
    pair: tuple[float, float] = (0.0, 1.0)
    free: float = 2.0
    inner: Inner = Inner()


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"speed": 0.0}, "speed must be > 0.0, got 0.0"),
        ({"speed": 11.0}, "speed must be <= 10.0, got 11.0"),
        ({"count": 0}, "count must be >= 1, got 0"),
        ({"pair": (1.0,)}, "pair needs 2 values, got 1"),
        ({"free": float("nan")}, "free must be finite, got nan"),
        ({"free": float("inf")}, "free must be finite, got inf"),
        ({"pair": (0.0, float("-inf"))}, "pair must be finite"),
        ({"inner": Inner(k=2.0)}, "k must be in (0.0, 1.0], got 2.0"),
    ],
)
def test_a_value_out_of_its_declared_range_is_named(kwargs: dict[str, Any], needle: str) -> None:
    with pytest.raises(ValueError) as err:
        check_config(Example(**kwargs))
    assert needle in str(err.value)


def test_values_in_range_pass() -> None:
    check_config(Example(speed=10.0, count=1, pair=(-1.0, 1.0), free=-3.0, inner=Inner(1.0)))


# The cases a user found (issue 20): each was accepted and then misbehaved.
@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("backend.retract_speed_mm_s=-5", "retract_speed_mm_s must be > 0.0"),
        ("backend.safe_clearance_mm=-100", "safe_clearance_mm must be >= 1.0"),
        ("controller.max_milling_force_n=inf", "max_milling_force_n must be finite"),
        ("controller.feed_mm_s=nan", "feed_mm_s must be finite"),
        ("controller.u_term=nan", "u_term must be finite"),
        ("controller.max_over_prior_mm=1e6", "max_over_prior_mm must be <= 0.3"),
        ("backend.park_offset_mm=[0]", "park_offset_mm needs 2 values, got 1"),
        ("backend.settle_s=1e5", "settle_s must be <= 5.0"),
        ("seed=-1", "seed: expected a non-negative integer, got -1"),
        ("controller.max_lag_mm=1e9", "max_lag_mm must be <= 0.2"),  # an unbounded lag push
        ("controller.e_g_ref_mm=0", "e_g_ref_mm must be > 0.0"),  # sigma_g = x / 0
    ],
)
def test_unsafe_run_values_are_refused_before_anything_moves(override: str, needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        resolve(Registry.load(), apply_overrides({}, ["task.name=eggshell", override]))
    assert needle in str(err.value)


def test_the_registry_checks_a_config_built_in_python_too() -> None:
    from biomill_core.interfaces import Backend
    from biomill_hardware.mujoco.backend import MujocoConfig

    with pytest.raises(ConfigError, match=r"backend 'mujoco': settle_s must be <= 5\.0"):
        Registry.load().get(Backend, "mujoco", MujocoConfig(settle_s=1e5))


def test_an_experiment_checks_every_trials_config_before_the_first_trial(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ran: list[int] = []

    def record(registry: Registry, overrides: Any, seed: int) -> Trial:
        ran.append(seed)
        return Trial(seed, "success", 0, 0.0, 0.0, None, ())

    monkeypatch.setattr(trials, "run_trial", record)
    cfg = window.WindowConfig(
        trials=2, shape_trials=0, controller=("open_loop", "nosuch"), workers=1
    )
    with pytest.raises(Exception, match="unknown controller 'nosuch'"):
        window.Window(cfg).run(Registry.load())
    assert ran == []
