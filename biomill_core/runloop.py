"""The orchestration of one procedure, and the safe stop that ends every run.

prior -> reconstruction -> segmentation -> registration -> calibration -> trajectory ->
controller loop <-> rig, every stage reporting to the recorder.
"""

from __future__ import annotations

import os
import pickle
import signal
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from types import FrameType
from typing import Any, NoReturn

from tqdm import tqdm

from biomill_core import __version__, recording
from biomill_core.config import ROLES, RunConfig
from biomill_core.context import ControlContext, MillingState
from biomill_core.errors import BiomillError, ConfigError, HardwareFault
from biomill_core.interfaces import (
    Backend,
    BoundaryPerceiver,
    Calibrator,
    Evaluator,
    MillingController,
    PriorSource,
    Recorder,
    Registrar,
    Rig,
    Segmenter,
    SurfaceReconstructor,
    Task,
    ToolTipDetector,
    TrajectoryOptimiser,
)
from biomill_core.labelling import label_surface
from biomill_core.registry import Registry
from biomill_core.sensing import frame_fault
from biomill_core.values import (
    CalibrationResult,
    MillingPlan,
    RegistrationResult,
    StereoPair,
    geometric_error_mm,
)

RETURN_SPEED_MM_S = 5.0  # back from the park position to the start pose, clear of everything
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@dataclass(frozen=True)
class StageTime:
    """Wall and process CPU time (every thread) a run spent in one stage; the control
    stage is split by the controller's state (``control/S_open``, ...)."""

    stage: str
    wall_s: float
    cpu_s: float


class _Clock:
    """Charges the time since the last mark to the stage (and sub-stage) being run, and
    shows it on a progress bar when asked (stderr, a terminal only)."""

    def __init__(self, progress: bool) -> None:
        self.stage, self._sub = "connect", ""
        self._mark = (time.perf_counter(), time.process_time())
        self._spent: dict[str, tuple[float, float]] = {}
        # disable=None: shown only where stderr is a terminal
        self._bar = tqdm(
            desc="connect",
            bar_format="{desc} {elapsed}{postfix}",
            disable=None if progress else True,
        )

    def enter(self, stage: str, sub: str = "", status: str = "") -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        key = f"{self.stage}/{self._sub}" if self._sub else self.stage
        w0, c0 = self._spent.get(key, (0.0, 0.0))
        self._spent[key] = (w0 + wall - self._mark[0], c0 + cpu - self._mark[1])
        self.stage, self._sub, self._mark = stage, sub, (wall, cpu)
        self._bar.set_description_str(f"{stage} {sub}".strip(), refresh=False)
        self._bar.set_postfix_str(status)

    def skip(self, wall_s: float) -> None:
        """Charge ``wall_s`` of the time since the last mark to no stage."""
        self._mark = (self._mark[0] + wall_s, self._mark[1])

    def close(self) -> None:
        self._bar.close()

    def times(self) -> tuple[StageTime, ...]:
        return tuple(StageTime(k, w, c) for k, (w, c) in self._spent.items())


class Interrupted(BaseException):
    """SIGINT or SIGTERM during a run. A BaseException, so that no plugin's ``except
    Exception`` swallows it; the run loop turns it into the safe stop."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


class _Signals:
    """While a run is live the first stop signal raises ``Interrupted``; while the safe stop
    runs, signals are only noted, so that a second Ctrl-C cannot cut the retract short."""

    def __init__(self) -> None:
        self.deferring = False
        self.first: int | None = None

    def handle(self, signum: int, frame: FrameType | None) -> None:
        if self.first is None:
            self.first = signum
        if not self.deferring:
            raise Interrupted(signum)


@contextmanager
def _stop_signals() -> Iterator[_Signals]:
    state = _Signals()
    if threading.current_thread() is not threading.main_thread():
        yield state  # signals reach the main thread only; nothing to install
        return
    old = {s: signal.signal(s, state.handle) for s in STOP_SIGNALS}
    try:
        yield state
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@dataclass(frozen=True)
class Components:
    """Every configured component of one run, wired and sealed."""

    task: Task
    backend: Backend
    prior: PriorSource
    reconstructor: SurfaceReconstructor
    segmenter: Segmenter
    registrar: Registrar
    detector: ToolTipDetector
    calibrator: Calibrator
    trajectory: TrajectoryOptimiser
    perceiver: BoundaryPerceiver
    controller: MillingController
    recorder: Recorder


def build(registry: Registry, config: RunConfig) -> Components:
    """Build every component of ``config``; a role left unfilled is a ``ConfigError``."""
    built: dict[str, object] = {}
    for role, kind in ROLES.items():
        choice = config.components.get(role)
        if choice is None:
            valid = ", ".join(registry.names(kind)) or "(none installed)"
            raise ConfigError(
                f"no {role} chosen and task {config.task.name!r} has no default; valid: {valid}"
            )
        built[role] = registry.get(kind, choice.name, choice.config)
    task = registry.get(Task, config.task.name, config.task.config)
    return Components(task=task, **built)  # type: ignore[arg-type]


def with_control_of(registry: Registry, c: Components, config: RunConfig) -> Components:
    """``c`` with ``config``'s own perceiver, controller and recorder (``CONTROL_ROLES``)."""
    chosen = config.components
    return replace(
        c,
        perceiver=registry.get(
            BoundaryPerceiver, chosen["perceiver"].name, chosen["perceiver"].config
        ),
        controller=registry.get(
            MillingController, chosen["controller"].name, chosen["controller"].config
        ),
        recorder=registry.get(Recorder, chosen["recorder"].name, chosen["recorder"].config),
    )


