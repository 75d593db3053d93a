"""A recorded run read back as a person would look at it: entities, transform tree,
blueprint, properties, and what is left of a run that was cut short."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader
from scipy.spatial.transform import Rotation

import biomill_plugins.recorders as recorders
from biomill_core.cli import main
from biomill_core.component import ComponentSpec, NoConfig
from biomill_core.config import apply_overrides, resolve
from biomill_core.frames import Mi, Pri, R
from biomill_core.geometry import Transform
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Calibrator, Registrar, Rig, ToolTipDetector
from biomill_core.registry import Registry
from biomill_core.runloop import RunReport, build, run_procedure
from biomill_core.values import (
    Anatomy,
    CalibrationResult,
    LabelledPointCloud,
    RegistrationResult,
    StereoCalibration,
    SurfaceMap,
)

from doubles import EVENTS, DoublesPlugin

# Non-trivial estimates, so that a tree that dropped or swapped a transform shows.
T_PRI_MI = Transform.from_rt(Pri, Mi, Rotation.from_euler("xyz", [10, -20, 35], True), [3, -1, 40])
T_MI_R = Transform.from_rt(Mi, R, Rotation.from_euler("xyz", [180, 5, -60], True), [450, 2, 160])


class TiltedRegistrar(Registrar):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def register(self, anatomy: Anatomy, target: LabelledPointCloud[Mi]) -> RegistrationResult:
        return RegistrationResult(T_PRI_MI, 0.9, 0.02, np.zeros((0, 2), np.int64), 0.0)


class TiltedCalibrator(Calibrator):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def calibrate(
        self,
        rig: Rig,
        detector: ToolTipDetector,
        stereo: StereoCalibration,
        surface: SurfaceMap[Mi],
    ) -> CalibrationResult:
        return CalibrationResult(T_MI_R, np.array([0.01, 0.02]), 0.0)


@dataclass
class _Tilted:
    __name__ = "tilted"

    @hookimpl
    def biomill_components(self) -> list[ComponentSpec[Any, Any]]:
        return [
            ComponentSpec(Registrar, "tilted", TiltedRegistrar, NoConfig, "A fixed estimate."),
            ComponentSpec(Calibrator, "tilted", TiltedCalibrator, NoConfig, "A fixed estimate."),
        ]


def _record(path: Path, *sets: str) -> RunReport:
    EVENTS.clear()
    reg = Registry.load([DoublesPlugin(), recorders, _Tilted()], entry_points=False)
    overrides = [
        "recorder.name=rerun",
        f"recorder.path={json.dumps(str(path))}",
        "registrar.name=tilted",
        "calibrator.name=tilted",
        *sets,
    ]
    cfg = resolve(reg, apply_overrides({"task": "square"}, overrides))
    components = build(reg, cfg)
    components.recorder.properties({"task": "square", "components": json.dumps({"x": "fake"})})
    return run_procedure(components, cfg.seed)


def _record_plain(path: Path) -> RunReport:
    """The doubles' run as it is: every frame near the origin, so a viewer frames it all."""
    EVENTS.clear()
    reg = Registry.load([DoublesPlugin(), recorders], entry_points=False)
    overrides = ["recorder.name=rerun", f"recorder.path={json.dumps(str(path))}"]
    cfg = resolve(reg, apply_overrides({"task": "square"}, overrides))
    return run_procedure(build(reg, cfg), cfg.seed)


