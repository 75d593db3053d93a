from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from biomill_core.errors import InputError
from biomill_core.frames import Mi
from biomill_core.geometry import Points
from biomill_core.values import Image
from biomill_plugins.recorders import RerunConfig, RerunRecorder


def test_rerun_recorder_writes_every_entity(tmp_path: Path) -> None:
    path = tmp_path / "run.rrd"
    rec = RerunRecorder(RerunConfig(path=str(path)))
    for k in range(3):
        rec.set_time(k, 0.5 * k)
        rec.scalar("controller/u_k", 1.0 / (k + 1))
    rec.points("mi/surface", Points(Mi, np.random.default_rng(0).normal(size=(10, 3))), [1] * 10)
    rec.curve("perception/probe_0", [0.0, 0.01, 0.02], [0.0, 0.5, 0.7])
    rec.image("mscs/left", Image(np.zeros((4, 5, 3), np.uint8)))
    rec.text("run/end", "completed")
    rec.close()
    rows: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    for entity in (
        "/controller/u_k",
        "/mi/surface",
        "/perception/probe_0",
        "/mscs/left",
        "/run/end",
    ):
        assert entity in rows, rows
    assert rows["/controller/u_k"] == 3


def _entities(path: Path) -> set[str]:
    return {chunk.entity_path for chunk in RrdReader(str(path)).stream()}


def test_a_recording_appears_only_when_finished_and_an_existing_one_is_kept(
    tmp_path: Path,
) -> None:
    path = tmp_path / "run.rrd"
    first = RerunRecorder(RerunConfig(path=str(path)))
    first.text("run/end", "first")
    assert not path.exists()  # still being written, beside it
    first.close()
    assert path.exists() and not (tmp_path / "run.rrd.lock").exists()
    with pytest.raises(InputError, match="exists; choose another path, or pass --overwrite"):
        RerunRecorder(RerunConfig(path=str(path)))
    second = RerunRecorder(RerunConfig(path=str(path), overwrite=True))
    second.text("run/second", "x")
    assert "/run/end" in _entities(path)  # the old one stays until the new one is done
    second.close()
    assert "/run/second" in _entities(path)


def test_a_path_another_live_run_writes_is_refused_and_a_stale_lock_taken_over(
    tmp_path: Path,
) -> None:
    path = tmp_path / "run.rrd"
    live = RerunRecorder(RerunConfig(path=str(path)))
    with pytest.raises(InputError, match=f"being written by process {os.getpid()}"):
        RerunRecorder(RerunConfig(path=str(path), overwrite=True))
    live.close()
    gone = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    (tmp_path / "run.rrd.lock").write_text(gone.stdout.strip())  # its writer has exited
    rec = RerunRecorder(RerunConfig(path=str(path), overwrite=True))
    rec.close()
    assert path.exists()
