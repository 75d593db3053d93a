"""Where biomill finds shared data and keeps what it derives from it.

Derived data (meshes, thickness maps, trained weights) is built at run or install time into
the cache and never committed: the maga2017 data is GPL-3.0.
"""

from __future__ import annotations

import fcntl
import os
import pickle
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from biomill_core.errors import InputError

CORRUPT_FILE_ERRORS: tuple[type[BaseException], ...] = (
    OSError,
    ValueError,
    KeyError,
    EOFError,
    zipfile.BadZipFile,
    pickle.UnpicklingError,
)
"""What reading a truncated or foreign .npz or torch file raises (a cache entry is rebuilt)."""


def load_weights_file(path: Path, what: str, rebuild: str) -> Any:
    """``torch.load(weights_only=True)``, or one line naming the file and how to rebuild it
    (never torch's advice to load unsafely)."""
    import torch

    errors: tuple[type[BaseException], ...] = (*CORRUPT_FILE_ERRORS, RuntimeError)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except errors as exc:
        # torch's own message advises weights_only=False, which would run the file's code
        raise InputError(
            f"{what}: {str(path)!r} is not a readable weights file ({type(exc).__name__}); "
            f"rebuild it with {rebuild}"
        ) from None


def cache_dir(*parts: str) -> Path:
    """``$BIOMILL_CACHE`` or ``$XDG_CACHE_HOME/biomill`` (default ``~/.cache/biomill``)."""
    root = os.environ.get("BIOMILL_CACHE")
    if root is None:
        xdg = os.environ.get("XDG_CACHE_HOME", str(Path.home() / ".cache"))
        root = str(Path(xdg) / "biomill")
    path = Path(root).joinpath(*parts)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(
            f"cache directory {str(path)!r} cannot be made ({exc.strerror}): set BIOMILL_CACHE "
            "to a writable directory"
        ) from None
    if not os.access(path, os.W_OK):
        raise InputError(
            f"cache directory {str(path)!r} is not writable: set BIOMILL_CACHE to a writable "
            "directory"
        )
    return path


def maga2017_dir(override: str | None = None) -> Path:
    """The maga2017 data: ``override``, else ``$BIOMILL_MAGA2017``, else ``../shared/data/maga2017``
    beside the project checkout (the layout of this project's workplace)."""
    candidates = [override] if override else []
    env = os.environ.get("BIOMILL_MAGA2017")
    if env and not override:
        candidates.append(env)
    if not candidates:
        here = Path(__file__).resolve()
        candidates += [str(p / "shared" / "data" / "maga2017") for p in here.parents]
        candidates.append(str(Path.cwd().parent / "shared" / "data" / "maga2017"))
    for c in candidates:
        if c and (Path(c) / "templates").is_dir():
            return Path(c)
    where = override or os.environ.get("BIOMILL_MAGA2017") or "../shared/data/maga2017"
    raise InputError(
        f"maga2017 data not found at {where!r}: expected a directory with templates/ "
        "(and targets/, target_landmarks/); pass --atlas/--targets or set BIOMILL_MAGA2017"
    )


@contextmanager
def cache_lock(entry: Path) -> Iterator[None]:
    """Hold an exclusive lock for building cache ``entry`` (``ENTRY.lock`` beside it): a second
    process that needs the same entry waits, then reads what the first one wrote, instead of
    building it too. The lock goes with the process if it dies."""
    with open(entry.with_name(entry.name + ".lock"), "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
