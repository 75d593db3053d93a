"""Recorded runs: where they are kept, the catalogue read from their own properties, the viewer.

A recording describes itself: the run loop and the CLI write the task, seed, components,
config, version, start time and, at the end, the outcome as the Rerun recording property
``biomill`` (``/__properties/biomill``). The catalogue reads only those chunks.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import warnings
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from biomill_core.errors import InputError

PROPERTIES_ENTITY = "/__properties/biomill"
RRD_MAGIC = b"RRF2"


def runs_dir() -> Path:
    """``$BIOMILL_RUNS``, else ``$XDG_DATA_HOME/biomill/runs`` (``~/.local/share/biomill/runs``)."""
    root = os.environ.get("BIOMILL_RUNS")
    if root is None:
        data = os.environ.get("XDG_DATA_HOME", str(Path.home() / ".local" / "share"))
        root = str(Path(data) / "biomill" / "runs")
    return Path(root)


def new_run_path(task: str, seed: int) -> Path:
    """A fresh recording path in the runs directory, named by task, seed and UTC time."""
    d = runs_dir()
    d.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    path = d / f"{task}-seed{seed}-{stamp}.rrd"
    n = 1
    while path.exists():  # two runs in one second
        path = d / f"{task}-seed{seed}-{stamp}-{n}.rrd"
        n += 1
    return path


@dataclass(frozen=True)
class RunEntry:
    """One recording as the catalogue lists it; ``finished`` is False for a run whose writer
    stopped before the end (killed): readable up to its last flush."""

    path: str
    task: str | None
    seed: int | None
    components: dict[str, str] = field(default_factory=dict)
    outcome: str | None = None
    started: str | None = None
    sim_seconds: float | None = None
    wall_seconds: float | None = None
    version: str | None = None
    finished: bool = False

    def row(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "task": self.task,
            "seed": self.seed,
            "components": self.components,
            "outcome": self.outcome,
            "started": self.started,
            "sim_seconds": self.sim_seconds,
            "wall_seconds": self.wall_seconds,
            "version": self.version,
            "finished": self.finished,
        }


def resolve_run(run: str) -> Path:
    """``run`` as a path, or a name in the runs directory (with or without ``.rrd``)."""
    p = Path(run)
    if p.exists():
        return p
    for candidate in (runs_dir() / run, runs_dir() / f"{run}.rrd"):
        if candidate.exists():
            return candidate
    raise InputError(f"recording {run!r} does not exist (nor in the runs directory {runs_dir()})")


def check_recording(path: Path) -> None:
    """One clear line (``InputError``) unless ``path`` is a Rerun recording whose every
    message is whole (a file without a footer, from a killed writer, is fine)."""
    read_properties(path)


def read_properties(path: Path) -> dict[str, Any]:
    """The ``biomill`` recording property of ``path``, merged in the order written."""
    from rerun.chunk import RrdReader

    if not path.exists():
        raise InputError(f"recording {str(path)!r} does not exist")
    if path.is_dir():
        raise InputError(f"recording {str(path)!r} is a directory")
    with path.open("rb") as f:
        head = f.read(4)
    if head != RRD_MAGIC:
        raise InputError(f"{str(path)!r} is not a Rerun recording (.rrd)")
    out: dict[str, Any] = {}
    try:
        with warnings.catch_warnings():
            # a file without a footer (its writer was killed) is read by a whole-file scan
            warnings.simplefilter("ignore")
            chunks = RrdReader(str(path)).stream().filter(content=PROPERTIES_ENTITY)
            for chunk in chunks:
                batch = chunk.to_record_batch()
                for name in batch.schema.names:
                    if name.startswith("rerun."):
                        continue
                    values = batch.column(name).to_pylist()
                    if values:
                        v = values[-1]
                        out[name.split(":")[-1]] = v[-1] if isinstance(v, list) and v else v
    except (RuntimeError, ValueError, OSError) as exc:
        reason = str(exc).split(": ")[-1]
        raise InputError(f"recording {str(path)!r} is truncated or damaged: {reason}") from None
    return out


def entry(path: Path) -> RunEntry:
    p = read_properties(path)
    components = p.get("components")
    try:
        comp = json.loads(components) if isinstance(components, str) else {}
    except json.JSONDecodeError:
        comp = {}
    seed = p.get("seed")
    return RunEntry(
        path=str(path),
        task=p.get("task"),
        seed=int(seed) if seed is not None else None,
        components=comp,
        outcome=p.get("outcome"),
        started=p.get("started"),
        sim_seconds=p.get("sim_seconds"),
        wall_seconds=p.get("wall_seconds"),
        version=p.get("version"),
        finished=bool(p.get("finished", False)),
    )


def catalogue(directory: Path) -> list[tuple[RunEntry | None, str | None, Path]]:
    """Every .rrd under ``directory`` (newest first), and the ``.NAME.rrd.partial`` a run
    still writes or a killed one left: its entry, or why it cannot be read."""
    if not directory.is_dir():
        raise InputError(f"runs directory {str(directory)!r} does not exist")
    found = [*directory.rglob("*.rrd"), *directory.rglob(".*.rrd.partial")]
    files = sorted(found, key=lambda p: p.stat().st_mtime, reverse=True)
    out: list[tuple[RunEntry | None, str | None, Path]] = []
    for f in files:
        try:
            out.append((entry(f), None, f))
        except InputError as exc:
            out.append((None, str(exc), f))
    return out


def rerun_executable() -> str:
    """The ``rerun`` viewer installed beside this Python (the pinned rerun-sdk's)."""
    beside = Path(sys.executable).with_name("rerun")
    if beside.exists():
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        raise InputError("the rerun viewer is not installed (pip install rerun-sdk)")
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def web_command(path: Path, web_port: int, grpc_port: int) -> list[str]:
    """The Rerun viewer serving ``path`` to a browser on 127.0.0.1 only."""
    return [
        rerun_executable(),
        str(path),
        "--serve-web",
        "--bind",
        "127.0.0.1",
        "--web-viewer-port",
        str(web_port),
        "--port",
        str(grpc_port),
    ]


def web_url(web_port: int, grpc_port: int) -> str:
    proxy = f"rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
    return f"http://127.0.0.1:{web_port}/?url={proxy}"


def serve_web(path: Path, web_port: int, grpc_port: int) -> subprocess.Popen[bytes]:
    """Start the web viewer serving ``path``; the caller prints the URL and waits."""
    return subprocess.Popen(web_command(path, web_port, grpc_port))


def view_native(path: Path) -> int:
    """Open ``path`` in the native viewer; returns its exit status."""
    return subprocess.call([rerun_executable(), str(path)])
