"""The safety supervisor: its own thread, owner of the spindle and of the stop.

Every ``period_s`` it checks the F/T stream (a fault or older than the sensor's staleness
limit), the force and torque limits, the tool's workspace box, the tip's speed, the driver
faults, and, while the spindle runs, the control loop's heartbeat. The first breach trips
it: the arm halts, the spindle is switched off, the tool backs out along its axis where that
is safe (the arm still answers and is not itself the fault), and the why is recorded, in
memory and, line by line, in the log file. After a trip nothing moves and the spindle
cannot start; the rig must be reconnected.
"""

from __future__ import annotations

import json
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar, Protocol

import numpy as np
from annotated_types import Ge, Gt, Le

from biomill_core.arrays import FloatArray
from biomill_core.errors import HardwareFault
from biomill_core.values import Wrench
from biomill_hardware.real.common import RigClock

STALL_S = 0.01  # a wake-up this late means the process, not a device, stood still
DRAIN_S = 0.02  # then the receive threads get this long to read what queued meanwhile
SPEED_WINDOW_S = 0.05  # the tip speed is taken over at least this span (pose timing jitter)


@dataclass(frozen=True)
class SupervisorConfig:
    """Limits the lab writes for its rig and specimen (no defaults are assumed safe:
    ``REQUIRED`` must be in the rig file). The workspace box is in {R}, mm."""

    REQUIRED: ClassVar[tuple[str, ...]] = (
        "max_force_n",
        "max_torque_nmm",
        "max_tip_speed_mm_s",
        "workspace_min_mm",
        "workspace_max_mm",
    )

    max_force_n: Annotated[float, Gt(0.0)] = 1.0
    max_torque_nmm: Annotated[float, Gt(0.0)] = 1.0
    max_tip_speed_mm_s: Annotated[float, Gt(0.0)] = 1.0
    workspace_min_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    workspace_max_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    heartbeat_s: Annotated[float, Gt(0.0), Le(10.0)] = 2.0
    period_s: Annotated[float, Ge(0.001), Le(0.05)] = 0.005
    back_off_mm: Annotated[float, Ge(0.0), Le(20.0)] = 2.0
    back_off_timeout_s: Annotated[float, Gt(0.0), Le(10.0)] = 2.0
    log: str = ""


class SupervisedSensor(Protocol):
    def fault(self) -> str | None: ...
    def read(self) -> Wrench: ...


class SupervisedArm(Protocol):
    def fault(self) -> str | None: ...
    def latest(self) -> tuple[float, FloatArray] | None: ...
    def halt(self) -> None: ...
    def back_off(self, distance_mm: float, timeout_s: float) -> None: ...


class SupervisedSpindle(Protocol):
    def set_running(self, on: bool) -> None: ...


@dataclass(frozen=True)
class Event:
    """One entry of the supervisor's record: a breach or what it did about it."""

    time_s: float
    kind: str
    message: str


