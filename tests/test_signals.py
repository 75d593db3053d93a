"""Ctrl-C and SIGTERM end a real ``biomill run`` through the safe stop: spindle off, tool
retracted, the recording finished and saying how the run ended. Unit: one run per case."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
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


def _wait_for(proc: subprocess.Popen[str], rrd: Path, entity: str) -> None:
    """Until the run's partial recording (readable to its last flush, ~1 s behind) holds
    ``entity``: a signal then lands in a known stage whatever the machine's speed (a fixed
    90 s wait outlasts the 67 s wall a whole run took alone on the idle machine)."""
    partial = rrd.with_name(f".{rrd.name}.partial")
    deadline = time.monotonic() + 600.0
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"the run ended before {entity} was recorded"
        time.sleep(0.5)
        if not partial.exists():
            continue
        try:
            with warnings.catch_warnings():  # a partial file has no footer
                warnings.simplefilter("ignore")
                if entity in _entities(partial):
                    return
        except (RuntimeError, ValueError, OSError):  # a message half written: read again
            continue
    raise AssertionError(f"{entity} not recorded within 600 s")


@pytest.mark.slow
@pytest.mark.parametrize(
    ("signals", "after", "code"),
    [
        ((signal.SIGINT,), "/r/mi/left", 130),  # once the pair is captured: set-up stages
        ((signal.SIGINT, signal.SIGINT), "/run/state", 130),  # a double Ctrl-C, in control
        ((signal.SIGTERM,), "/run/state", 143),
    ],
)
def test_a_signal_ends_the_run_in_the_safe_stop(
    tmp_path: Path, signals: tuple[int, ...], after: str, code: int
) -> None:
    proc, rrd = _start(tmp_path)
    _wait_for(proc, rrd, after)
    for s in signals:
        proc.send_signal(s)
        time.sleep(0.2)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == code, err[-2000:]
    result = json.loads(out)
    name = signal.Signals(signals[0]).name
    assert result["interrupted"] == name
    assert result["fault"].startswith(f"aborted: {name} during ")
    stage = result["fault"].removeprefix(f"aborted: {name} during ")
    assert (stage == "control") == (after == "/run/state"), stage  # else a set-up stage
    state = result["safe_state"]
    assert state["spindle_running"] is False and state["problems"] == []
    assert state["tip_r_mm"][2] > 5.0  # parked up and aside, not in the specimen
    assert rrd.exists() and {"/run/end", "/run/fault"} <= _entities(rrd)
