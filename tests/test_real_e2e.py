"""``biomill run eggshell --backend real --rig loopback.toml`` through the loopback peers,
the MuJoCo world behind the wire (in a process of its own) and the real drivers in front.

The world serves the arm (rosbridge), the wrench (RDT), the spindle (pty) and the camera: an
image sequence whose every pair the microscope renders as the driver asks for it, so the
calibration sees the tool where the arm took it. A render costs about a second on this
machine, so the run is stopped by SIGTERM 45 s after it starts, in its calibration (a
procedure through the wire takes the real time it takes), and must end in the safe stop
through the wire: the spindle off at the controller, the tool parked by the arm, the
recording kept."""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from loopback.world_process import world_peers

from biomill_core.cli import main
from biomill_core.interfaces import ToolTipDetector
from biomill_core.registry import Registry
from biomill_core.values import Image

pytestmark = pytest.mark.slow
TEMPLATE = Path(__file__).parent / "loopback" / "loopback.toml"
RUN_S = 45.0


def _harmless(signum: int, frame: object) -> None:
    """Stands in for SIGTERM's default (ending pytest) around the run."""


def _stop_the_run(done: threading.Event, harmless: object) -> None:
    """SIGTERM to the run RUN_S after it started (its own handler in place), and never
    outside it (the harmless handler back in place)."""
    while signal.getsignal(signal.SIGTERM) is harmless:
        if done.wait(0.05):
            return
    if done.wait(RUN_S):
        return
    if signal.getsignal(signal.SIGTERM) is not harmless:
        signal.raise_signal(signal.SIGTERM)


def test_eggshell_run_through_the_wire(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with world_peers(tmp_path) as (peers, conn):
        rig = tmp_path / "loopback.toml"
        rig.write_text(TEMPLATE.read_text().format(**peers))
        harmless = _harmless  # a signal after the run's own handler is gone harms nothing
        previous = signal.signal(signal.SIGTERM, harmless)
        done = threading.Event()
        stopper = threading.Thread(target=_stop_the_run, args=(done, harmless), daemon=True)
        stopper.start()
        try:
            with pytest.raises(SystemExit) as ended:
                args = ["run", "eggshell", "--rig", str(rig), "--record", str(tmp_path / "run.rrd")]
                main([*args, "--json"])
        finally:
            done.set()
            stopper.join()
            signal.signal(signal.SIGTERM, previous)
        conn.send("stop")
        spindle = conn.recv()
    out = capsys.readouterr().out
    result = json.loads(out)
    print(json.dumps({k: result[k] for k in ("fault", "safe_state", "wall_seconds")}))
    assert ended.value.code in (1, 128 + signal.SIGTERM), result["fault"]
    fault = result["fault"]
    # a loaded machine's late peers, or the supervisor's trip on them (its safe state is
    # checked below; CI beside a 2-worker campaign, 2026-12-25)
    late_words = ("within", "stale", "no tool pose", "did not answer", "halted by the supervisor")
    late = any(w in fault for w in late_words)
    assert fault.startswith("aborted: SIGTERM during") or late, fault
    reached_calibration = fault.endswith(("calibration", "trajectory", "control"))
    assert not spindle["spindle_running"]  # at the controller
    sent = [c for c in spindle["commands"] if c != "?"]
    assert "M3" not in sent or sent[-1] == "M5"
    assert (tmp_path / "run.rrd").stat().st_size > 0
    if result["safe_state"] is None:  # refused at connect: nothing moved, nothing to stop
        pytest.skip(f"a machine too loaded for the world to keep up: {fault}")
    log = [json.loads(x) for x in (tmp_path / "supervisor.jsonl").read_text().splitlines()]
    assert log[0]["kind"] == "start"
    breaches = [e for e in log if e["kind"] not in ("start", "stall", "spindle")]
    if not breaches:  # the run's own safe stop: the spindle confirmed off, the tool parked
        assert result["safe_state"]["spindle_running"] is False
        np.testing.assert_allclose(result["safe_state"]["tip_r_mm"], peers["park"], atol=0.1)
    else:  # a loaded machine held the peers past a limit: the supervisor's safe state
        assert "stop" in [e["kind"] for e in breaches], breaches
    if not reached_calibration:  # a machine too loaded to get there in RUN_S
        pytest.skip(f"a machine too loaded to reach the calibration: {fault}")
    # the camera was live: the rendered frames show the tip where the calibration took it.
    # Which frame holds which pose depends on how the world kept up (a loaded machine shifts
    # them, and once rendered the parked pose late: CI, 2026-12-18), so they are judged as
    # a set: the tip seen, and seen to move.
    detector = Registry.load().get(ToolTipDetector, "classical_tip")
    tips = []
    for path in sorted((tmp_path / "frames").glob("left_*.png"))[:12]:
        bgr = cv2.imread(str(path))
        tips.append(detector.detect(Image(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))))
    seen = [t.pixel for t in tips if t is not None]
    assert len(seen) >= 2, "the calibration's moves were not seen by the camera"
    spread = max(np.linalg.norm(np.subtract(a, b)) for a in seen for b in seen)
    assert spread > 20.0, f"the tip did not move between frames ({spread:.1f} px)"
