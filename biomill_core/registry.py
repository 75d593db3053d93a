"""A typed facade over pluggy: components by interface and name, validated at load time."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import inspect
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import pluggy

from biomill_core import hookspecs
from biomill_core.checks import check_config
from biomill_core.component import Component, ComponentSpec
from biomill_core.errors import ConfigError, PluginError, UsageError
from biomill_core.interfaces import KIND_NAMES, KINDS

K = TypeVar("K", bound=Component)


@dataclass(frozen=True)
class Entry:
    """A validated spec and where it came from."""

    spec: ComponentSpec[Any, Any]
    plugin: str
    distribution: str

    @property
    def kind_name(self) -> str:
        return KIND_NAMES[self.spec.kind]


def kind_of(name: str) -> type[Component]:
    for kind, kname in KIND_NAMES.items():
        if kname == name:
            return kind
    raise UsageError(f"unknown component kind {name!r}; valid: {', '.join(KIND_NAMES.values())}")


class Registry:
    """Every component of every installed plugin, queried by interface and name.

    ``Registry.load()`` reads the entry-point group ``biomill``; ``extra_plugins`` adds
    in-process plugins (tests, notebooks) under the distribution name ``<local>``.
    """

    def __init__(self, entries: Iterable[Entry]) -> None:
        self._entries: dict[tuple[type[Component], str], Entry] = {}
        for entry in entries:
            key = (entry.spec.kind, entry.spec.name)
            if key in self._entries:
                other = self._entries[key]
                raise PluginError(
                    f"two {entry.kind_name} components named {entry.spec.name!r}: plugin "
                    f"{other.plugin!r} ({other.distribution}) and plugin {entry.plugin!r} "
                    f"({entry.distribution}); rename one"
                )
            self._entries[key] = entry

    @classmethod
    def load(cls, extra_plugins: Sequence[object] = (), entry_points: bool = True) -> Registry:
        pm = pluggy.PluginManager(hookspecs.PROJECT)
        pm.add_hookspecs(hookspecs)
        dists: dict[int, str] = {}
        plugins: list[tuple[object, str]] = []
        if entry_points:
            for ep in importlib.metadata.entry_points(group=hookspecs.PROJECT):
                dist = ep.dist.name if ep.dist is not None else "<unknown>"
                try:
                    obj = ep.load()
                except Exception as exc:
                    raise PluginError(
                        f"plugin {ep.name!r} ({dist}): cannot load {ep.value!r}: {exc}"
                    ) from exc
                plugins.append((obj, ep.name))
                dists[id(obj)] = dist
        plugins.extend((extra, getattr(extra, "__name__", repr(extra))) for extra in extra_plugins)
        for obj, name in plugins:
            if pm.is_registered(obj):
                continue
            try:
                pm.register(obj, name=name)
            except (pluggy.PluginValidationError, ValueError) as exc:
                dist = dists.get(id(obj), "<local>")
                raise PluginError(f"plugin {name!r} ({dist}) is invalid: {exc}") from None
        entries: list[Entry] = []
        seen: set[int] = set()
        for plugin, _ in plugins:  # registration order, so errors read the same every run
            if id(plugin) in seen or not pm.is_registered(plugin):
                continue
            seen.add(id(plugin))
            name = pm.get_name(plugin) or repr(plugin)
            dist = dists.get(id(plugin), "<local>")
            impl = getattr(plugin, "biomill_components", None)
            if impl is None:
                continue
            specs = impl()
            if not isinstance(specs, Sequence):
                raise PluginError(
                    f"plugin {name!r} ({dist}): biomill_components() must return a sequence "
                    f"of ComponentSpec, got {type(specs).__name__}"
                )
            entries.extend(Entry(validate(s, name, dist), name, dist) for s in specs)
        return cls(entries)

    def entries(self) -> list[Entry]:
        return sorted(self._entries.values(), key=lambda e: (e.kind_name, e.spec.name))

    def names(self, kind: type[Component]) -> list[str]:
        return sorted(name for (k, name) in self._entries if k is kind)

    def spec(self, kind: type[K], name: str) -> ComponentSpec[K, Any]:
        entry = self._entries.get((kind, name))
        if entry is None:
            valid = ", ".join(self.names(kind)) or "(none installed)"
            raise UsageError(f"unknown {KIND_NAMES[kind]} {name!r}; valid: {valid}")
        spec: ComponentSpec[K, Any] = entry.spec
        return spec

    def get(self, kind: type[K], name: str, config: object | None = None) -> K:
        """Build the component ``name`` of interface ``kind``, configured and sealed."""
        spec = self.spec(kind, name)
        if config is None:
            config = spec.config()
        elif not isinstance(config, spec.config):
            raise ConfigError(
                f"{KIND_NAMES[kind]} {name!r} takes a {spec.config.__name__}, "
                f"got {type(config).__name__}"
            )
        try:
            check_config(config)
        except ValueError as exc:
            raise ConfigError(f"{KIND_NAMES[kind]} {name!r}: {exc}") from None
        component = spec.factory(config)
        component.seal()
        return component


def validate(spec: object, plugin: str, dist: str) -> ComponentSpec[Any, Any]:
    """Check one exported spec against its interface; raise ``PluginError`` naming the plugin."""

    def fail(why: str) -> PluginError:
        label = getattr(spec, "name", "?")
        return PluginError(f"plugin {plugin!r} ({dist}), component {label!r}: {why}")

    if not isinstance(spec, ComponentSpec):
        raise fail(f"expected a ComponentSpec, got {type(spec).__name__}")
    if spec.kind not in KINDS:
        raise fail(
            f"kind {spec.kind!r} is not a biomill interface; valid: "
            + ", ".join(k.__name__ for k in KINDS)
        )
    if not isinstance(spec.name, str) or not spec.name.isidentifier():
        raise fail("name must be a non-empty identifier (letters, digits, underscores)")
    if not inspect.isclass(spec.factory) or not issubclass(spec.factory, spec.kind):
        label = getattr(spec.factory, "__name__", repr(spec.factory))
        raise fail(f"{label} does not subclass {spec.kind.__name__}")
    if inspect.isabstract(spec.factory):
        missing = ", ".join(sorted(getattr(spec.factory, "__abstractmethods__", ())))
        raise fail(f"{spec.factory.__name__} does not implement {missing}")
    for attr, want in _interface_methods(spec.kind):
        got = inspect.getattr_static(spec.factory, attr)
        if isinstance(want, property):
            if not isinstance(got, property):
                raise fail(f"{spec.factory.__name__}.{attr} must be a property")
            continue
        if not callable(got):
            raise fail(f"{spec.factory.__name__}.{attr} must be a method")
        want_p = _params(want)
        got_p = _params(got)
        if want_p != got_p:
            raise fail(
                f"{spec.factory.__name__}.{attr}{_fmt(got_p)} does not match "
                f"{spec.kind.__name__}.{attr}{_fmt(want_p)}"
            )
    if not (dataclasses.is_dataclass(spec.config) and isinstance(spec.config, type)):
        raise fail("config must be a dataclass type")
    if not spec.config.__dataclass_params__.frozen:  # type: ignore[attr-defined]
        raise fail(f"config {spec.config.__name__} must be a frozen dataclass")
    try:
        spec.config()
    except TypeError as exc:
        raise fail(f"every field of {spec.config.__name__} needs a default ({exc})") from None
    if not spec.description or "\n" in spec.description:
        raise fail("description must be one non-empty line")
    return spec


def _interface_methods(kind: type[Component]) -> list[tuple[str, Any]]:
    out = []
    for attr in sorted(getattr(kind, "__abstractmethods__", ())):
        out.append((attr, inspect.getattr_static(kind, attr)))
    return out


def _params(fn: Any) -> list[tuple[str, inspect._ParameterKind]]:
    return [(p.name, p.kind) for p in inspect.signature(fn).parameters.values()]


def _fmt(params: list[tuple[str, inspect._ParameterKind]]) -> str:
    return "(" + ", ".join(name for name, _ in params) + ")"
