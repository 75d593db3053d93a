"""What every driver shares: the rig's clock, the tool's rotation, bounded waits."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from biomill_core.arrays import FloatArray
from biomill_core.errors import HardwareFault


class RigClock:
    """Seconds since the rig connected, from the host's monotonic clock."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0


def rotation_rpy_deg(rpy_deg: tuple[float, float, float]) -> FloatArray:
    """Roll, pitch, yaw (extrinsic x, y, z) in degrees as a rotation matrix."""
    out: FloatArray = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    return out


def wait_for(ready: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.002) -> None:
    """Poll ``ready`` until it holds; ``HardwareFault`` naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not ready():
        if time.monotonic() > deadline:
            raise HardwareFault(f"{what} within {timeout_s} s")
        time.sleep(poll_s)


def tcp_reachable(host: str, port: int, timeout_s: float) -> str | None:
    """None when something accepts a TCP connection at host:port, else why not."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError as exc:
        return f"nothing answers at {host}:{port} (tcp, within {timeout_s} s: {exc})"


def host_resolves(host: str) -> str | None:
    """None when ``host`` resolves to an address, else why not (UDP cannot be probed)."""
    try:
        socket.getaddrinfo(host, None)
        return None
    except OSError as exc:
        return f"host {host!r} does not resolve ({exc})"


def finite(values: FloatArray) -> bool:
    return bool(np.all(np.isfinite(values)))