class Supervisor:
    def __init__(
        self,
        config: SupervisorConfig,
        ft: SupervisedSensor,
        arm: SupervisedArm,
        spindle: SupervisedSpindle,
        clock: RigClock,
    ) -> None:
        self.config = config
        self._ft, self._arm, self._spindle, self._clock = ft, arm, spindle, clock
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.events: list[Event] = []
        self.tripped: Event | None = None
        self.safe = threading.Event()  # set once a trip's stop, spindle off and back-off ran
        self.armed = False  # set once every driver passed its self-check
        self.spindle_on = False
        self.spindle_changes: list[tuple[float, bool]] = [(-np.inf, False)]  # for recordings
        self._beat = clock.now()
        self._speed_ref: tuple[float, FloatArray] | None = None
        self._lo = np.asarray(config.workspace_min_mm, dtype=np.float64)
        self._hi = np.asarray(config.workspace_max_mm, dtype=np.float64)
        self._log = Path(config.log) if config.log else None

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._record("start", f"limits {json.dumps(asdict(self.config))}")
        self._beat = self._clock.now()
        self._thread = threading.Thread(target=self._run, name="supervisor", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.config.back_off_timeout_s + 1.0)

    def _run(self) -> None:
        period = self.config.period_s
        last = self._clock.now()
        while not self._stop.wait(period):
            if self.tripped is not None:
                return
            now = self._clock.now()
            held, last = now - last - period, now
            if held > STALL_S:
                # The whole process stood still (a library held the interpreter lock, e.g.
                # open3d); the receive threads stood too, so their data are old for that
                # reason alone. Recorded, and the checks wait for them to catch up.
                self._record("stall", f"the supervisor was held {held * 1000:.0f} ms")
                self._stop.wait(DRAIN_S)
                last = self._clock.now()
                continue
            breach = self.check()
            if breach is not None:
                self.trip(*breach)
                return

    # ------------------------------------------------------------ the run's side
    def beat(self) -> None:
        self._beat = self._clock.now()

    def guard(self, max_force_n: float) -> None:
        """Per streamed target: the heartbeat, the trip, and the move's own force limit
        watched on the host from the F/T stream."""
        self.beat()
        if self.tripped is not None:
            raise HardwareFault(f"supervisor: {self.tripped.message}")
        if max_force_n < np.inf:
            f = float(np.linalg.norm(self._ft.read().force_n))
            if f > max_force_n:
                raise HardwareFault(f"guarded move: force {f:.2f} N over the limit {max_force_n} N")

    def set_spindle(self, on: bool) -> None:
        """The only way to the spindle: refused on before the self-checks or after a trip."""
        self.beat()
        if on and not self.armed:
            raise HardwareFault("supervisor: the drivers' self-checks have not all passed")
        if on and self.tripped is not None:
            raise HardwareFault(f"supervisor: {self.tripped.message}")
        if not on:
            self.spindle_on = False
        try:
            self._spindle.set_running(on)
        except Exception as exc:
            self.trip("spindle", str(exc))
            raise
        self.spindle_on = on
        self._record("spindle", "on" if on else "off")
        self.spindle_changes.append((self._clock.now(), on))

    # ------------------------------------------------------------ checks
    def check(self) -> tuple[str, str] | None:
        """The first breach now, as (kind, message), or None."""
        c = self.config
        why = self._ft.fault()
        if why is not None:
            return "ft", why
        try:
            w = self._ft.read()
        except HardwareFault as exc:
            return "ft", str(exc)
        f = float(np.linalg.norm(w.force_n))
        if f > c.max_force_n:
            return "force", f"force {f:.2f} N over the limit {c.max_force_n} N"
        m = float(np.linalg.norm(w.torque_nmm))
        if m > c.max_torque_nmm:
            return "torque", f"torque {m:.1f} N mm over the limit {c.max_torque_nmm} N mm"
        why = self._arm.fault()
        if why is not None:
            return "arm", why
        got = self._arm.latest()
        if got is not None:
            t, tip = got
            if np.any(tip < self._lo) or np.any(tip > self._hi):
                return "workspace", (
                    f"tool at {np.round(tip, 3).tolist()} mm, outside the workspace box "
                    f"{list(c.workspace_min_mm)}..{list(c.workspace_max_mm)} mm"
                )
            ref = self._speed_ref
            if ref is None or t - ref[0] > 4 * SPEED_WINDOW_S:
                self._speed_ref = (t, tip)
            elif t - ref[0] >= SPEED_WINDOW_S:
                v = float(np.linalg.norm(tip - ref[1])) / (t - ref[0])
                self._speed_ref = (t, tip)
                if v > c.max_tip_speed_mm_s:
                    return (
                        "speed",
                        f"tip speed {v:.1f} mm/s over the limit {c.max_tip_speed_mm_s} mm/s",
                    )
        if self.spindle_on and self._clock.now() - self._beat > c.heartbeat_s:
            age = self._clock.now() - self._beat
            return (
                "heartbeat",
                f"no heartbeat from the control loop for {age:.2f} s (limit {c.heartbeat_s} s)",
            )
        return None

    def trip(self, kind: str, message: str) -> None:
        """Stop the arm, spindle off, back out where safe, record why. Once."""
        with self._lock:
            if self.tripped is not None:
                return
            self.tripped = self._record(kind, message)
        try:
            self._make_safe(kind)
        finally:
            self.safe.set()

    def _make_safe(self, kind: str) -> None:
        try:
            self._arm.halt()
            self._record("stop", "arm halted")
        except Exception as exc:
            self._record("problem", f"halting the arm failed: {exc}")
        try:
            self._spindle.set_running(False)
            self.spindle_on = False
            self._record("spindle", "off")
            self.spindle_changes.append((self._clock.now(), False))
        except Exception as exc:
            self._record("problem", f"spindle off failed: {exc}")
        if kind in ("arm", "speed"):
            self._record("retract", f"not backing off: the arm itself is the fault ({kind})")
            return
        try:
            self._arm.back_off(self.config.back_off_mm, self.config.back_off_timeout_s)
            self._record("retract", f"backed off {self.config.back_off_mm} mm along the tool axis")
        except Exception as exc:
            self._record("problem", f"backing off failed: {exc}")

    def _record(self, kind: str, message: str) -> Event:
        ev = Event(self._clock.now(), kind, message)
        self.events.append(ev)
        if self._log is not None:
            try:
                with self._log.open("a") as fh:  # one line each, flushed: nothing is lost
                    fh.write(json.dumps(asdict(ev)) + "\n")
            except OSError:
                pass  # the record in memory stays; a full disk must not stop the stop
        return ev

    def summary(self) -> dict[str, Any]:
        return {
            "tripped": None if self.tripped is None else asdict(self.tripped),
            "events": [asdict(e) for e in self.events],
        }
