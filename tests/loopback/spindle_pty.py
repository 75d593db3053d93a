"""A micromotor controller on a pseudo-terminal: ``M3`` on, ``M5`` off, ``S<rpm>`` speed,
``?`` answers ``ON <rpm>`` or ``OFF <rpm>``. ``mute`` stops it answering; ``commands`` is
every line it received."""

from __future__ import annotations

import os
import select
import threading
import tty
from collections.abc import Callable


class SpindlePty:
    def __init__(self, on_change: Callable[[bool], None] | None = None) -> None:
        self.on_change = on_change
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.running = False
        self.rpm = 0
        self.mute = False
        self.garble = False
        self.commands: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="spindle-pty", daemon=True)

    def __enter__(self) -> SpindlePty:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        os.close(self.master)
        os.close(self.slave)

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.01)
            if not ready:
                continue
            try:
                buf += os.read(self.master, 256)
            except OSError:
                return
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                self._handle(line.decode("ascii", "replace").strip())

    def _handle(self, cmd: str) -> None:
        self.commands.append(cmd)
        if cmd in ("M3", "M5"):
            self.running = cmd == "M3"
            if self.on_change is not None:
                self.on_change(self.running)
        elif cmd.startswith("S") and cmd[1:].isdigit():
            self.rpm = int(cmd[1:])
        elif cmd == "?" and not self.mute:
            reply = (
                b"\xff\xfe garbage"
                if self.garble
                else (f"{'ON' if self.running else 'OFF'} {self.rpm}".encode())
            )
            os.write(self.master, reply + b"\r\n")
