"""The rig file (``rig.toml``): which driver plays each role, with its parameters, and the
supervisor's limits; validated, addresses probed, before anything connects or moves.

    specimen = "egg"
    [force_torque]
    driver = "netft"
    host = "192.168.1.1"
    ...
    [supervisor]
    max_force_n = 3.0
    ...

Relative file paths in it are relative to the rig file.
"""

from __future__ import annotations

import dataclasses
import glob
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from biomill_core.config import parse_params, read_toml
from biomill_core.errors import ConfigError
from biomill_hardware.real.camera import OpenCvStereoConfig
from biomill_hardware.real.netft import NetFtConfig
from biomill_hardware.real.ros2_arm import Ros2ArmConfig
from biomill_hardware.real.spindle_serial import SerialSpindleConfig
from biomill_hardware.real.supervisor import SupervisorConfig
from biomill_hardware.real.ur_rtde_arm import UrRtdeArmConfig

DRIVERS: dict[str, dict[str, type[Any]]] = {
    "force_torque": {"netft": NetFtConfig},
    "camera": {"opencv": OpenCvStereoConfig},
    "arm": {"ros2": Ros2ArmConfig, "ur_rtde": UrRtdeArmConfig},
    "spindle": {"serial": SerialSpindleConfig},
}
ROLES = tuple(DRIVERS)
SPECIMENS = ("egg", "mouse", "cochlea")
TOP_LEVEL = ("specimen", *ROLES, "supervisor")
PATH_FIELDS = ("calibration", "camera_info_left", "camera_info_right", "left", "right", "log")


@dataclass(frozen=True)
class Driver:
    role: str
    name: str
    config: Any


@dataclass(frozen=True)
class RigFile:
    path: Path
    specimen: str
    drivers: dict[str, Driver]
    supervisor: SupervisorConfig


def describe_drivers() -> str:
    return "; ".join(f"{role}: {', '.join(names)}" for role, names in DRIVERS.items())


def load_rig(path: Path) -> RigFile:
    """Parse and validate ``path``; ``ConfigError`` naming the key and the valid choices."""
    raw = read_toml(path)
    where = f"rig file {str(path)!r}"
    unknown = sorted(set(raw) - set(TOP_LEVEL))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; valid: {', '.join(TOP_LEVEL)}")
    specimen = raw.get("specimen")
    if specimen not in SPECIMENS:
        raise ConfigError(
            f"{where}: specimen {specimen!r} is not valid; valid: {', '.join(SPECIMENS)}"
        )
    drivers: dict[str, Driver] = {}
    for role, choices in DRIVERS.items():
        valid = ", ".join(choices)
        table = raw.get(role)
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: no [{role}] table naming its driver; valid: {valid}")
        table = dict(table)
        name = table.pop("driver", None)
        if name is None:
            raise ConfigError(f"{where}: [{role}] names no driver; valid: {valid}")
        if name not in choices:
            raise ConfigError(f"{where}: unknown {role} driver {name!r}; valid: {valid}")
        cfg_type = choices[name]
        here = f"{where} [{role}] driver {name!r}"
        _required(cfg_type, table, here)
        cfg = parse_params(cfg_type, table, here)
        drivers[role] = Driver(role, name, _resolve_paths(cfg, path.parent))
    sup_table = raw.get("supervisor")
    if not isinstance(sup_table, dict):
        raise ConfigError(
            f"{where}: no [supervisor] table; it needs {', '.join(SupervisorConfig.REQUIRED)}"
        )
    _required(SupervisorConfig, sup_table, f"{where} [supervisor]")
    sup = _resolve_paths(
        parse_params(SupervisorConfig, sup_table, f"{where} [supervisor]"), path.parent
    )
    lo, hi = sup.workspace_min_mm, sup.workspace_max_mm
    if not all(a < b for a, b in zip(lo, hi, strict=True)):
        raise ConfigError(f"{where} [supervisor]: workspace_min_mm must lie below workspace_max_mm")
    return RigFile(path, specimen, drivers, sup)


def _required(cfg_type: type[Any], table: dict[str, Any], where: str) -> None:
    fields = [f.name for f in dataclasses.fields(cfg_type)]
    unknown = sorted(set(table) - set(fields))
    if unknown:
        valid = ", ".join(["driver", *fields] if where.endswith("'") else fields)
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; valid: {valid}")
    missing = [k for k in getattr(cfg_type, "REQUIRED", ()) if k not in table]
    if missing:
        raise ConfigError(f"{where}: {missing[0]} is required (no default is safe for a rig)")


def _resolve_paths(cfg: Any, base: Path) -> Any:
    changes = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name in PATH_FIELDS and isinstance(value, str) and _is_relative_file(value):
            changes[f.name] = str(base / value)
    return dataclasses.replace(cfg, **changes) if changes else cfg


def _is_relative_file(value: str) -> bool:
    return (
        bool(value) and not value.isdigit() and "://" not in value and not Path(value).is_absolute()
    )


def probe(rig: RigFile) -> None:
    """Check every address the rig file names before connecting: ``ConfigError`` naming the
    role, what did not answer, and what is there to choose from where that can be listed."""
    for role, d in rig.drivers.items():
        why = d.config.probe()
        if why is None:
            continue
        raise ConfigError(f"rig file {str(rig.path)!r} [{role}]: {why}; {_choices(role)}")


def _choices(role: str) -> str:
    if role == "spindle":
        ports = sorted(
            glob.glob("/dev/ttyUSB*") + glob.glob("/dev/ttyACM*") + glob.glob("/dev/ttyS[0-9]")
        )
        return f"serial ports here: {', '.join(ports) or '(none)'}"
    if role == "camera":
        devices = sorted(glob.glob("/dev/video*"))
        return f"video devices here: {', '.join(devices) or '(none)'}; or a file or URL"
    return "check its host and port"