@dataclass(frozen=True)
class RunReport:
    """What a run did. ``fault`` is set when it ended in the safe stop instead of S_term."""

    states: tuple[MillingState, ...]
    refinement_iterations: int
    registration: RegistrationResult | None
    calibration: CalibrationResult | None
    plan: MillingPlan | None
    fault: str | None
    sim_seconds: float
    wall_seconds: float
    evaluation: dict[str, Any] | None = None
    interrupted: int | None = None
    """The signal (SIGINT, SIGTERM) that ended the run, if one did."""
    safe_state: dict[str, Any] | None = None
    """How the safe stop left the rig: spindle running, tool tip ({R}, mm), problems."""
    stage_times: tuple[StageTime, ...] = ()

    @property
    def terminated(self) -> bool:
        return self.fault is None and bool(self.states) and self.states[-1] is MillingState.TERM

    @property
    def outcome(self) -> str:
        """membrane_damage whenever the evaluator found it (a fault stops a run, it does not
        undo a damage); else aborted on a fault; else the evaluator's outcome, or
        ``terminated`` without one."""
        return outcome_of(self.evaluation, self.fault, self.terminated)


def outcome_of(evaluation: dict[str, Any] | None, fault: str | None, terminated: bool) -> str:
    """``RunReport.outcome`` from its parts (the recording's properties need it first)."""
    if evaluation is not None and evaluation.get("membrane_damage"):
        return "membrane_damage"
    if fault is not None:
        return "aborted"
    if evaluation is not None:
        return str(evaluation["outcome"])
    return "terminated" if terminated else "aborted"


def run_procedure(
    c: Components, seed: int, max_steps: int = 100_000, progress: bool = False
) -> RunReport:
    """Run one procedure; on any fault, Ctrl-C or SIGTERM stop the spindle, retract, and
    record why (signals are deferred while the safe stop runs). ``progress``: the stage,
    the controller's state and the simulated time on stderr, where that is a terminal."""
    with _stop_signals() as signals:
        return _run(c, seed, max_steps, signals, progress)[0]


CONTROL_ROLES = ("perceiver", "controller", "recorder")
"""The roles in which runs that share a specimen's stages before control may differ."""


def run_procedures(
    variants: Sequence[Components], seed: int, max_steps: int = 100_000
) -> list[RunReport]:
    """One procedure per variant on one specimen, every stage before control run once, by
    the first variant's components and recorded by its recorder; the variants differ only
    in ``CONTROL_ROLES``. Each further variant's control runs from that state in a forked
    copy of this process (POSIX), one after another, then the first's here; so the control
    stage must not render (a GL context does not survive a fork). Each report reads as if
    its variant had run alone: the shared stages are charged to every one, the waiting for
    the others to none. Without ``os.fork`` the variants run one by one."""
    if len(variants) < 2 or not hasattr(os, "fork"):
        return [run_procedure(v, seed, max_steps) for v in variants]
    if not isinstance(variants[0].backend, Evaluator):
        raise ConfigError("only a simulated backend can share its stages: a real rig is not forked")
    parent = os.getpid()
    try:
        with _stop_signals() as signals:
            return _run(variants[0], seed, max_steps, signals, False, variants[1:])
    finally:
        if os.getpid() != parent:  # a forked variant never returns into its caller
            os._exit(1)


