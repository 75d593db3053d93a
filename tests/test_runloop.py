from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np
import pytest

from biomill_core.component import ComponentSpec
from biomill_core.config import apply_overrides, resolve
from biomill_core.context import MillingState
from biomill_core.errors import ConfigError
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Backend, Evaluator, Recorder, Rig
from biomill_core.registry import Registry
from biomill_core.runloop import RunReport, build, run_procedure, run_procedures, with_control_of
from biomill_core.values import CalibrationResult, MillingPlan, RegistrationResult
from biomill_plugins.controllers.state_adaptive import StateAdaptiveConfig, uncertainty

import doubles
from doubles import EVENTS, DoublesPlugin, ListRecorder


@pytest.fixture(autouse=True)
def _clear() -> None:
    EVENTS.clear()
    ListRecorder.log.clear()


def _run(*sets: str):  # type: ignore[no-untyped-def]
    reg = Registry.load([DoublesPlugin()], entry_points=False)
    cfg = resolve(reg, apply_overrides({"task": "square"}, ["recorder.name=list", *sets]))
    return run_procedure(build(reg, cfg), cfg.seed)


def test_stages_run_in_order_and_all_report() -> None:
    report = _run("seed=4")
    assert report.terminated and report.fault is None
    assert report.states == (MillingState.OPEN, MillingState.TERM)
    order = [e.split()[0] for e in EVENTS]
    stages = ["connect", "prior", "reconstruct", "segment", "register", "calibrate", "plan"]
    assert [e for e in order if e in stages] == stages
    # The specimen is imaged with the tool parked out of view, then the tool comes back.
    assert order[order.index("prior") + 1 : order.index("reconstruct")] == ["retract", "follow"]
    assert EVENTS[0] == "connect egg 4"
    assert "register 2" in EVENTS  # both reconstructed points got the segmenter's class
    entities = {e for _, e in ListRecorder.log}
    for want in (
        "r/mi/pri/surface",
        "r/mi/pri/contour",
        "r/mi/pri",  # T_{Pri->Mi}, from the registration
        "r/mi",  # T_{Mi->R}, from the calibration
        "r/mi/left",  # the stereo pair under its cameras
        "r/mi/left/segmentation",
        "r/mi/surface",
        "r/mi/labelled",
        "registration/fitness",
        "calibration/residuals_mm",
        "r/plan/tau_open",
        "run/outcome",
        "controller/u_k",
        "run/end: completed",
    ):
        assert want in entities, want
    assert ListRecorder.log[-1] == ("close", "")


def test_fault_mid_control_ends_safe_and_recorded() -> None:
    report = _run("controller.steps=5", "controller.fault_at=1")
    assert report.fault == "control: F/T stream gap"
    assert report.states[-1] is MillingState.ABORTED
    tail = EVENTS[
        EVENTS.index(
            "spindle on",
        ) :
    ]
    assert tail[-3:] == ["spindle off", "retract", "close"]
    texts = [e for kind, e in ListRecorder.log if kind == "text"]
    assert "run/fault: control: F/T stream gap" in texts
    assert texts[-1] == "run/end: fault: control: F/T stream gap"
    assert ListRecorder.log[-1] == ("close", "")


