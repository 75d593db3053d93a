"""Declared ranges of config fields, checked the same way for every component.

A config dataclass states a field's range next to it, with annotated-types' bounds:

    feed_mm_s: Annotated[float, Gt(0), Le(5.0)] = 0.5

``check_config`` refuses any float that is not finite (no config value may be NaN or
infinite: an infinite limit switches its guard off), any fixed-length tuple of the wrong
length, and any value outside its declared bounds, with one message that names the field,
the value and the valid range. The registry checks every config it builds a component from.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import typing
from typing import Any

import annotated_types as at

_SYMBOL = {at.Gt: ">", at.Ge: ">=", at.Lt: "<", at.Le: "<="}
_OPS = {">": operator.gt, ">=": operator.ge, "<": operator.lt, "<=": operator.le}


def check_config(config: object) -> None:
    """Raise ``ValueError`` naming the first field of ``config`` out of its range."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        return
    hints = typing.get_type_hints(type(config), include_extras=True)
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        hint = hints.get(f.name, Any)
        bounds: tuple[Any, ...] = ()
        if typing.get_origin(hint) is typing.Annotated:
            hint, *meta = typing.get_args(hint)
            bounds = tuple(meta)
        _check_value(f.name, value, hint, bounds)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            check_config(value)


def _check_value(name: str, value: Any, hint: Any, bounds: tuple[Any, ...]) -> None:
    items = value if isinstance(value, tuple) else (value,)
    if isinstance(value, tuple):
        args = typing.get_args(hint)
        if args and Ellipsis not in args and len(args) != len(value):
            raise ValueError(f"{name} needs {len(args)} values, got {len(value)}: {value!r}")
    for v in items:
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v!r}")
        if isinstance(v, bool) or not isinstance(v, int | float):
            continue
        for b in bounds:
            for kind, sym in _SYMBOL.items():
                if isinstance(b, kind):
                    limit = getattr(b, kind.__name__.lower())
                    if not _holds(v, sym, limit):
                        raise ValueError(f"{name} must be {sym} {limit}, got {v!r}")
            if isinstance(b, at.Interval):
                for sym, limit in ((">", b.gt), (">=", b.ge), ("<", b.lt), ("<=", b.le)):
                    if limit is not None and not _holds(v, sym, limit):
                        raise ValueError(f"{name} must be {_interval(b)}, got {v!r}")


def _holds(v: float, sym: str, limit: Any) -> bool:
    return bool(_OPS[sym](v, limit))


def _interval(b: at.Interval) -> str:
    lo = f"({b.gt}" if b.gt is not None else f"[{b.ge}" if b.ge is not None else "(-inf"
    hi = f"{b.lt})" if b.lt is not None else f"{b.le}]" if b.le is not None else "inf)"
    return f"in {lo}, {hi}"
