"""The world and its peers in a process of their own, as a rig's devices are: the run's
Python threads then compete with nothing of the peers' for the interpreter lock."""

from __future__ import annotations

import multiprocessing as mp
import os
import re
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any


def _serve(conn: Connection, folder: str) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from loopback.inotify import Opened
    from loopback.rdt_server import RdtServer
    from loopback.rosbridge_peer import RosbridgePeer
    from loopback.spindle_pty import SpindlePty
    from loopback.world import World

    world = World(seed=0)
    world.go_home()
    frames = Path(folder) / "frames"
    frames.mkdir(parents=True)
    world.render_pair(frames, 0)
    _copy_pair(frames, 0)  # OpenCV reads a growing sequence only from two files on
    opened = Opened(str(frames))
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
                "left": str(frames / "left_%04d.png"),
                "right": str(frames / "right_%04d.png"),
                "calibration": str(world.calibration_file(Path(folder))),
                "park": [float(v) for v in world.park],
                "safe_z": float(world.park[2]) - 1.0,
            }
        )
        # The camera, for a driver that drops one buffered frame before each pair: reading
        # frame 2n (the dropped one) renders 2n + 1 from the world as it is then (here, in
        # the thread that owns the renderer); reading 2n + 1 copies it to 2n + 2, the next
        # pair's dropped frame, so each pair costs one render.
        while not conn.poll(0):
            for name in opened.names(0.01):
                m = re.fullmatch(r"left_(\d{4})\.png", name)
                if m is None:
                    continue
                k = int(m.group(1))
                if (frames / f"left_{k + 1:04d}.png").exists():
                    continue
                if k % 2 == 0:
                    world.render_pair(frames, k + 1)
                else:
                    _copy_pair(frames, k)
        conn.recv()  # stop
        conn.send({"spindle_running": spindle.running, "commands": spindle.commands})
    opened.close()


def _copy_pair(frames: Path, k: int) -> None:
    for side in ("right", "left"):
        tmp = frames / f".{side}.copy.png"
        shutil.copyfile(frames / f"{side}_{k:04d}.png", tmp)
        os.replace(tmp, frames / f"{side}_{k + 1:04d}.png")


@contextmanager
def world_peers(folder: Path) -> Iterator[tuple[dict[str, Any], Connection]]:
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_serve, args=(child, str(folder)), daemon=True)
    proc.start()
    try:
        if not parent.poll(120.0):
            raise RuntimeError("the world's peers did not start within 120 s")
        yield parent.recv(), parent
    finally:
        proc.join(timeout=10.0)
        if proc.is_alive():
            proc.kill()
