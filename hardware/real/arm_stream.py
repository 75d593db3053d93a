"""What the ros2 and ur_rtde arms share: Cartesian targets streamed at a fixed rate along a
path, the host-side guard each period, the pose buffer, the retract and the halt.

A client supplies ``_send`` (one target for the burr centre, {R} mm, orientation kept),
``_stop_controller`` and feeds ``_on_pose`` from its receive side."""

from __future__ import annotations

import math
import threading
import time
from abc import abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, ClassVar

import numpy as np
from annotated_types import Ge, Gt, Le

from biomill_core.arrays import FloatArray
from biomill_core.errors import HardwareFault, InputError
from biomill_core.frames import R, Tool
from biomill_core.geometry import Points, Transform
from biomill_core.interfaces import Arm
from biomill_core.values import TipTrace
from biomill_hardware.real.common import RigClock, wait_for

Guard = Callable[[float], None]
"""Called once per streamed target with the move's force limit; raises to stop the move."""


@dataclass(frozen=True)
class ArmMotion:
    """Motion settings every arm driver takes. ``park_mm``: where ``retract`` parks the
    burr centre in {R} (clear of the specimen, out of the microscope's view); ``safe_z_mm``:
    the height in {R} it rises to first; ``retract_mm``: how far it backs out along the
    tool axis before that (and how far the supervisor backs out on a breach)."""

    REQUIRED: ClassVar[tuple[str, ...]] = ("park_mm", "safe_z_mm")

    rate_hz: Annotated[float, Gt(1.0), Le(1000.0)] = 100.0
    max_speed_mm_s: Annotated[float, Gt(0.0), Le(50.0)] = 5.0
    retract_speed_mm_s: Annotated[float, Gt(0.0), Le(50.0)] = 2.0
    retract_mm: Annotated[float, Ge(0.0), Le(20.0)] = 2.0
    park_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    safe_z_mm: float = 0.0
    pose_timeout_s: Annotated[float, Gt(0.0), Le(2.0)] = 0.2
    arrive_tol_mm: Annotated[float, Gt(0.0), Le(5.0)] = 0.05
    arrive_timeout_s: Annotated[float, Gt(0.0), Le(30.0)] = 2.0
    connect_timeout_s: Annotated[float, Gt(0.0), Le(30.0)] = 2.0
    buffer: Annotated[int, Ge(16), Le(1 << 20)] = 1 << 16


