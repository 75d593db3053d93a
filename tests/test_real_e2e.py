"""``biomill run eggshell --backend real --rig loopback.toml`` through the loopback peers,
the MuJoCo world behind the wire (in a process of its own) and the real drivers in front.

The camera is an image sequence the world's microscope rendered with the tool parked, so the
run gets through connect, the self-checks, the retract and capture, reconstruction,
segmentation and registration, and the calibration's moves; there the tip is in no frame
and the run ends in the safe stop, through the wire: spindle off, tool parked, recorded. A
live camera (frames rendered as the arm moves) is what a full procedure needs."""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path

import numpy as np
import pytest
from loopback.world_process import world_peers

from biomill_core.cli import main

pytestmark = pytest.mark.slow
TEMPLATE = Path(__file__).parent / "loopback" / "loopback.toml"


def test_eggshell_run_through_the_wire(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with world_peers(tmp_path) as (peers, conn):
        rig = tmp_path / "loopback.toml"
        rig.write_text(TEMPLATE.read_text().format(**peers))
        timer = threading.Timer(60.0, signal.raise_signal, (signal.SIGTERM,))
        timer.start()
        try:
            with pytest.raises(SystemExit) as ended:
                main(
                    [
                        "run", "eggshell", "--rig", str(rig), "--json",
                        "--record", str(tmp_path / "run.rrd"),
                        "--set", "calibrator.name=vision_only",
                        "--set", "calibrator.samples=12",
                        "--set", "calibrator.pattern_mm=2.0",
                    ]
                )  # fmt: skip
        finally:
            timer.cancel()
        conn.send("stop")
        spindle = conn.recv()
    out = capsys.readouterr().out
    print(out)
    result = json.loads(out)
    assert ended.value.code in (1, 128 + signal.SIGTERM)
    assert result["fault"].startswith(("calibration:", "aborted: SIGTERM")), result["fault"]
    assert result["safe_state"]["spindle_running"] is False
    assert not spindle["spindle_running"]
    np.testing.assert_allclose(result["safe_state"]["tip_r_mm"], peers["park"], atol=0.1)
    assert (tmp_path / "run.rrd").stat().st_size > 0
    log = [json.loads(x) for x in (tmp_path / "supervisor.jsonl").read_text().splitlines()]
    assert log[0]["kind"] == "start"
