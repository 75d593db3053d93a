"""A rosbridge server (the rosbridge v2 JSON protocol over a websocket) in front of an arm:
it publishes the tool pose and joint states to subscribers at ``rate_hz`` and hands every
target published on the target topic to the arm. ``drop_after`` closes the connection after
that many targets (a bridge that disconnects mid-path)."""

from __future__ import annotations

import asyncio
import json
import threading
from typing import Any, Protocol

import numpy as np
from websockets.asyncio.server import ServerConnection, serve

from biomill_hardware.real.ros2_arm import parse_pose, pose_message


class PeerArm(Protocol):
    def pose(self) -> tuple[np.ndarray, np.ndarray]: ...
    def command(self, xyz_mm: np.ndarray) -> None: ...


class PointArm:
    """A tool that reaches each target one period later, drill axis along -z of {R}."""

    def __init__(self, xyz_mm: tuple[float, float, float] = (0.0, 0.0, 10.0)) -> None:
        self.xyz = np.array(xyz_mm, dtype=np.float64)
        self.rot = np.diag([1.0, -1.0, -1.0])
        self.targets: list[np.ndarray] = []

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.xyz.copy(), self.rot

    def command(self, xyz_mm: np.ndarray) -> None:
        self.targets.append(xyz_mm)
        self.xyz = xyz_mm.copy()


class RosbridgePeer:
    def __init__(
        self,
        arm: PeerArm,
        rate_hz: float = 200.0,
        pose_topic: str = "/tool_pose",
        target_topic: str = "/target_pose",
    ) -> None:
        self.arm = arm
        self.period = 1.0 / rate_hz
        self.pose_topic, self.target_topic = pose_topic, target_topic
        self.drop_after: int | None = None
        self.silent = False
        self.received = 0
        self.ops: list[str] = []
        self.port = 0
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="rosbridge-peer", daemon=True)

    def __enter__(self) -> RosbridgePeer:
        self._thread.start()
        if not self._ready.wait(5.0):
            raise RuntimeError("rosbridge peer did not start")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self._main())
        pending = asyncio.all_tasks(self._loop)  # e.g. a probe's unfinished handshake
        for task in pending:
            task.cancel()
        self._loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
        self._loop.close()

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        # no keepalive pings: a loaded machine must not close the bridge for a late pong
        async with serve(self._client, "127.0.0.1", 0, ping_interval=None) as server:
            self.port = int(next(iter(server.sockets)).getsockname()[1])
            self._ready.set()
            await self._stop.wait()

    async def _client(self, ws: ServerConnection) -> None:
        subs: set[str] = set()
        pub = asyncio.create_task(self._publish(ws, subs))
        try:
            async for raw in ws:
                msg: dict[str, Any] = json.loads(raw)
                op = str(msg.get("op"))
                self.ops.append(op)
                if op == "subscribe":
                    subs.add(str(msg["topic"]))
                elif op == "unsubscribe":
                    subs.discard(str(msg["topic"]))
                elif op == "publish" and msg.get("topic") == self.target_topic:
                    got = parse_pose(msg["msg"])
                    if got is not None:
                        self.arm.command(got[0])
                    self.received += 1
                    if self.drop_after is not None and self.received >= self.drop_after:
                        await ws.close()
                        return
        finally:
            pub.cancel()

    async def _publish(self, ws: ServerConnection, subs: set[str]) -> None:
        tick = getattr(self.arm, "tick", None)  # a world that advances on the peer's clock
        while True:
            await asyncio.sleep(self.period)
            if tick is not None:
                tick()
            if self.silent:
                continue
            xyz, rot = self.arm.pose()
            if self.pose_topic in subs:
                msg = pose_message(xyz, rot, "base_link")
                await ws.send(json.dumps({"op": "publish", "topic": self.pose_topic, "msg": msg}))
            if "/joint_states" in subs:
                js = {"name": ["j1"], "position": [0.0], "velocity": [], "effort": []}
                await ws.send(json.dumps({"op": "publish", "topic": "/joint_states", "msg": js}))
