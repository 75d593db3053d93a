"""Recorders: Rerun (.rrd files) and a null recorder."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from biomill_core.component import ComponentSpec, NoConfig
from biomill_core.errors import InputError
from biomill_core.geometry import Points
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Recorder
from biomill_core.values import Image


class NullRecorder(Recorder):
    """Discards everything: for benchmarks and runs nobody will look at."""

    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def set_time(self, step: int, sim_s: float) -> None:
        pass

    def scalar(self, entity: str, value: float) -> None:
        pass

    def points(self, entity: str, points: Points[Any], labels: Sequence[int] | None = None) -> None:
        pass

    def curve(self, entity: str, x: Sequence[float], y: Sequence[float]) -> None:
        pass

    def image(self, entity: str, image: Image) -> None:
        pass

    def text(self, entity: str, message: str) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class RerunConfig:
    """``path``: the .rrd to write; an existing one is refused unless ``overwrite``."""

    path: str = "biomill.rrd"
    application_id: str = "biomill"
    overwrite: bool = False


class RerunRecorder(Recorder):
    """Writes a Rerun recording; timelines ``step`` (k) and ``sim`` (simulated seconds).

    Entities are prefixed by their frame where they hold geometry, e.g. ``mi/surface``.
    The stream goes to ``.NAME.partial`` beside ``path`` and is renamed onto ``path`` by
    ``close``, so an existing recording is replaced only by a finished one; a killed run
    leaves its partial file, readable up to its last flush. ``path.lock`` (the writer's pid)
    keeps a second live run off the same path.
    """

    def __init__(self, config: RerunConfig) -> None:
        self.config = config
        path = Path(config.path)
        if not path.parent.exists():
            raise InputError(f"recording directory {str(path.parent)!r} does not exist")
        if path.exists() and not config.overwrite:
            raise InputError(
                f"recording {str(path)!r} exists; choose another path, or pass --overwrite "
                "(recorder.overwrite=true)"
            )
        self._path = path
        self._lock = _take_lock(path.with_name(path.name + ".lock"))
        self._partial = path.with_name(f".{path.name}.partial")
        self._stream = rr.RecordingStream(config.application_id)
        try:
            self._stream.save(str(self._partial))
        except Exception as exc:  # rerun raises its own types for an unwritable file
            self._lock.unlink(missing_ok=True)
            raise InputError(f"cannot write recording {str(path)!r}: {exc}") from None

    def set_time(self, step: int, sim_s: float) -> None:
        self._stream.set_time("step", sequence=step)
        self._stream.set_time("sim", duration=sim_s)

    def scalar(self, entity: str, value: float) -> None:
        self._stream.log(entity, rr.Scalars(float(value)))

    def points(self, entity: str, points: Points[Any], labels: Sequence[int] | None = None) -> None:
        ids = None if labels is None else np.asarray(labels, dtype=np.uint16)
        self._stream.log(entity, rr.Points3D(points.xyz, class_ids=ids, radii=0.01))

    def curve(self, entity: str, x: Sequence[float], y: Sequence[float]) -> None:
        strip = np.column_stack([np.asarray(x, float), np.asarray(y, float)])
        self._stream.log(entity, rr.LineStrips2D([strip]))

    def image(self, entity: str, image: Image) -> None:
        self._stream.log(entity, rr.Image(image.pixels))

    def text(self, entity: str, message: str) -> None:
        self._stream.log(entity, rr.TextLog(message))

    def close(self) -> None:
        self._stream.flush()
        self._stream.disconnect()
        try:
            os.replace(self._partial, self._path)
        finally:
            self._lock.unlink(missing_ok=True)


def _take_lock(lock: Path) -> Path:
    """Create ``lock`` holding this pid; a lock whose process is gone is taken over."""
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or "0")
            except (OSError, ValueError):
                pid = 0
            if pid > 0 and _alive(pid):
                raise InputError(
                    f"recording {str(lock.with_suffix(''))!r} is being written by process {pid}"
                    "; choose another path"
                ) from None
            lock.unlink(missing_ok=True)  # stale: its writer is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return lock
    raise InputError(f"cannot take the recording lock {str(lock)!r}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(Recorder, "null", NullRecorder, NoConfig, "Discards everything logged."),
        ComponentSpec(
            Recorder,
            "rerun",
            RerunRecorder,
            RerunConfig,
            "Writes every stage to a Rerun .rrd recording.",
        ),
    ]
