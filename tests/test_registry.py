from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import pytest

from biomill_core.component import ComponentSpec, NoConfig
from biomill_core.errors import PluginError, UsageError
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import BoundaryPerceiver, MillingController, Registrar
from biomill_core.registry import Registry
from biomill_core.values import BoundaryEstimate, MillingSample, ProbeResponse, Wrench

from doubles import DoublesPlugin, FakePerceiver, ScriptedController


class _Plugin:
    def __init__(self, name: str, specs: list[Any]) -> None:
        self.__name__ = name
        self._specs = specs

    @hookimpl
    def biomill_components(self) -> list[Any]:
        return self._specs


def _load(*specs: Any) -> Registry:
    return Registry.load([_Plugin("my_plugin", list(specs))], entry_points=False)


def test_get_is_typed_built_and_sealed() -> None:
    reg = Registry.load([DoublesPlugin()], entry_points=False)
    ctl = reg.get(MillingController, "fake")
    assert isinstance(ctl, ScriptedController)
    assert ctl.config.steps == 2
    with pytest.raises(AttributeError, match="immutable"):
        ctl.config = None  # type: ignore[assignment]


def test_unknown_name_lists_valid_choices() -> None:
    reg = Registry.load([DoublesPlugin()], entry_points=False)
    with pytest.raises(UsageError, match="unknown registrar 'nope'; valid: fake"):
        reg.get(Registrar, "nope")


def test_duplicate_names_name_both_plugins() -> None:
    spec = ComponentSpec(BoundaryPerceiver, "dup", FakePerceiver, NoConfig, "x")
    a, b = _Plugin("lab_a", [spec]), _Plugin("lab_b", [spec])
    with pytest.raises(PluginError, match=r"two perceiver components named 'dup'.*lab_a.*lab_b"):
        Registry.load([a, b], entry_points=False)


class _NotAPerceiver:
    def __init__(self, config: NoConfig) -> None:
        pass


class _Abstract(BoundaryPerceiver):
    def __init__(self, config: NoConfig) -> None:
        self.config = config


class _WrongSignature(BoundaryPerceiver):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def estimate(self, probes: Sequence[ProbeResponse]) -> BoundaryEstimate:  # type: ignore[override]
        raise NotImplementedError


@dataclass
class _Mutable:
    x: int = 1


@dataclass(frozen=True)
class _NoDefault:
    x: int


@pytest.mark.parametrize(
    ("factory", "config", "why"),
    [
        (_NotAPerceiver, NoConfig, "does not subclass BoundaryPerceiver"),
        (_Abstract, NoConfig, "does not implement estimate"),
        (_WrongSignature, NoConfig, r"estimate\(self, probes\) does not match .*milling"),
        (FakePerceiver, _Mutable, "must be a frozen dataclass"),
        (FakePerceiver, _NoDefault, "needs a default"),
    ],
)
def test_invalid_implementations_are_refused_at_load(factory: Any, config: Any, why: str) -> None:
    spec = ComponentSpec(BoundaryPerceiver, "bad", factory, config, "x")
    with pytest.raises(
        PluginError, match=rf"plugin 'my_plugin' \(<local>\), component 'bad': .*{why}"
    ):
        _load(spec)


def test_description_must_be_one_line() -> None:
    with pytest.raises(PluginError, match="one non-empty line"):
        _load(ComponentSpec(BoundaryPerceiver, "bad", FakePerceiver, NoConfig, ""))


def test_builtin_entry_points_load_with_their_distribution() -> None:
    reg = Registry.load()
    rows = {(e.kind_name, e.spec.name): e.distribution for e in reg.entries()}
    assert rows[("recorder", "rerun")] == "biomill"
    assert rows[("recorder", "null")] == "biomill"


def test_estimate_signature_is_what_doubles_use() -> None:
    # Guards the interface itself: the doubles' signature is the contract's.
    est = FakePerceiver(NoConfig()).estimate(
        [], [MillingSample(0, 0, Wrench([0, 0, 1.0], [0, 0, 0], 0.0))]
    )
    assert est.gamma_trans == 1.0