def test_fault_before_control_still_stops_safely(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(self, image, scheme):  # type: ignore[no-untyped-def]
        raise ValueError("segmenter weights missing")

    monkeypatch.setattr(doubles.FakeSegmenter, "segment", boom)
    report = _run()
    assert report.fault == "segmentation: segmenter weights missing"
    assert EVENTS[-3:] == ["spindle off", "retract", "close"]
    assert report.states == ()


def test_a_fault_does_not_hide_a_damaged_membrane() -> None:
    def report(fault: str | None, damaged: bool) -> RunReport:
        ev = {"outcome": "membrane_damage" if damaged else "incomplete", "membrane_damage": damaged}
        return RunReport(
            states=(MillingState.OPEN, MillingState.ABORTED),
            refinement_iterations=3,
            registration=None,
            calibration=None,
            plan=None,
            fault=fault,
            sim_seconds=1.0,
            wall_seconds=1.0,
            evaluation=ev,
        )

    assert report("control: limit", damaged=True).outcome == "membrane_damage"
    assert report("control: limit", damaged=False).outcome == "aborted"
    assert report(None, damaged=False).outcome == "incomplete"


def test_every_stage_is_timed_and_a_timed_recorder_passes_every_call_on() -> None:
    import dataclasses

    from biomill_plugins.recorders.timed import timed

    reg = Registry.load([DoublesPlugin()], entry_points=False)
    cfg = resolve(reg, apply_overrides({"task": "square"}, ["recorder.name=list"]))
    components = build(reg, cfg)
    recorder, spent = timed(components.recorder)
    report = run_procedure(dataclasses.replace(components, recorder=recorder), cfg.seed)
    names = [t.stage for t in report.stage_times]
    assert names[:8] == [
        "connect",
        "prior",
        "capture",
        "reconstruction",
        "segmentation",
        "registration",
        "calibration",
        "trajectory",
    ]
    assert "control/S_open" in names and names[-1] == "safe_stop"
    assert all(t.wall_s >= 0 and t.cpu_s >= 0 for t in report.stage_times)
    total = sum(t.wall_s for t in report.stage_times)
    assert 0 < total <= report.wall_seconds + 1e-6
    # the wrapped recorder got every call, and its time lies within the run's
    assert ListRecorder.log[-1] == ("close", "")
    assert any(e == "run/end: completed" for _, e in ListRecorder.log)
    assert 0 < spent.wall_s < total


@pytest.mark.parametrize(
    ("frames", "needle"),
    [
        ("black", "the left frame is one value (0) everywhere"),
        ("twice", "the left and right frames are identical"),
    ],
)
def test_a_blank_or_duplicated_camera_frame_is_a_fault_before_anything_is_milled(
    monkeypatch: pytest.MonkeyPatch, frames: str, needle: str
) -> None:
    import numpy as np

    from biomill_core.values import Image, StereoPair

    texture = Image(np.random.default_rng(1).integers(0, 256, (8, 8, 3), dtype=np.uint8))
    black = Image(np.zeros((8, 8, 3), np.uint8))
    pair = (
        StereoPair(black, texture, 0.0) if frames == "black" else StereoPair(texture, texture, 0.0)
    )
    monkeypatch.setattr(doubles.FakeCamera, "capture", lambda self: pair)
    report = _run()
    assert report.fault is not None and report.fault.startswith("capture: camera: ")
    assert needle in report.fault
    assert report.states == () and "reconstruct" not in " ".join(EVENTS)
    assert report.safe_state is not None and not report.safe_state["spindle_running"]


def test_a_failing_retract_still_leaves_the_spindle_off_and_the_recording_whole(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Unit: one run whose controller faults mid-control and whose arm then cannot retract.
    def jammed(self) -> None:  # type: ignore[no-untyped-def]
        if "spindle on" not in EVENTS:  # the capture's park before milling still works
            EVENTS.append("retract")
            return
        EVENTS.append("retract failed")
        raise RuntimeError("arm controller not answering")

    monkeypatch.setattr(doubles.FakeArm, "retract", jammed)
    report = _run("controller.steps=5", "controller.fault_at=1")
    assert report.fault == "control: F/T stream gap"
    assert EVENTS[-3:] == ["spindle off", "retract failed", "close"]
    assert report.safe_state is not None and report.safe_state["spindle_running"] is False
    assert report.safe_state["problems"] == ["retract failed: arm controller not answering"]
    texts = [e for kind, e in ListRecorder.log if kind == "text"]
    assert "run/safe_stop: retract failed: arm controller not answering" in texts
    assert texts[-1] == "run/end: fault: control: F/T stream gap"
    assert ListRecorder.log[-1] == ("close", "")


def test_the_plan_carries_the_registration_and_calibration_error_for_sigma_g(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Unit: one run through the doubles. sigma_g's input is the registration's inlier RMSE
    # and the calibration's RMS residual together: hypot(0.03, 0.04) = 0.05 mm.
    base_reg, base_cal = doubles.FakeRegistrar.register, doubles.FakeCalibrator.calibrate

    def register(self: Any, anatomy: Any, target: Any) -> RegistrationResult:
        return dataclasses.replace(base_reg(self, anatomy, target), inlier_rmse_mm=0.03)

    def calibrate(
        self: Any, rig: Any, detector: Any, stereo: Any, surface: Any
    ) -> CalibrationResult:
        res = base_cal(self, rig, detector, stereo, surface)
        return dataclasses.replace(res, residuals_mm=np.array([0.04, -0.04, 0.04]))

    monkeypatch.setattr(doubles.FakeRegistrar, "register", register)
    monkeypatch.setattr(doubles.FakeCalibrator, "calibrate", calibrate)
    report = _run()
    assert report.plan is not None
    assert report.plan.geometric_error_mm == pytest.approx(0.05)
    assert ("scalar", "plan/geometric_error_mm") in ListRecorder.log
    sigma_g = uncertainty(StateAdaptiveConfig(), report.plan, np.zeros(1), None).sigma_g
    assert sigma_g == pytest.approx(0.05 / StateAdaptiveConfig().e_g_ref_mm)


class _JudgedBackend(doubles.FakeBackend, Evaluator):
    """The scripted rig, judged by the moves this process has seen since it connected: a
    stand-in for a simulation's truth, which a forked variant carries with it."""

    def evaluate(self, rig: Rig, plan: MillingPlan | None) -> dict[str, Any]:
        start = max(i for i, e in enumerate(EVENTS) if e.startswith("connect"))
        moves = [e for e in EVENTS[start:] if e.startswith("follow")]
        return {"outcome": "success", "moves": len(moves), "pid": os.getpid()}

    def record_truth(self, rig: Rig, recorder: Recorder) -> None:
        pass


class _Judged:
    @hookimpl
    def biomill_components(self) -> list[ComponentSpec[Any, Any]]:
        return [ComponentSpec(Backend, "judged", _JudgedBackend, doubles.NoConfig, "Judged.")]


@pytest.mark.skipif(not hasattr(os, "fork"), reason="shared stages need os.fork")
def test_variants_sharing_their_stages_match_their_runs_alone() -> None:
    # Unit: the run. Two controllers on one specimen: the stages before control once, then
    # each control from the same state; each report as its run alone, but for the times.
    reg = Registry.load([DoublesPlugin(), _Judged()], entry_points=False)
    sets = [["backend.name=judged", "recorder.name=list", f"controller.steps={n}"] for n in (2, 5)]
    cfgs = [resolve(reg, apply_overrides({"task": "square"}, s)) for s in sets]
    alone = []
    for cfg in cfgs:
        EVENTS.clear()
        alone.append(run_procedure(build(reg, cfg), cfg.seed))
    EVENTS.clear()
    first = build(reg, cfgs[0])
    shared = run_procedures([first, with_control_of(reg, first, cfgs[1])], cfgs[0].seed)
    assert [e for e in EVENTS if e.startswith("connect")] == ["connect egg 0"]
    assert EVENTS.count("close") == 1  # the rig closes here, not in the forked variant
    assert shared[0].evaluation is not None and shared[1].evaluation is not None
    assert shared[1].evaluation["pid"] != os.getpid() == shared[0].evaluation["pid"]
    for a, b in zip(alone, shared, strict=True):
        assert a.evaluation is not None and b.evaluation is not None
        assert b.evaluation["moves"] == a.evaluation["moves"]
        assert (b.states, b.fault, b.sim_seconds) == (a.states, a.fault, a.sim_seconds)
        assert b.refinement_iterations == a.refinement_iterations
        assert [t.stage for t in b.stage_times] == [t.stage for t in a.stage_times]
    assert shared[0].evaluation["moves"] < shared[1].evaluation["moves"]


def test_a_rig_without_an_evaluator_is_never_forked() -> None:
    reg = Registry.load([DoublesPlugin(), _Judged()], entry_points=False)
    real = resolve(reg, apply_overrides({"task": "square"}, ["recorder.name=list"]))
    with pytest.raises(ConfigError, match="simulated backend"):
        run_procedures([build(reg, real), build(reg, real)], real.seed)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="shared stages need os.fork")
def test_a_fault_before_control_ends_every_variant(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(self, image, scheme):  # type: ignore[no-untyped-def]
        raise ValueError("segmenter weights missing")

    monkeypatch.setattr(doubles.FakeSegmenter, "segment", boom)
    reg = Registry.load([DoublesPlugin(), _Judged()], entry_points=False)
    cfg = resolve(
        reg, apply_overrides({"task": "square"}, ["backend.name=judged", "recorder.name=list"])
    )
    first = build(reg, cfg)
    reports = run_procedures([first, with_control_of(reg, first, cfg)], cfg.seed)
    assert [r.fault for r in reports] == ["segmentation: segmenter weights missing"] * 2
    assert EVENTS.count("close") == 1
