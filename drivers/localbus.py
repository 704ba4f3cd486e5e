"""A CAN bus between processes of one machine, with nothing in the kernel: Unix datagram sockets.

python-can's `virtual` bus delivers frames between connections of one process only,
and the controller's servo loop, the simulated drives and the operator's tools are
separate processes. `udp_multicast` would cross processes, but it needs a multicast
route on the loopback (which a stock `lo` does not have, and adding one takes root)
and the `msgpack` package; this bus needs neither.

Every connection to channel C listens on one Unix socket in C's directory (under
`$XDG_RUNTIME_DIR`, or the temporary directory, in a folder only its user may enter)
and connects to every socket already there: a full mesh of SOCK_SEQPACKET connections,
each frame one 16-byte packet (SocketCAN's `can_frame` layout) to every other
connection, as a CAN bus delivers every frame to every other node. `send_burst` sends
several frames as one packet of n x 16 bytes (one system call per peer instead of n: a
servo cycle's RPDOs and SYNC, the drives' TPDOs); the receiver hands them over one by
one, in order. The servo loop's cyclic phase skips python-can's `Message` on both sides:
`send_frames` sends frames already packed as `can_frame`s, and `read_frames` copies every
whole frame waiting into the caller's buffer, as they came, without a `Message` each. A
packet whose length is no multiple of 16, or too long for a burst, is
dropped and counted (`malformed`). Datagram sockets
would need no connections, but Linux queues at most `net.unix.max_dgram_qlen` (10)
datagrams per receiver: about one cycle of this machine's frames. Sending never waits:
a receiver whose queue is full loses the frame (a burst: all of its frames), as a CAN
controller whose receive FIFO overflows does, and the bus counts it (`overruns`). A peer that closed or died is
dropped; a socket file a killed process left behind is removed by the next to find it.
Frames of one sender arrive in order; there is no order across senders.

Registered as python-can interface `local` (see pyproject.toml):
`can.Bus(interface="local", channel="orthoglide")`.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import struct
import tempfile
import time
from pathlib import Path
from typing import Sequence

import can

logger = logging.getLogger(__name__)

FRAME = struct.Struct("<IB3x8s")        # SocketCAN's can_frame: id with flags, dlc, data
FRAME_BYTES = FRAME.size
MAX_BURST = 64                          # frames in one packet: a receiver's buffer holds any packet whole
MAX_PACKET = MAX_BURST * FRAME_BYTES
EFF, RTR, ERR = 0x80000000, 0x40000000, 0x20000000      # can_frame's flags in its id


def channel_directory(channel: str) -> Path:
    """Where the sockets of `channel` live: private to this user."""
    if not channel or "/" in channel or channel.startswith("."):
        raise can.CanInitializationError(f"local bus channel {channel!r}: a plain name is needed")
    root = Path(os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()) / f"orthoglide-can-{os.getuid()}"
    root.mkdir(mode=0o700, exist_ok=True)
    if root.stat().st_uid != os.getuid() or root.stat().st_mode & 0o077:
        raise can.CanInitializationError(f"local bus: {root} is not private to this user")
    directory = root / channel
    directory.mkdir(mode=0o700, exist_ok=True)
    return directory


def occupied(channel: str) -> bool:
    """Whether some connection listens on `channel` (drives, or another controller, already there)."""
    directory = channel_directory(channel)
    for name in os.listdir(directory):
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            probe.connect(str(directory / name))
            return True
        except (ConnectionRefusedError, FileNotFoundError):
            (directory / name).unlink(missing_ok=True)
        finally:
            probe.close()
    return False


class LocalBus(can.BusABC):
    """One connection to a local channel; every frame sent reaches every other connection."""

    _count = 0

    def __init__(self, channel: str = "orthoglide", **kwargs):
        self._channel = str(channel)
        self.channel_info = f"local {channel}"
        self._directory = channel_directory(self._channel)
        LocalBus._count += 1
        self._path = self._directory / f"{os.getpid()}.{LocalBus._count}"
        self._poll = select.epoll()                       # the listener (a peer waits to be taken) and the peers
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._peers: dict[int, socket.socket] = {}        # by file descriptor
        self._sending: tuple = ()                         # the peers' items, for `send`
        try:
            self._listener.bind(str(self._path))
            self._listener.listen(16)
            self._listener.setblocking(False)
            self._poll.register(self._listener, select.EPOLLIN)
            for name in sorted(os.listdir(self._directory)):
                if name != self._path.name:
                    self._connect(self._directory / name)
        except OSError as exc:
            self._close()
            raise can.CanInitializationError(f"local bus {channel}: {exc}") from None
        self.overruns = 0               # frames a full peer queue did not take
        self.malformed = 0              # packets received that were no whole number of frames, dropped
        self._ready: list[tuple[int, int]] = []     # (fd, events) that a poll found readable, not read since
        self._listening = self._listener.fileno()
        self._outbox = bytearray(MAX_BURST * FRAME_BYTES)               # the packet being sent
        self._packets = tuple(memoryview(self._outbox)[:n * FRAME_BYTES] for n in range(MAX_BURST + 1))
        self._inbox = bytearray(MAX_BURST * FRAME_BYTES)                # the packet being handed over
        self._next = self._end = 0      # the inbox's next frame and its end (bytes)
        super().__init__(channel=channel, **kwargs)

    def _connect(self, path: Path) -> None:
        peer = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            peer.connect(str(path))
        except (ConnectionRefusedError, FileNotFoundError):
            peer.close()                 # a peer that left without closing: remove what it left
            path.unlink(missing_ok=True)
            return
        self._add(peer)

    def _add(self, peer: socket.socket) -> None:
        peer.setblocking(False)
        self._peers[peer.fileno()] = peer
        self._peers_changed()
        self._poll.register(peer, select.EPOLLIN)

    def _peers_changed(self) -> None:
        self._sending = tuple(self._peers.items())       # `send` iterates a snapshot, no copy per frame

    def _drop(self, fd: int) -> None:
        peer = self._peers.pop(fd)
        self._peers_changed()
        self._poll.unregister(peer)
        peer.close()

    def fileno(self) -> int:
        return self._poll.fileno()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._pack(msg, 0)
        self._deliver(self._packets[1])

    def send_burst(self, messages: Sequence[can.Message], timeout: float | None = None) -> None:
        """Several frames, in order, as one packet to every peer (`MAX_BURST` frames a packet
        at most, more go in several): one system call per peer and packet instead of one per frame."""
        for first in range(0, len(messages), MAX_BURST):
            count = min(MAX_BURST, len(messages) - first)
            for n in range(count):
                self._pack(messages[first + n], n * FRAME_BYTES)
            self._deliver(self._packets[count])

    def send_frames(self, packet) -> None:
        """Frames already packed as `can_frame`s (a buffer of n x 16 bytes, n <= `MAX_BURST`),
        as one packet to every peer, as `send_burst` sends them: no `Message` to pack."""
        self._deliver(packet)

    def _pack(self, msg: can.Message, offset: int) -> None:
        cob = msg.arbitration_id | (EFF if msg.is_extended_id else 0) | (RTR if msg.is_remote_frame else 0) \
            | (ERR if msg.is_error_frame else 0)
        data = bytes(msg.data)
        if len(data) > 8:
            raise can.CanOperationError("local bus: CAN FD frames are not carried")
        FRAME.pack_into(self._outbox, offset, cob, len(data), data)

    def _deliver(self, packet) -> None:
        """One packet of frames to every peer, a peer that joined since included. The poll that
        finds who joined also finds who has frames waiting, which the next read then reads
        without a poll of its own (a frame that comes meanwhile is read by the read after)."""
        ready = self._poll.poll(0)
        if ready:
            for fd, _ in ready:
                if fd == self._listening:
                    self._accept()
                    ready = [entry for entry in ready if entry[0] != fd]
                    break
            self._ready = ready
        for fd, peer in self._sending:
            try:
                peer.send(packet)
            except BlockingIOError:
                self.overruns += len(packet) // FRAME_BYTES
            except OSError:              # the peer closed or died
                self._drop(fd)

    def _accept(self) -> None:
        """Take the connections of peers that joined since."""
        while True:
            try:
                peer, _ = self._listener.accept()
            except BlockingIOError:
                return
            self._add(peer)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self._next == self._end:   # the last packet handed over whole: read another
            if self._ready:
                self._next, self._end = 0, self._read(self._ready.pop()[0], self._inbox)
                continue
            left = -1 if deadline is None else max(0.0, deadline - time.monotonic())
            self._ready = self._poll.poll(left)
            if not self._ready:
                return None, False
        offset = self._next
        self._next += FRAME_BYTES
        return self._message(offset), False

    def read_frames(self, out) -> int:
        """Every whole frame waiting, in order, into `out` (a writable buffer of at least
        `MAX_PACKET` bytes) as `can_frame`s, without waiting and without a `Message` each:
        the number of frames. What does not fit stays for the next call; a frame `recv` has
        not handed over yet comes first. A sender's frames keep their order, as with `recv`."""
        out = memoryview(out).cast("B")
        at = 0
        if self._next < self._end:
            at = self._end - self._next
            out[:at] = self._inbox[self._next:self._end]
            self._next = self._end
        if not self._ready:
            self._ready = self._poll.poll(0)
        room = len(out) - MAX_PACKET
        while self._ready and at <= room:
            at += self._read(self._ready.pop()[0], out[at:])
            if not self._ready:          # a packet each, then again: whoever has more is readable still
                self._ready = self._poll.poll(0)
        return at // FRAME_BYTES

    def _read(self, fd: int, into) -> int:
        """One packet of `fd`'s into `into` if it has one: its length in bytes, 0 for none
        (or one dropped as malformed). What else it holds, the next poll finds."""
        if fd == self._listening:
            self._accept()
            self._ready += self._poll.poll(0)    # a peer that joined may have sent already
            return 0
        peer = self._peers.get(fd)
        if peer is None:
            return 0
        try:
            size = peer.recv_into(into, MAX_PACKET, socket.MSG_TRUNC)    # the packet's length, even if cut
        except BlockingIOError:
            return 0
        except OSError:
            size = 0
        if not size:                     # the peer closed its end
            self._drop(fd)
            return 0
        if size % FRAME_BYTES or size > MAX_PACKET:
            self.malformed += 1
            logger.debug("local bus %s: a packet of %d bytes dropped", self._channel, size)
            return 0
        return size

    def _message(self, offset: int) -> can.Message:
        cob, dlc, data = FRAME.unpack_from(self._inbox, offset)
        return can.Message(timestamp=time.time(), arbitration_id=cob & 0x1FFFFFFF, is_extended_id=bool(cob & EFF),
                           is_remote_frame=bool(cob & RTR), is_error_frame=bool(cob & ERR), dlc=dlc,
                           data=data[:dlc], channel=self._channel, is_rx=True, check=False)

    def shutdown(self) -> None:
        super().shutdown()
        self._close()

    def _close(self) -> None:
        for fd in tuple(self._peers):
            self._drop(fd)
        self._poll.close()
        self._listener.close()
        self._path.unlink(missing_ok=True)

    @staticmethod
    def _detect_available_configs() -> list[dict]:
        return []
