"""A micromotor controller on a serial line (pyserial), through a configurable line protocol.

Every command is followed by the status query; the reply must match ``status_reply`` (a
regular expression with the groups ``state`` and, optionally, ``rpm``) and report the state
asked for, or the command is a fault. Reads are bounded in time and length.
"""

from __future__ import annotations

import os
import re
import threading
from dataclasses import dataclass
from typing import Annotated, Any

from annotated_types import Ge, Gt, Le

from biomill_core.errors import ConfigError, HardwareFault
from biomill_core.interfaces import Spindle

MAX_LINE = 256
MAX_RPM = 200_000


@dataclass(frozen=True)
class SpindleStatus:
    running: bool
    rpm: int | None


def parse_status(line: bytes, pattern: re.Pattern[str], on_word: str) -> SpindleStatus | None:
    """The status in one reply line, or None for anything that is not a well-formed reply."""
    if len(line) > MAX_LINE:
        return None
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError:
        return None
    m = pattern.fullmatch(text)
    if m is None or "state" not in pattern.groupindex:
        return None
    rpm: int | None = None
    if "rpm" in pattern.groupindex and m.group("rpm") is not None:
        digits = m.group("rpm")
        if not digits.isascii() or not digits.isdigit() or len(digits) > 7:
            return None
        rpm = int(digits)
        if rpm > MAX_RPM:
            return None
    return SpindleStatus(m.group("state") == on_word, rpm)


@dataclass(frozen=True)
class SerialSpindleConfig:
    """The controller's port (a device path or a pyserial URL) and its line protocol.

    ``speed`` is sent before ``on`` with ``{rpm}`` filled in ("" = the controller keeps its
    own speed). Commands are ASCII; ``\\n`` and ``\\r`` escapes are understood."""

    port: str = "/dev/ttyUSB0"
    baud: Annotated[int, Ge(300), Le(4_000_000)] = 115200
    timeout_s: Annotated[float, Gt(0.0), Le(5.0)] = 0.2
    retries: Annotated[int, Ge(0), Le(5)] = 2
    rpm: Annotated[int, Ge(0), Le(MAX_RPM)] = 0
    on: str = "M3\\n"
    off: str = "M5\\n"
    speed: str = ""
    status: str = "?\\n"
    status_reply: str = r"(?P<state>ON|OFF)(?: (?P<rpm>\d+))?"
    on_word: str = "ON"

    def probe(self) -> str | None:
        if "://" in self.port or os.path.exists(self.port):
            return None
        return f"serial port {self.port!r} does not exist"

    def pattern(self) -> re.Pattern[str]:
        try:
            pat = re.compile(self.status_reply)
        except re.error as exc:
            raise ConfigError(f"spindle status_reply is not a regular expression: {exc}") from None
        if "state" not in pat.groupindex:
            raise ConfigError("spindle status_reply needs a (?P<state>...) group")
        return pat


def _unescape(text: str) -> bytes:
    return text.replace("\\r", "\r").replace("\\n", "\n").encode("ascii")


class SerialSpindle(Spindle):
    def __init__(self, config: SerialSpindleConfig) -> None:
        self.config = config
        self._pattern = config.pattern()
        self._port: Any = None
        self._running = False
        self._confirmed = False  # an unanswered command leaves the state unknown
        self._lock = threading.Lock()  # the supervisor and the run share the line

    def connect(self) -> None:
        import serial  # the real extra

        c = self.config
        try:
            self._port = serial.serial_for_url(
                c.port, baudrate=c.baud, timeout=c.timeout_s, write_timeout=c.timeout_s
            )
        except (serial.SerialException, ValueError) as exc:
            raise HardwareFault(f"spindle: cannot open {c.port!r} ({exc})") from None

    def close(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None

    def query(self) -> SpindleStatus:
        """Ask for the status; ``HardwareFault`` when no well-formed reply comes in time."""
        c = self.config
        with self._lock:
            if self._port is None:
                raise HardwareFault("spindle: not connected")
            for _ in range(c.retries + 1):
                self._port.reset_input_buffer()
                self._write(c.status)
                line = self._port.read_until(b"\n", MAX_LINE)
                status = parse_status(line, self._pattern, c.on_word)
                if status is not None:
                    return status
        raise HardwareFault(
            f"spindle at {c.port!r} did not answer the status query within {c.timeout_s} s "
            f"({c.retries + 1} tries)"
        )

    def _write(self, text: str) -> None:
        import serial

        try:
            self._port.write(_unescape(text))
            self._port.flush()
        except serial.SerialException as exc:
            raise HardwareFault(f"spindle: write to {self.config.port!r} failed ({exc})") from None

    def set_running(self, on: bool) -> None:
        c = self.config
        self._confirmed = False
        with self._lock:
            if self._port is None:
                raise HardwareFault("spindle: not connected")
            if on and c.speed:
                self._write(c.speed.replace("{rpm}", str(c.rpm)))
            self._write(c.on if on else c.off)
        status = self.query()
        self._running, self._confirmed = status.running, True
        if status.running != on:
            raise HardwareFault(
                f"spindle: asked {'on' if on else 'off'}, the controller reports "
                f"{'on' if status.running else 'off'}"
            )

    @property
    def running(self) -> bool:
        """The state the controller last confirmed; True while it is unknown (an
        unanswered command), as a stopped burr must be confirmed."""
        return self._running or not self._confirmed

    def self_check(self) -> str:
        status = self.query()
        self._running, self._confirmed = status.running, True
        if status.running:
            raise HardwareFault("spindle: running before the run started")
        return "answers, off" + ("" if status.rpm is None else f" (reports {status.rpm} rpm)")
