"""Every loopback peer at once, and the rig file that points the real drivers at them."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from biomill_hardware.real.calibrate import Board
from loopback.rdt_server import RdtServer
from loopback.rosbridge_peer import PeerArm, PointArm, RosbridgePeer
from loopback.spindle_pty import SpindlePty
from loopback.video import board_views, write_pairs

CALIBRATION = """%YAML:1.0
---
image_width: 320
image_height: 240
K1: !!opencv-matrix
  rows: 3
  cols: 3
  dt: d
  data: [400, 0, 160, 0, 400, 120, 0, 0, 1]
D1: [0, 0, 0, 0, 0]
K2: !!opencv-matrix
  rows: 3
  cols: 3
  dt: d
  data: [400, 0, 160, 0, 400, 120, 0, 0, 1]
D2: [0, 0, 0, 0, 0]
R: [1, 0, 0, 0, 1, 0, 0, 0, 1]
T: [-5, 0, 0]
"""


@dataclass
class Peers:
    rdt: RdtServer
    spindle: SpindlePty
    bridge: RosbridgePeer
    arm: Any
    rig_toml: Path
    log: Path


def rig_text(peers_ports: dict[str, Any], folder: Path, supervisor: dict[str, Any]) -> str:
    sup = {
        "max_force_n": 3.0,
        "max_torque_nmm": 300.0,
        "max_tip_speed_mm_s": 40.0,
        "workspace_min_mm": [-20.0, -20.0, 0.0],
        "workspace_max_mm": [20.0, 20.0, 30.0],
        "heartbeat_s": 5.0,
        "log": "supervisor.jsonl",
        **supervisor,
    }
    lines = [
        'specimen = "egg"',
        "",
        "[force_torque]",
        'driver = "netft"',
        'host = "127.0.0.1"',
        f"port = {peers_ports['rdt']}",
        "stale_s = 0.25",  # the peers share the test process: a loaded machine delays them
        "connect_timeout_s = 3.0",
        "tare_samples = 20",
        "",
        "[camera]",
        'driver = "opencv"',
        f'left = "{peers_ports["left"]}"',
        f'right = "{peers_ports["right"]}"',
        'sync = "hardware"',  # the two image sequences advance in lockstep
        "read_timeout_s = 0.3",
        'calibration = "stereo.yaml"',
        "",
        "[arm]",
        'driver = "ros2"',
        'host = "127.0.0.1"',
        f"port = {peers_ports['bridge']}",
        "park_mm = [0.0, -5.0, 15.0]",
        "safe_z_mm = 14.0",
        "retract_speed_mm_s = 20.0",
        "max_speed_mm_s = 10.0",
        "pose_timeout_s = 1.0",
        "",
        "[spindle]",
        'driver = "serial"',
        f'port = "{peers_ports["spindle"]}"',
        "timeout_s = 0.1",
        "retries = 1",
        'speed = "S{rpm}\\\\n"',
        "rpm = 20000",
        "",
        "[supervisor]",
    ]
    for k, v in sup.items():
        lines.append(f"{k} = {v!r}".replace("'", '"'))
    return "\n".join(lines) + "\n"


@contextlib.contextmanager
def loopback_rig(
    folder: Path, arm: PeerArm | None = None, frames: int = 40, **supervisor: Any
) -> Iterator[Peers]:
    world = arm or PointArm()
    left, right = write_pairs(folder / "frames", board_views(Board(), frames))
    (folder / "stereo.yaml").write_text(CALIBRATION)
    with RdtServer(lambda: np.zeros(6)) as rdt, SpindlePty() as sp, RosbridgePeer(world) as br:
        ports = {"rdt": rdt.port, "bridge": br.port, "spindle": sp.path}
        ports |= {"left": left, "right": right}
        toml = folder / "rig.toml"
        toml.write_text(rig_text(ports, folder, supervisor))
        yield Peers(rdt, sp, br, world, toml, folder / "supervisor.jsonl")