def _columns(path: Path) -> dict[str, dict[str, list[Any]]]:
    """Entity -> column -> every row's value, in file order (static and temporal)."""
    out: dict[str, dict[str, list[Any]]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if not name.startswith("rerun.") and name not in ("log_time", "sim", "step"):
                out[chunk.entity_path][name] += batch.column(name).to_pylist()
    return out


def _columns_so_far(path: Path) -> dict[str, dict[str, list[Any]]]:
    """What a file being written holds so far (nothing while its last message is partial)."""
    try:
        return _columns(path) if path.exists() else {}
    except (RuntimeError, ValueError):  # a partial message; no recording store yet
        return {}


def _matrix(cols: dict[str, list[Any]], row: int = -1) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(cols["Transform3D:quaternion"][row][0]).as_matrix()
    m[:3, 3] = cols["Transform3D:translation"][row][0]
    return m


def test_a_recorded_run_holds_the_scene_the_signals_and_its_description(tmp_path: Path) -> None:
    path = tmp_path / "run.rrd"
    report = _record(path, "seed=7")
    assert report.outcome == "terminated"
    cols = _columns(path)
    for entity, column in {
        "/r/mi/pri/surface": "Mesh3D:class_ids",  # the prior, labelled
        "/r/mi/pri/contour": "LineStrips3D:strips",
        "/r/mi/surface": "Points3D:positions",  # the reconstruction
        "/r/mi/labelled": "Points3D:class_ids",
        "/r/mi/left": "EncodedImage:blob",  # compressed, drawn in 3D by its camera
        "/r/mi/right": "EncodedImage:blob",
        "/r/mi/left/segmentation": "SegmentationImage:buffer",
        "/": "AnnotationContext:context",
        "/r/plan/tau_open": "LineStrips3D:strips",
        "/r/executed/0000": "LineStrips3D:strips",
        "/r/tool": "Transform3D:translation",
        "/r/rig/link": "Mesh3D:triangle_indices",
        "/rig/force_n": "Scalars:scalars",
        "/rig/spindle": "Scalars:scalars",
        "/controller/u_k": "Scalars:scalars",
        "/run/state": "TextLog:text",
        "/run/outcome": "TextDocument:text",
    }.items():
        assert column in cols[entity], (entity, sorted(cols[entity]))

    # The class names travel with the file.
    context = cols["/"]["AnnotationContext:context"][-1]
    assert "shell" in json.dumps(context)

    # {Pri} -> {Mi} -> {R}: the prior's contour, carried through the file's own transforms,
    # lands on the plan (the double's plan is the contour in {R}).
    t_mi_r = _matrix(cols["/r/mi"])
    t_pri_mi = _matrix(cols["/r/mi/pri"])
    np.testing.assert_allclose(t_mi_r, T_MI_R.matrix, atol=1e-5)
    np.testing.assert_allclose(t_pri_mi, T_PRI_MI.matrix, atol=1e-5)
    contour = np.array(cols["/r/mi/pri/contour"]["LineStrips3D:strips"][-1][0])
    plan = np.array(cols["/r/plan/tau_open"]["LineStrips3D:strips"][-1][0])
    in_r = contour @ (t_mi_r @ t_pri_mi)[:3, :3].T + (t_mi_r @ t_pri_mi)[:3, 3]
    np.testing.assert_allclose(in_r, plan, atol=1e-3)

    # The tool's poses over sim time end where the scripted arm went: the plan's last point.
    tool = cols["/r/tool"]["Transform3D:translation"]
    assert len(tool) >= 20  # two moves of ten buffered samples
    np.testing.assert_allclose(tool[-1][0], plan[-1], atol=1e-3)
    spin = [v[0] for v in cols["/rig/spindle"]["Scalars:scalars"]]
    assert spin[0] == 0.0 and 1.0 in spin  # parked still, then milling
    force = np.array(cols["/rig/force_n"]["Scalars:scalars"])
    assert force.shape[1] == 3 and force[:, 2].min() == -1.0  # the double's thrust
    assert cols["/rig/force_n"]["SeriesLines:names"] == [["x", "y", "z"]]

    outcome = json.loads(cols["/run/outcome"]["TextDocument:text"][-1][0])
    assert outcome["outcome"] == "terminated" and outcome["fault"] is None
    assert [v[0] for v in cols["/run/state"]["TextLog:text"]] == ["S_open", "S_term"]

    # The blueprint store: a 3D view of {R}, the stereo pair, time series, the state log.
    reader = RrdReader(str(path))
    (bp,) = reader.blueprints()
    views: list[tuple[str, str]] = []
    for chunk in reader.stream(store=bp):
        batch = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in batch.schema.names:
            kind = batch.column("ViewBlueprint:class_identifier").to_pylist()[-1][0]
            origin = batch.column("ViewBlueprint:space_origin").to_pylist()[-1][0]
            views.append((kind, origin))
    assert ("3D", "/r") in views, views
    assert ("2D", "/r/mi/left") in views and ("2D", "/r/mi/right") in views
    assert "Pinhole:image_from_camera" in cols["/r/mi/left"]  # the lab's intrinsics
    assert "Transform3D:translation" in cols["/r/mi/right"]  # the lab's T_{CamR->Mi}
    assert ("TimeSeries", "/rig/force_n") in views
    assert ("TextLog", "/") in views

    # The recording describes itself: what a catalogue lists.
    props = _columns(path)["/__properties/biomill"]
    flat = {k: v[-1][0] for k, v in props.items()}
    assert flat["task"] == "square" and flat["seed"] == 7 and flat["outcome"] == "terminated"
    assert flat["finished"] is True and flat["version"]


def test_a_fault_still_leaves_a_readable_recording_up_to_it(tmp_path: Path) -> None:
    path = tmp_path / "fault.rrd"
    report = _record(path, "controller.steps=5", "controller.fault_at=1")
    assert report.fault == "control: F/T stream gap"
    cols = _columns(path)
    assert cols["/run/fault"]["TextLog:text"][-1][0] == "control: F/T stream gap"
    outcome = json.loads(cols["/run/outcome"]["TextDocument:text"][-1][0])
    assert outcome["outcome"] == "aborted"
    assert len(cols["/r/tool"]["Transform3D:translation"]) >= 10  # the moves before the fault


KILLED_WRITER = """
import os, signal, sys
from biomill_core.frames import R
from biomill_core.geometry import Points
from biomill_plugins.recorders import RerunConfig, RerunRecorder
rec = RerunRecorder(RerunConfig(path=sys.argv[1]))
rec.properties({"task": "square", "seed": 1})
rec.set_time(0, 0.0)
rec.text("run/state", "S_open")
rec.path("r/plan/tau_open", Points(R, [[0, 0, 0], [1, 0, 0]]))
rec._stream.flush()
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_killed_writer_leaves_a_partial_recording_readable_to_its_last_flush(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "killed.rrd"
    done = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(path)], check=False)
    assert done.returncode == -9
    partial = tmp_path / ".killed.rrd.partial"
    assert partial.exists() and not path.exists()
    cols = _columns(partial)
    assert cols["/run/state"]["TextLog:text"] == [["S_open"]]
    assert "LineStrips3D:strips" in cols["/r/plan/tau_open"]
    # the catalogue lists it, unfinished
    with pytest.raises(SystemExit) as exit_:
        main(["runs", "list", "--dir", str(tmp_path), "--json"])
    assert exit_.value.code == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(r["task"], r["seed"], r["finished"]) for r in rows] == [("square", 1, False)]


def test_runs_list_reads_the_catalogue_from_the_recordings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("BIOMILL_RUNS", str(tmp_path))
    _record(tmp_path / "a.rrd", "seed=3")
    _record(tmp_path / "b.rrd", "seed=4", "controller.steps=5", "controller.fault_at=1")
    (tmp_path / "junk.rrd").write_bytes(b"not a recording")
    with pytest.raises(SystemExit) as exit_:
        main(["runs", "list", "--json"])  # the default directory: $BIOMILL_RUNS
    assert exit_.value.code == 0
    rows = {Path(r["path"]).name: r for r in json.loads(capsys.readouterr().out)}
    assert rows["a.rrd"]["seed"] == 3 and rows["a.rrd"]["outcome"] == "terminated"
    assert rows["b.rrd"]["outcome"] == "aborted" and rows["b.rrd"]["finished"]
    assert rows["a.rrd"]["components"] == {"x": "fake"} and rows["a.rrd"]["task"] == "square"
    assert rows["a.rrd"]["started"] and rows["a.rrd"]["sim_seconds"] is not None
    assert "not a Rerun recording" in rows["junk.rrd"]["error"]


def _cut_inside_a_message(data: bytes, scratch: Path) -> bytes:
    """The recording cut at the first byte from its middle that leaves a message part
    written. A cut within the 16-byte header that follows a whole message reads as the end
    of the file (what a writer killed between two messages leaves); the recording's size
    varies from run to run, so a fixed offset sometimes fell there."""
    for cut in range(len(data) // 2, len(data)):
        path = scratch / "cut.rrd"
        path.write_bytes(data[:cut])
        try:
            with warnings.catch_warnings():  # a cut file has no footer
                warnings.simplefilter("ignore")
                for _ in RrdReader(str(path)).stream():
                    pass
        except (RuntimeError, ValueError, OSError):
            return data[:cut]
        finally:
            path.unlink()
    raise AssertionError("no cut of the recording leaves a message part written")


@pytest.mark.parametrize("kind", ["missing", "junk", "truncated", "directory"])
def test_view_and_runs_list_refuse_bad_input_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str
) -> None:
    good = tmp_path / "good.rrd"
    _record(good)
    bad = tmp_path / "bad.rrd"
    if kind == "junk":
        bad.write_bytes(b"hello, not rerun")
    elif kind == "truncated":
        bad.write_bytes(_cut_inside_a_message(good.read_bytes(), tmp_path))
    elif kind == "directory":
        bad.mkdir()
    for argv in (["view", str(bad)], ["runs", "list", str(bad)]):
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        assert exit_.value.code == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("biomill: error: "), err
        assert {
            "missing": "does not exist",
            "junk": "not a Rerun recording",
            "truncated": "truncated or damaged",
            "directory": "is a directory",
        }[kind] in err


def test_the_web_viewer_command_listens_on_localhost_only(tmp_path: Path) -> None:
    from biomill_core import runs

    cmd = runs.web_command(tmp_path / "x.rrd", 9001, 9002)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    assert runs.web_url(9001, 9002).startswith("http://127.0.0.1:9001/?url=rerun%2Bhttp")
    assert os.path.basename(cmd[0]) == "rerun"


def test_a_campaign_keeps_one_recording_per_trial_named_by_it(tmp_path: Path) -> None:
    from biomill_plugins.experiments.campaign import CampaignOptions, Job, run_campaign

    reg = Registry.load([DoublesPlugin(), recorders], entry_points=False)
    jobs = [Job(f"square/{s}", ("task.name=square",), s) for s in (3, 4)]
    options = CampaignOptions(
        workers=1, out=str(tmp_path / "out"), record_dir=str(tmp_path / "rec")
    )
    done = run_campaign(reg, "fake", options, jobs)
    assert [t.outcome for t in done.values()] == ["terminated", "terminated"]
    for seed in (3, 4):
        props = {
            k: v[-1][0]
            for k, v in _columns(tmp_path / "rec" / f"square-{seed}.rrd")[
                "/__properties/biomill"
            ].items()
        }
        assert props["seed"] == seed and props["task"] == "square" and props["finished"]
        assert json.loads(props["config"])["seed"] == seed  # the resolved config, read back
    # the results file keeps the trial as configured, not where it was recorded
    rows = (tmp_path / "out" / "trials.jsonl").read_text()
    assert "recorder.path" not in rows


def test_a_live_run_streams_to_the_viewer_listening_and_still_writes_its_file(
    tmp_path: Path,
) -> None:
    import socket
    import time

    from biomill_core.frames import R
    from biomill_core.geometry import Points
    from biomill_core.runs import free_port, rerun_executable
    from biomill_plugins.recorders import RerunConfig, RerunRecorder

    port = free_port()
    received = tmp_path / "received.rrd"
    # a viewer-side gRPC server that saves what it receives (a native viewer needs a display)
    server = subprocess.Popen(
        [rerun_executable(), "--port", str(port), "--bind", "127.0.0.1", "--save", str(received)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the rerun script starts the viewer binary as its child
    )
    try:
        end = time.monotonic() + 60  # generous: the suite shares two cores
        while socket.socket().connect_ex(("127.0.0.1", port)) != 0:
            assert time.monotonic() < end and server.poll() is None, "no gRPC server"
            time.sleep(0.2)
        path = tmp_path / "live.rrd"
        rec = RerunRecorder(RerunConfig(path=str(path), live=True, live_port=port))
        rec.set_time(0, 0.0)
        rec.text("run/state", "S_open")
        rec.path("r/plan/tau_open", Points(R, [[0, 0, 0], [1, 0, 0]]))
        rec.close()
        assert "/run/state" in _columns(path)  # the file, as without --live
        end = time.monotonic() + 60
        while "/r/plan/tau_open" not in _columns_so_far(received):
            assert time.monotonic() < end, "the live stream did not arrive"
            time.sleep(0.5)
        assert _columns(received)["/run/state"]["TextLog:text"] == [["S_open"]]
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)


def test_a_live_run_whose_viewer_never_answers_still_writes_its_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from biomill_core.runs import free_port
    from biomill_plugins.recorders import RerunConfig, RerunRecorder

    monkeypatch.setattr(recorders, "_spawn_viewer", lambda port: None)  # no display here
    path = tmp_path / "live.rrd"
    rec = RerunRecorder(RerunConfig(path=str(path), live=True, live_port=free_port()))
    rec.set_time(0, 0.0)
    rec.text("run/state", "S_open")
    rec.close()
    assert _columns(path)["/run/state"]["TextLog:text"] == [["S_open"]]
    assert not (tmp_path / "live.rrd.lock").exists()


def test_the_mujoco_rig_reports_its_arm_and_buffers_without_changing_the_run() -> None:
    from biomill_core.geometry import Points
    from biomill_hardware.mujoco.backend import MujocoBackend, MujocoConfig

    backend = MujocoBackend(MujocoConfig())
    rigs = [backend.connect("egg", 5), backend.connect("egg", 5)]
    try:
        bodies = {b.name: b for b in rigs[0].geometry()}  # type: ignore[attr-defined]
        assert {f"link{i}" for i in range(1, 8)} | {"drill"} <= set(bodies)
        assert bodies["link3"].moving and not bodies["link0"].moving
        assert not bodies["stand"].moving and len(bodies["drill"].mesh) > 100
        for i, rig in enumerate(rigs):
            tip = rig.arm.tip().xyz[0]
            rig.spindle.set_running(True)
            rig.arm.follow(Points(R, (tip + np.array([0.0, 3.0, 0.0]))[None]), 5.0)
            if i == 0:  # only the first is traced, as a recorder does between steps
                trace = rig.trace(-1.0, 0.02)  # type: ignore[attr-defined]
                start = tip
            rig.arm.follow(Points(R, tip[None]), 5.0)
        # 50 Hz on the rig's clock; the tool where the encoders say; the links along with it
        assert np.allclose(np.diff(trace.time_s), 0.02)
        moved = trace.tool.matrices[:, :3, 3]
        assert abs(moved[-1, 1] - start[1] - 3.0) < 0.02  # the servo's settle, a few um
        assert trace.spindle.all() and set(trace.bodies) >= {"link7", "drill"}
        drill = trace.bodies["drill"].matrices[:, :3, 3]
        assert np.allclose(np.linalg.norm(drill - moved, axis=1), 130.0, atol=0.5)  # burr site
        # reading the buffers drew nothing from the run's generator: the same run goes on
        a, b = (rig.force_torque.read() for rig in rigs)
        np.testing.assert_array_equal(a.force_n, b.force_n)
        np.testing.assert_array_equal(rigs[0].arm.tip().xyz, rigs[1].arm.tip().xyz)
    finally:
        for rig in rigs:
            rig.close()
