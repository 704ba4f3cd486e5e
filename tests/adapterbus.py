"""A python-can interface for the tests: the real virtual bus with a real adapter's manners.

`AdapterBus` is python-can's `VirtualBus` (frames really go to the other connections of
the channel: the simulated drives) with two things real adapters do injected:

  - one connection per channel, as PCAN-Basic allows: a second `can.Bus` on a channel
    already open raises `can.CanInitializationError`;
  - a full transmit queue: from the `refuse_from`-th frame sent, `send` raises
    `can.CanOperationError` with errno ENOBUFS, as python-can's SocketCAN interface does
    when the kernel's queue is full, for the next `refuse_count` frames or, with
    `refuse_for`, for that many seconds.

`register(monkeypatch)` makes it interface "adapter" for `can.Bus` and the machine file,
which passes `refuse_*` through `bus.options` like any interface's own arguments.
"""

from __future__ import annotations

import errno
import threading
import time

import can
import can.interfaces
import can.util
from can.interfaces.virtual import VirtualBus

_open: set[str] = set()
_lock = threading.Lock()


class AdapterBus(can.BusABC):
    def __init__(self, channel: str, refuse_from: int | None = None, refuse_count: int = 0,
                 refuse_for: float = 0.0, **kwargs):
        with _lock:
            if channel in _open:
                raise can.CanInitializationError(f"{channel}: the channel is in use by another connection")
            _open.add(channel)
        self.channel_name = channel
        self.bus = VirtualBus(channel=channel)
        self.channel_info = f"adapter {channel}"
        self.refuse_from, self.refuse_count, self.refuse_for = refuse_from, refuse_count, refuse_for
        self.sent = 0                   # frames the bus took
        self.refused = 0                # sends refused
        self._refusing_until = None
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._refuse():
            self.refused += 1
            raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
        self.bus.send(msg, timeout)
        self.sent += 1

    def _refuse(self) -> bool:
        if self.refuse_from is None or self.sent < self.refuse_from:
            return False
        if self.refuse_for:
            if self._refusing_until is None:
                self._refusing_until = time.monotonic() + self.refuse_for
            return time.monotonic() < self._refusing_until
        return self.refused < self.refuse_count

    def _recv_internal(self, timeout):
        return self.bus.recv(timeout), True

    def shutdown(self) -> None:
        super().shutdown()
        self.bus.shutdown()
        with _lock:
            _open.discard(self.channel_name)


def register(monkeypatch) -> None:
    """Interface "adapter" for can.Bus and the machine file, for one test."""
    monkeypatch.setitem(can.interfaces.BACKENDS, "adapter", (__name__, "AdapterBus"))
    valid = can.interfaces.VALID_INTERFACES | {"adapter"}
    monkeypatch.setattr(can.interfaces, "VALID_INTERFACES", valid)
    monkeypatch.setattr(can.util, "VALID_INTERFACES", valid)
