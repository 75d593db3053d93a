"""An ATI Net F/T's RDT side: answers a start request with 36-byte records at ``rate_hz``,
the wrench from ``source``; faults are injected by name (``inject``)."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from biomill_hardware.real.netft import (
    CMD_START_REALTIME,
    CMD_STOP,
    HEADER,
    REQUEST,
    STATUS_ERROR,
    RdtRecord,
    encode_record,
)

Source = Callable[[], "np.ndarray"]


class RdtServer:
    def __init__(
        self,
        source: Source | None = None,
        rate_hz: float = 1000.0,
        counts_per_force: float = 1_000_000.0,
        counts_per_torque: float = 1_000_000.0,
        torque_unit_nmm: float = 1000.0,
    ) -> None:
        self.source = source or (lambda: np.zeros(6))
        self.period = 1.0 / rate_hz
        self.cpf, self.cpt, self.tu = counts_per_force, counts_per_torque, torque_unit_nmm
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.001)
        self.port = int(self.sock.getsockname()[1])
        self.client: tuple[str, int] | None = None
        self.seq = 0
        self.faults: dict[str, int] = {}
        self.held: bytes | None = None
        self.last: bytes | None = None
        self.silent = False
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rdt-server", daemon=True)

    def __enter__(self) -> RdtServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()

    def inject(self, fault: str, n: int = 1) -> None:
        """``drop``, ``duplicate`` (the previous record again instead), ``truncate``, ``late``
        (sent after the next 3), ``nan``
        (an error status, as RDT's integer counts cannot carry a NaN), for the next n."""
        self.faults[fault] = self.faults.get(fault, 0) + n

    def _take(self, fault: str) -> bool:
        if self.faults.get(fault, 0) > 0:
            self.faults[fault] -= 1
            return True
        return False

    def _record(self) -> bytes:
        self.seq = (self.seq + 1) % (1 << 32)
        w = np.asarray(self.source(), dtype=np.float64)
        status = 0
        if self._take("nan") or not np.all(np.isfinite(w)):
            status, w = STATUS_ERROR, np.zeros(6)
        counts = np.r_[w[:3] * self.cpf, w[3:] / self.tu * self.cpt]
        c = tuple(int(max(-(2**31), min(2**31 - 1, round(v)))) for v in counts)
        return encode_record(RdtRecord(self.seq, self.seq, status, c))  # type: ignore[arg-type]

    def _run(self) -> None:
        next_t = time.monotonic()
        late_after = -1
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(64)
                if len(data) == REQUEST.size:
                    head, cmd, _ = REQUEST.unpack(data)
                    if head == HEADER and cmd == CMD_START_REALTIME:
                        self.client = addr
                    elif head == HEADER and cmd == CMD_STOP:
                        self.client = None
            except TimeoutError:
                pass
            except OSError:
                return
            now = time.monotonic()
            if self.client is None or now < next_t:
                continue
            next_t = max(next_t + self.period, now - self.period)
            if self.silent:
                continue
            pkt = self._record()
            if self._take("drop"):
                continue
            if self._take("late") and self.held is None:
                self.held, late_after = pkt, 3
                continue
            if self._take("truncate"):
                pkt = pkt[: len(pkt) // 2]
            if self._take("duplicate") and self.last is not None:
                pkt = self.last  # the previous record again, in place of this one
            self._send(pkt)
            self.last = pkt
            if self.held is not None:
                late_after -= 1
                if late_after <= 0:
                    self._send(self.held)
                    self.held = None

    def _send(self, pkt: bytes) -> None:
        if self.client is None:
            return
        try:
            self.sock.sendto(pkt, self.client)
            self.sent += 1
        except OSError:
            pass


def constant(
    force_n: tuple[float, float, float], torque_nmm: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> Source:
    w = np.r_[force_n, torque_nmm]
    return lambda: w