def _fork() -> tuple[int, int]:
    """(0, the pipe to write to) in the child; (its pid, the pipe to read) in the parent."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        return 0, w
    os.close(w)
    return pid, r


def _collect(pid: int, fd: int) -> RunReport:
    """The report a forked variant sends, once it has exited; a stop signal is passed on."""
    chunks: list[bytes] = []
    try:
        while chunk := os.read(fd, 1 << 16):
            chunks.append(chunk)
    except Interrupted as exc:
        os.kill(pid, exc.signum)
        raise
    finally:
        os.close(fd)
        os.waitpid(pid, 0)
    if not chunks:
        raise BiomillError("a forked variant's run ended without its report")
    report: RunReport = pickle.loads(b"".join(chunks))
    return report


def _send(fd: int, report: RunReport) -> NoReturn:
    try:
        view = memoryview(pickle.dumps(report))
        while view:
            view = view[os.write(fd, view) :]
    finally:
        os._exit(0)


def _run(
    c: Components,
    seed: int,
    max_steps: int,
    signals: _Signals,
    progress: bool,
    others: Sequence[Components] = (),
) -> list[RunReport]:
    """The procedure with ``c``; then, with ``others``, theirs (``run_procedures``): the
    reports in that order."""
    rec = c.recorder
    wall0 = time.perf_counter()
    rig: Rig | None = None
    log: recording.RunLog | None = None
    ctx: ControlContext | None = None
    reg: RegistrationResult | None = None
    cal: CalibrationResult | None = None
    plan: MillingPlan | None = None
    fault: str | None = None
    clock = _Clock(progress)
    child: int | None = None  # in a forked variant: the pipe its report goes to
    forked: list[RunReport] = []
    try:
        rec.properties({"seed": seed, "version": __version__, "started": _now_iso()})
        rig = c.backend.connect(c.task.specimen, seed)
        rec.set_time(0, rig.now_s())
        log = recording.RunLog(rig, rec)

        clock.enter("prior")
        anatomy = c.prior.load()
        constraint = c.task.constraint(anatomy)
        recording.prior(rec, anatomy, constraint)

        clock.enter("capture")
        home = rig.arm.tip()
        rig.arm.retract()  # image the specimen without the tool in view
        pair = rig.camera.capture()
        rig.arm.follow(home, RETURN_SPEED_MM_S)
        check_frames(pair)
        stereo = rig.camera.calibration()
        log.drain()
        recording.stereo(rec, pair, stereo)

        clock.enter("reconstruction")
        surface = c.reconstructor.reconstruct(pair, stereo)
        recording.surface(rec, surface, stereo)

        clock.enter("segmentation")
        mask = c.segmenter.segment(pair.left, anatomy.scheme)
        if mask.scheme != anatomy.scheme:
            raise ConfigError(
                f"segmenter's classes {mask.scheme.names} differ from the prior's "
                f"{anatomy.scheme.names}"
            )
        labelled = label_surface(surface, mask, stereo.left)
        recording.segmentation(rec, mask, labelled)

        clock.enter("registration")
        reg = c.registrar.register(anatomy, labelled)
        recording.registration(rec, reg)

        clock.enter("calibration")
        cal = c.calibrator.calibrate(rig, c.detector, stereo, surface)
        rec.set_time(0, rig.now_s())
        log.drain()
        recording.calibration(rec, cal)

        clock.enter("trajectory")
        plan = c.trajectory.plan(constraint, reg.transform, surface, cal.transform)
        plan = replace(plan, geometric_error_mm=geometric_error_mm(reg, cal))
        recording.plan(rec, plan)

        waited = 0.0
        for other in others:
            t0 = time.perf_counter()
            pid, fd = _fork()
            if pid == 0:  # this variant's control, from the state shared so far
                child = fd
                c = replace(c, **{role: getattr(other, role) for role in CONTROL_ROLES})
                rec = c.recorder
                rec.properties({"seed": seed, "version": __version__, "started": _now_iso()})
                log = recording.RunLog(rig, rec)
                break
            forked.append(_collect(pid, fd))
            waited += time.perf_counter() - t0
        wall0 += waited
        clock.skip(waited)

        clock.enter("control")
        ctx = c.controller.start(plan)
        while not ctx.state.terminal and ctx.k < max_steps:
            status = f"{ctx.refinement_iterations} refinements, {rig.now_s() / 60:.1f} sim min"
            clock.enter("control", ctx.state.value, status)
            rec.set_time(ctx.k, rig.now_s())
            c.controller.step(ctx, rig, c.perceiver, rec)
            rec.set_time(ctx.k, rig.now_s())
            log.drain()
            log.step(ctx)
            if ctx.state is MillingState.PERC and isinstance(c.backend, Evaluator):
                _truth(c.backend, rig, rec)  # what remains of the shell, as milling stops
        if not ctx.state.terminal:
            raise BiomillError(f"controller did not terminate within {max_steps} steps")
        if ctx.state is MillingState.ABORTED:
            fault = f"control: {ctx.fault or 'controller aborted'}"
    except (Exception, Interrupted) as exc:  # every end goes through the safe stop below
        fault = (
            f"aborted: {exc} during {clock.stage}"
            if isinstance(exc, Interrupted)
            else f"{clock.stage}: {exc}"
        )
        if ctx is not None and not ctx.state.terminal:
            ctx.fault = fault
            ctx.enter(MillingState.ABORTED)
    finally:
        signals.deferring = True
        clock.enter("safe_stop")
        sim_s, evaluation, safe_state = _safe_stop(
            rig, rec, fault, c.backend, plan, log, ctx, wall0, close_rig=child is None
        )
        clock.enter("done")
        clock.close()
    states = tuple(ctx.states) if ctx is not None else ()
    report = RunReport(
        states=states,
        refinement_iterations=ctx.refinement_iterations if ctx is not None else 0,
        registration=reg,
        calibration=cal,
        plan=plan,
        fault=fault,
        sim_seconds=sim_s,
        wall_seconds=time.perf_counter() - wall0,
        evaluation=evaluation,
        interrupted=signals.first,
        safe_state=safe_state,
        stage_times=clock.times(),
    )
    if child is not None:
        _send(child, report)
    # a fault before a variant's fork ended its run too: the same report
    return [report, *forked, *[report] * (len(others) - len(forked))]


def check_frames(pair: StereoPair) -> None:
    """A black, saturated or covered frame (one value everywhere) or one camera's frame
    delivered for both is a camera fault (``sensing.frame_fault``), whatever the rig's driver
    checked: reconstruction would match nothing, or itself."""
    why = frame_fault(pair)
    if why is not None:
        raise HardwareFault(why)


def _truth(evaluator: Evaluator, rig: Rig, rec: Recorder) -> None:
    """The evaluator's view in the recording; its failure must not end a run."""
    try:
        evaluator.record_truth(rig, rec)
    except Exception as exc:
        rec.text("run/recording", f"recording the truth failed: {exc}")


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _safe_stop(
    rig: Rig | None,
    rec: Recorder,
    fault: str | None,
    backend: Backend,
    plan: MillingPlan | None,
    log: recording.RunLog | None = None,
    ctx: ControlContext | None = None,
    wall0: float | None = None,
    close_rig: bool = True,
) -> tuple[float, dict[str, Any] | None, dict[str, Any] | None]:
    """Spindle off, tool retracted, outcome evaluated (simulations), recording flushed: each
    step tried even if one fails. ``close_rig`` false: a forked variant's copy of the rig,
    whose GL context and devices are the parent's."""
    sim_s = 0.0
    evaluation: dict[str, Any] | None = None
    problems: list[str] = []
    if rig is not None:
        try:
            rig.spindle.set_running(False)
        except Exception as exc:
            problems.append(f"spindle off failed: {exc}")
        try:
            rig.arm.retract()
        except Exception as exc:
            problems.append(f"retract failed: {exc}")
        try:
            sim_s = rig.now_s()
        except Exception as exc:
            problems.append(f"clock failed: {exc}")
        if isinstance(backend, Evaluator):
            try:
                evaluation = backend.evaluate(rig, plan)
            except Exception as exc:
                problems.append(f"evaluation failed: {exc}")
            try:
                backend.record_truth(rig, rec)
            except Exception as exc:
                problems.append(f"recording the truth failed: {exc}")
        if log is not None:
            try:
                rec.set_time(ctx.k if ctx is not None else 0, sim_s)
                log.drain()  # the retract
            except Exception as exc:
                problems.append(f"recording the rig's last moves failed: {exc}")
        safe_state: dict[str, Any] | None = {"problems": problems}
        try:
            safe_state = {
                "spindle_running": rig.spindle.running,
                "tip_r_mm": [float(v) for v in rig.arm.tip().xyz[0]],
                "problems": problems,
            }
        except Exception as exc:
            problems.append(f"reading the rig's state failed: {exc}")
    else:
        safe_state = None
    try:
        if fault is not None:
            rec.text("run/fault", fault)
        for p in problems:
            rec.text("run/safe_stop", p)
        terminated = fault is None and ctx is not None and ctx.state is MillingState.TERM
        outcome = outcome_of(evaluation, fault, terminated)
        rec.document("run/outcome", {"outcome": outcome, "fault": fault, "evaluation": evaluation})
        wall_s = 0.0 if wall0 is None else time.perf_counter() - wall0
        refinements = ctx.refinement_iterations if ctx is not None else 0
        rec.properties(recording.describe_end(outcome, fault, sim_s, wall_s, refinements))
        end = (
            "completed"
            if fault is None
            else fault
            if fault.startswith("aborted")
            else f"fault: {fault}"
        )
        rec.text("run/end", end)
    finally:
        try:
            rec.close()
        finally:
            if rig is not None and close_rig:
                rig.close()
    return sim_s, evaluation, safe_state
