"""Which files of a folder were opened, from Linux's inotify (through libc, no package):
the loopback camera renders a frame when the one before it is read."""

from __future__ import annotations

import ctypes
import os
import select
import struct

IN_OPEN = 0x20
_EVENT = struct.Struct("iIII")


class Opened:
    def __init__(self, folder: str) -> None:
        self._libc = ctypes.CDLL("libc.so.6", use_errno=True)
        self._fd = self._libc.inotify_init1(os.O_NONBLOCK)
        if self._fd < 0 or self._libc.inotify_add_watch(self._fd, folder.encode(), IN_OPEN) < 0:
            raise OSError(ctypes.get_errno(), "inotify")

    def names(self, timeout_s: float) -> list[str]:
        """The names opened since the last call, waiting up to ``timeout_s`` for one."""
        if not select.select([self._fd], [], [], timeout_s)[0]:
            return []
        data = os.read(self._fd, 65536)
        out, i = [], 0
        while i + _EVENT.size <= len(data):
            _, _, _, n = _EVENT.unpack_from(data, i)
            name = data[i + _EVENT.size : i + _EVENT.size + n].split(b"\0", 1)[0]
            out.append(name.decode(errors="replace"))
            i += _EVENT.size + n
        return out

    def close(self) -> None:
        os.close(self._fd)
