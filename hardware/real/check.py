"""``biomill rig check rig.toml``: a lab's walk through each device of its rig, one line per
step: the rig file, every address, then each driver's connect and read, the F/T tare, a
0.1 mm jog of the tool along its axis (away from the specimen and back) and a spindle
pulse, the last two under the supervisor. A step that fails ends the walk; everything
opened is closed and the spindle is left off."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from biomill_core.errors import BiomillError
from biomill_core.frames import R
from biomill_core.geometry import Points
from biomill_hardware.real.backend import CONNECT_ORDER, RealRig, close_all, open_driver
from biomill_hardware.real.common import RigClock
from biomill_hardware.real.rig_file import load_rig, probe


class _Failed(Exception):
    """A step failed; its line is printed."""


def check_rig(
    path: Path, echo: Callable[[str], None], jog_mm: float = 0.1, pulse_s: float = 0.5
) -> bool:
    """Run every step, print each; True when all passed."""
    drivers: dict[str, Any] = {}
    rig: RealRig | None = None

    def step(name: str, action: Callable[[], str | None]) -> None:
        try:
            detail = action()
        except BiomillError as exc:
            echo(f"FAIL  {name}: {exc}")
            raise _Failed from None
        echo(f"ok    {name}" + (f": {detail}" if detail else ""))

    try:
        try:
            rig_file = load_rig(path)
        except BiomillError as exc:
            echo(f"FAIL  {str(exc).replace('config file', 'rig file')}")
            return False
        echo(f"ok    rig file {path}: specimen {rig_file.specimen}")
        step("addresses", lambda: probe(rig_file))
        clock = RigClock()
        for role in CONNECT_ORDER:
            d = rig_file.drivers[role]

            def connect(role: str = role, d: Any = d) -> str:
                drivers[role] = open_driver(d, clock)
                drivers[role].connect()
                return f"driver {d.name}"

            step(f"connect {role}", connect)

            def read(role: str = role) -> str:
                return str(drivers[role].self_check())

            step(f"read {role}", read)
        step("tare force_torque", lambda: drivers["force_torque"].tare())
        rig = RealRig(rig_file, drivers, clock)
        rig.supervisor.armed = True
        rig.supervisor.start()
        live = rig

        def jog() -> str:
            start = live.arm.tip()
            axis = live.arm.pose().matrix[:3, 2]
            away = Points(R, start.xyz - axis * jog_mm)
            live.arm.follow(away, 0.5)
            live.arm.follow(start, 0.5)
            return f"{jog_mm} mm along the tool axis and back"

        def pulse() -> str:
            live.spindle.set_running(True)
            time.sleep(pulse_s)
            live.spindle.set_running(False)
            return f"on for {pulse_s} s, then off (confirmed by the controller)"

        step(f"jog {jog_mm} mm", jog)
        step("spindle pulse", pulse)
        if rig.supervisor.tripped is not None:
            echo(f"FAIL  supervisor: {rig.supervisor.tripped.message}")
            return False
        echo("ok    supervisor: no breach")
        return True
    except _Failed:
        return False
    finally:
        if rig is not None:
            rig.close()
        else:
            with contextlib.suppress(Exception):
                if "spindle" in drivers:
                    drivers["spindle"].set_running(False)
            close_all(drivers)
