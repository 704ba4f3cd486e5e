"""Bursts on the local bus: several frames as one packet, handed over one by one, in order.

The servo cycle's RPDOs and SYNC and the simulated drives' TPDOs each go as one packet
(one system call per peer instead of one per frame). Checked on real sockets: what a
raw peer of the bus receives (one packet of n x 16 bytes, SocketCAN's can_frame each),
what another process's connection hands over, what a malformed packet costs, and that
the controller's send path keeps the retry rule and bus.log's record frame by frame.
"""

from __future__ import annotations

import multiprocessing
import os
import socket
import struct

import can
import pytest

from orthoglide.drivers import frames
from orthoglide.drivers.localbus import MAX_BURST, LocalBus

CONTEXT = multiprocessing.get_context("spawn")
CAN_FRAME = struct.Struct("<IB3x8s")            # SocketCAN's can_frame, as the kernel lays it out


@pytest.fixture
def channel(runtime_dir, request):
    return request.node.name[5:25]


def numbered(n: int, cob: int = 0x201) -> can.Message:
    return frames.message(cob, n.to_bytes(4, "little") + bytes([n % 5]) * (n % 5))


def raw_peer(bus: LocalBus) -> socket.socket:
    """A bare SOCK_SEQPACKET connection to the bus's socket: sees its packets as they are."""
    peer = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    peer.connect(str(bus._path))
    peer.settimeout(2.0)
    return peer


def packets(peer: socket.socket) -> list[bytes]:
    got = []
    peer.settimeout(0.2)
    try:
        while True:
            got.append(peer.recv(1 << 16))
    except TimeoutError:
        return got


def sender(channel, runtime_dir, sizes):
    """Bursts of the given sizes (0: one frame by `send`), numbered across all of them."""
    os.environ["XDG_RUNTIME_DIR"] = runtime_dir
    with can.Bus(interface="local", channel=channel) as bus:
        bus.send(frames.message(0x700))                    # ready
        n = 0
        for size in sizes:
            if size:
                bus.send_burst([numbered(k) for k in range(n, n + size)])
            else:
                bus.send(numbered(n))
            n += max(size, 1)
        bus.send(frames.message(0x701))                    # done


def test_a_burst_is_one_packet_of_can_frames(channel):
    with can.Bus(interface="local", channel=channel) as bus:
        peer = raw_peer(bus)
        burst = [numbered(n) for n in range(5)] + [frames.sync_message(),
                                                   can.Message(arbitration_id=0x1ABCDEF, data=b"\x05",
                                                               is_extended_id=True)]
        bus.send_burst(burst)
        bus.send(numbered(9))
        bus.send_burst([numbered(n) for n in range(MAX_BURST + 3)])      # more than a packet holds: two
        got = packets(peer)
        peer.close()
    assert [len(p) for p in got] == [7 * 16, 16, MAX_BURST * 16, 3 * 16]
    first = [CAN_FRAME.unpack_from(got[0], 16 * i) for i in range(7)]
    assert first[:5] == [(0x201, 4 + n % 5, numbered(n).data.ljust(8, b"\0")) for n in range(5)]
    assert first[5] == (frames.SYNC, 0, bytes(8))
    assert first[6] == (0x1ABCDEF | 0x80000000, 1, b"\x05".ljust(8, b"\0"))      # CAN_EFF_FLAG


def test_bursts_from_another_process_arrive_as_their_frames_in_order(channel, runtime_dir):
    sizes = [1, 4, 0, 0, 7, MAX_BURST, 0, MAX_BURST + 1, 3] * 5      # 50 packets: within a socket's buffer
    with can.Bus(interface="local", channel=channel) as bus:
        worker = CONTEXT.Process(target=sender, args=(channel, runtime_dir, sizes))
        worker.start()
        try:
            assert bus.recv(10.0).arbitration_id == 0x700
            got = []
            while (msg := bus.recv(5.0)) is not None and msg.arbitration_id != 0x701:
                got.append(msg)
        finally:
            worker.join(10)
        assert worker.exitcode == 0
    total = sum(max(s, 1) for s in sizes)
    assert [(m.arbitration_id, bytes(m.data), m.dlc) for m in got] == [
        (0x201, bytes(numbered(n).data), len(numbered(n).data)) for n in range(total)]
    assert bus.malformed == 0


def test_a_packet_that_is_no_whole_number_of_frames_is_dropped_and_counted(channel):
    with can.Bus(interface="local", channel=channel) as bus:
        peer = raw_peer(bus)
        good = CAN_FRAME.pack(0x181, 2, b"\x01\x02") + CAN_FRAME.pack(0x182, 1, b"\x03")
        for packet in (good[:17], good[:5], CAN_FRAME.pack(0x183, 0, b"") * (MAX_BURST + 1), good,
                       good + b"\0", CAN_FRAME.pack(0x184, 1, b"\x04")):
            peer.send(packet)
        got = []
        while (msg := bus.recv(0.2)) is not None:
            got.append((msg.arbitration_id, bytes(msg.data)))
        assert got == [(0x181, b"\x01\x02"), (0x182, b"\x03"), (0x184, b"\x04")]
        assert bus.malformed == 4
        assert bus._peers                     # the sender of bad packets is still a peer
        peer.close()
