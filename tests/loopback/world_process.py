"""The world and its peers in a process of their own, as a rig's devices are: the run's
Python threads then compete with nothing of the peers' for the interpreter lock."""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any


def _serve(conn: Connection, folder: str, frames: int) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from loopback.rdt_server import RdtServer
    from loopback.rosbridge_peer import RosbridgePeer
    from loopback.spindle_pty import SpindlePty
    from loopback.world import World

    world = World(seed=0)
    left, right, calibration = world.render_sequence(Path(folder) / "frames", frames)
    world.go_home()
    with (
        RdtServer(world.wrench) as rdt,
        SpindlePty(world.spindle) as spindle,
        RosbridgePeer(world, rate_hz=100.0) as bridge,
    ):
        conn.send(
            {
                "rdt_port": rdt.port,
                "bridge_port": bridge.port,
                "spindle": spindle.path,
                "left": left,
                "right": right,
                "calibration": str(calibration),
                "park": [float(v) for v in world.park],
                "safe_z": float(world.park[2]) - 1.0,
            }
        )
        conn.recv()  # stop
        conn.send({"spindle_running": spindle.running, "commands": spindle.commands})


@contextmanager
def world_peers(folder: Path, frames: int = 400) -> Iterator[tuple[dict[str, Any], Connection]]:
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_serve, args=(child, str(folder), frames), daemon=True)
    proc.start()
    try:
        if not parent.poll(120.0):
            raise RuntimeError("the world's peers did not start within 120 s")
        yield parent.recv(), parent
    finally:
        proc.join(timeout=10.0)
        if proc.is_alive():
            proc.kill()
