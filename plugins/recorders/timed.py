"""A recorder that times the one it wraps: what recording costs a run (``bench e2e``)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from biomill_core.interfaces import Recorder


class RecorderTime:
    """Wall and process CPU seconds spent inside the wrapped recorder's calls so far."""

    def __init__(self) -> None:
        self.wall_s = 0.0
        self.cpu_s = 0.0


def timed(inner: Recorder) -> tuple[Recorder, RecorderTime]:
    """``inner`` behind every method of the Recorder interface, each call timed."""
    spent = RecorderTime()

    def wrap(name: str) -> Callable[..., Any]:
        call = getattr(inner, name)

        def method(self: Recorder, *args: Any, **kwargs: Any) -> Any:
            w, c = time.perf_counter(), time.process_time()
            try:
                return call(*args, **kwargs)
            finally:
                spent.wall_s += time.perf_counter() - w
                spent.cpu_s += time.process_time() - c

        return method

    # every abstract method, so a method added to the interface is timed (or fails to build)
    methods = {name: wrap(name) for name in sorted(Recorder.__abstractmethods__)}
    cls = type(f"Timed{type(inner).__name__}", (Recorder,), methods)
    wrapped: Recorder = cls()
    return wrapped, spent
