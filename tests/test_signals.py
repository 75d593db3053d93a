"""Ctrl-C and SIGTERM end a real ``biomill run`` through the safe stop: spindle off, tool
retracted, the recording finished and saying how the run ended. Unit: one run per case."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

BIOMILL = str(Path(sys.executable).with_name("biomill"))


def _start(tmp_path: Path) -> tuple[subprocess.Popen[str], Path]:
    rrd = tmp_path / "run.rrd"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.Popen(
        [BIOMILL, "run", "eggshell", "--seed", "1", "--record", str(rrd), "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    return proc, rrd


def _entities(path: Path) -> set[str]:
    return {chunk.entity_path for chunk in RrdReader(str(path)).stream()}


@pytest.mark.slow
@pytest.mark.parametrize(
    ("signals", "after_s", "code"),
    [
        ((signal.SIGINT,), 25.0, 130),  # during the set-up stages
        ((signal.SIGINT, signal.SIGINT), 90.0, 130),  # a double Ctrl-C, later (milling)
        ((signal.SIGTERM,), 90.0, 143),
    ],
)
def test_a_signal_ends_the_run_in_the_safe_stop(
    tmp_path: Path, signals: tuple[int, ...], after_s: float, code: int
) -> None:
    proc, rrd = _start(tmp_path)
    time.sleep(after_s)
    assert proc.poll() is None, "the run ended before the signal"
    for s in signals:
        proc.send_signal(s)
        time.sleep(0.2)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == code, err[-2000:]
    result = json.loads(out)
    name = signal.Signals(signals[0]).name
    assert result["interrupted"] == name
    assert result["fault"].startswith(f"aborted: {name} during ")
    state = result["safe_state"]
    assert state["spindle_running"] is False and state["problems"] == []
    assert state["tip_r_mm"][2] > 5.0  # parked up and aside, not in the specimen
    assert rrd.exists() and {"/run/end", "/run/fault"} <= _entities(rrd)