class StreamingArm(Arm):
    def __init__(self, motion: ArmMotion, clock: RigClock) -> None:
        self.motion = motion
        self._clock = clock
        self._lock = threading.Lock()
        self._motion_lock = threading.Lock()  # one mover at a time: the run or the supervisor
        self._halt = threading.Event()
        self._buf = np.zeros((motion.buffer, 4))  # rig time, burr centre xyz (mm)
        self._count = 0
        self._rot = np.eye(3)  # tool axes in {R}, the latest reported
        self._last_rx = -math.inf
        self._fault: str | None = None
        self._target: FloatArray | None = None
        self.guard: Guard | None = None

    # ------------------------------------------------------------ client side
    @abstractmethod
    def _send(self, xyz_mm: FloatArray, rotation: FloatArray) -> None:
        """Stream one target pose of the burr centre ({R} mm, tool axes in {R})."""

    @abstractmethod
    def _stop_controller(self) -> None:
        """Ask the controller to stop where it is."""

    def _on_pose(self, xyz_mm: FloatArray, rotation: FloatArray) -> None:
        if not (np.all(np.isfinite(xyz_mm)) and np.all(np.isfinite(rotation))):
            self._latch("arm: non-finite tool pose reported")
            return
        now = self._clock.now()
        with self._lock:
            self._buf[self._count % len(self._buf)] = (now, *xyz_mm)
            self._count += 1
            self._rot = rotation
            self._last_rx = now

    def _latch(self, why: str) -> None:
        with self._lock:
            if self._fault is None:
                self._fault = why
        self._halt.set()

    # ------------------------------------------------------------ state
    def fault(self) -> str | None:
        with self._lock:
            if self._fault is not None:
                return self._fault
            age = self._clock.now() - self._last_rx
        if age > self.motion.pose_timeout_s:
            limit_ms = self.motion.pose_timeout_s * 1000
            return f"arm: no tool pose for {age * 1000:.0f} ms (limit {limit_ms:.0f} ms)"
        return None

    def latest(self) -> tuple[float, FloatArray] | None:
        """The newest reported burr centre with its rig time, or None before the first."""
        with self._lock:
            if self._count == 0:
                return None
            row = self._buf[(self._count - 1) % len(self._buf)].copy()
        return float(row[0]), row[1:]

    def _fresh(self) -> None:
        """Raise the fault, but first give the receive side one pose timeout to catch up:
        the caller may itself have held the process (a long call that kept the lock)."""
        try:
            wait_for(lambda: self.fault() is None, self.motion.pose_timeout_s, "")
        except HardwareFault:
            raise HardwareFault(self.fault() or "arm: no fresh tool pose") from None

    def wait_for_pose(self) -> None:
        wait_for(lambda: self._count > 0, self.motion.connect_timeout_s, "arm: no tool pose")

    def tip(self) -> Points[R]:
        got = self.latest()
        if got is None:
            raise HardwareFault("arm: no tool pose yet")
        return Points(R, got[1][None])

    def pose(self) -> Transform[Tool, R]:
        got = self.latest()
        if got is None:
            raise HardwareFault("arm: no tool pose yet")
        m = np.eye(4)
        with self._lock:
            m[:3, :3] = self._rot
        m[:3, 3] = got[1]
        return Transform(Tool, R, m)

    def stream(self, since_s: float) -> TipTrace:
        with self._lock:
            n = min(self._count, len(self._buf))
            rows = self._buf[np.arange(self._count - n, self._count) % len(self._buf)].copy()
        rows = rows[rows[:, 0] > since_s + 1e-12]
        return TipTrace(rows[:, 0].copy(), Points(R, rows[:, 1:4].copy()))

    # ------------------------------------------------------------ motion
    def follow(
        self,
        path: Points[R],
        speed_mm_s: float,
        max_force_n: float = math.inf,
        stop_when: Callable[[], bool] | None = None,
    ) -> None:
        if path.frame is not R:
            raise InputError(f"follow: path must be in {{R}}, got {{{path.frame.symbol}}}")
        limit = self.motion.max_speed_mm_s
        if not (math.isfinite(speed_mm_s) and 0.0 < speed_mm_s <= limit):
            raise InputError(f"follow: speed must lie in (0, {limit}] mm/s, got {speed_mm_s}")
        if not max_force_n > 0.0:
            raise InputError(f"follow: max_force_n must be > 0, got {max_force_n}")
        xyz = np.asarray(path.xyz, dtype=np.float64).reshape(-1, 3)
        if len(xyz) == 0:
            return
        if not np.all(np.isfinite(xyz)):
            raise InputError("follow: path has non-finite points")
        self._move(xyz, speed_mm_s, max_force_n, self.guard, stop_when)

    def retract(self) -> None:
        """Back out along the tool axis, rise to ``safe_z_mm``, then go to ``park_mm``."""
        tip = self.tip().xyz[0]
        park = np.asarray(self.motion.park_mm, dtype=np.float64)
        if np.linalg.norm(tip - park) < self.motion.arrive_tol_mm:
            return
        knots = []
        if tip[2] < self.motion.safe_z_mm:
            back = tip - self.pose().matrix[:3, 2] * self.motion.retract_mm
            knots += [back, np.array([back[0], back[1], max(back[2], self.motion.safe_z_mm)])]
        knots.append(park)
        self._move(np.array(knots), self.motion.retract_speed_mm_s, math.inf, self.guard)

    def halt(self) -> None:
        """Stop now: the streaming loop ends at its next period, the controller is told."""
        self._halt.set()
        self._stop_controller()

    def back_off(self, distance_mm: float, timeout_s: float) -> None:
        """The supervisor's retreat along the tool axis, once the run's move has ended."""
        if not self._motion_lock.acquire(timeout=timeout_s):
            raise HardwareFault("arm: the run's move did not end; not backing off")
        try:
            self._halt.clear()
            tip = self.tip().xyz[0]
            back = tip - self.pose().matrix[:3, 2] * distance_mm
            self._stream(np.array([back]), self.motion.retract_speed_mm_s, math.inf, None)
        finally:
            self._halt.set()  # nothing moves after the supervisor's retreat
            self._motion_lock.release()

    def _move(
        self,
        xyz: FloatArray,
        speed: float,
        max_force_n: float,
        guard: Guard | None,
        stop_when: Callable[[], bool] | None = None,
    ) -> None:
        if self._halt.is_set():
            raise HardwareFault(self.fault() or "arm: halted by the supervisor")
        with self._motion_lock:
            self._stream(xyz, speed, max_force_n, guard, stop_when)

    def _stream(
        self,
        xyz: FloatArray,
        speed: float,
        max_force_n: float,
        guard: Guard | None,
        stop_when: Callable[[], bool] | None = None,
    ) -> None:
        self._fresh()
        start = self._target if self._target is not None else self.tip().xyz[0]
        pts = np.vstack([start[None], xyz])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        s_vert = np.r_[0.0, np.cumsum(seg)]
        dt = 1.0 / self.motion.rate_hz
        n = max(1, math.ceil(s_vert[-1] / (speed * dt)))
        s_t = np.minimum(speed * dt * np.arange(1, n + 1), s_vert[-1])
        targets = np.column_stack([np.interp(s_t, s_vert, pts[:, j]) for j in range(3)])
        with self._lock:
            rot = self._rot.copy()
        t_next = time.monotonic()
        for target in targets:
            if self._halt.is_set():
                raise HardwareFault(self.fault() or "arm: halted by the supervisor")
            self._fresh()  # no target while the arm is not seen
            if guard is not None:
                guard(max_force_n)
            if stop_when is not None and stop_when():
                break  # stop where the last target was sent (the arm is there or nearly)
            self._send(target, rot)
            self._target = target
            t_next += dt
            time.sleep(max(0.0, t_next - time.monotonic()))
        end = self._target if self._target is not None else targets[-1]

        def arrived() -> bool:
            got = self.latest()
            if self._halt.is_set() or self.fault() is not None:
                return True
            if guard is not None:
                guard(max_force_n)
            return (
                got is not None and float(np.linalg.norm(got[1] - end)) <= self.motion.arrive_tol_mm
            )

        wait_for(arrived, self.motion.arrive_timeout_s, f"arm: did not reach {np.round(end, 3)} mm")
        if self._halt.is_set() or self.fault() is not None:
            raise HardwareFault(self.fault() or "arm: halted by the supervisor")
