"""Bursts on the local bus: several frames as one packet, handed over one by one, in order.

The servo cycle's RPDOs and SYNC and the simulated drives' TPDOs each go as one packet
(one system call per peer instead of one per frame). Checked on real sockets: what a
raw peer of the bus receives (one packet of n x 16 bytes, SocketCAN's can_frame each),
what another process's connection hands over, what a malformed packet costs, and that
the controller's send path keeps the retry rule and bus.log a record of every frame; and that the
cyclic reader decodes a packet of mixed frames in order, without python-can messages.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import socket
import struct
import sys
import time

import can
import numpy as np
import pytest

from orthoglide.drivers import cia402 as ds
from orthoglide.drivers import frames
from orthoglide.drivers.drive import DriveGroup
from orthoglide.drivers.localbus import MAX_BURST, LocalBus
from orthoglide.servo.runlog import FRAME, CapturedBus, FrameReader
from orthoglide.servo.shared import Ring

CONTEXT = multiprocessing.get_context("spawn")
CAN_FRAME = struct.Struct("<IB3x8s")            # SocketCAN's can_frame, as the kernel lays it out
NODES = (1, 2, 3)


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


def group_on(bus, controller_node_id=None) -> DriveGroup:
    return DriveGroup(bus, NODES, cycle_time=0.001, heartbeat_period=0.05, following_error_windows=[1000] * 3,
                      controller_node_id=controller_node_id, controller_heartbeat_period=0.002)


def cycle_frames(targets, controlword=ds.CW_ENABLE_OPERATION):
    """A cycle's frames as can_frame fields (id, dlc, 8 bytes): RPDO1s (controlword, target), SYNC."""
    return [(frames.RPDO1 + n, 6, struct.pack("<Hi", controlword, t).ljust(8, b"\0"))
            for n, t in zip(NODES, targets)] + [(frames.SYNC, 0, bytes(8))]


def test_send_targets_sends_a_cycle_as_one_burst_with_the_heartbeat_when_due(channel):
    with can.Bus(interface="local", channel=channel) as bus:
        peer = raw_peer(bus)
        group = group_on(bus, controller_node_id=0x7F).open()
        with group.cyclic():
            packets(peer)                                  # whatever the heartbeat task sent before
            for cycle, targets in enumerate(([10, -20, 30], [11, -21, 31], [12, -22, 32])):
                group.send_targets(np.array(targets, np.int32), cycle=cycle)
            got = packets(peer)
        group.close()
        peer.close()
    beat = (frames.HEARTBEAT + 0x7F, 1, bytes([ds.NMT_OPERATIONAL]).ljust(8, b"\0"))
    assert [len(p) // 16 for p in got] == [5, 4, 5]         # a heartbeat every 2 cycles
    decoded = [[CAN_FRAME.unpack_from(p, 16 * i) for i in range(len(p) // 16)] for p in got]
    assert decoded == [cycle_frames([10, -20, 30]) + [beat], cycle_frames([11, -21, 31]),
                       cycle_frames([12, -22, 32]) + [beat]]


class RefusingLocalBus(LocalBus):
    """The local bus refusing its first `refusals` bursts, as a full transmit queue refuses frames."""

    def __init__(self, *args, refusals: int = 0, **kw):
        super().__init__(*args, **kw)
        self.refusals = refusals

    def send_frames(self, packet):          # the cycle's packed frames
        if self.refusals:
            self.refusals -= 1
            raise can.CanOperationError("Failed to transmit: No buffer space available")
        super().send_frames(packet)


def test_a_refused_burst_is_sent_again_whole_and_a_dead_one_raises(channel):
    receiver = can.Bus(interface="local", channel=channel)
    bus = RefusingLocalBus(channel, refusals=3)
    try:
        group = group_on(bus)
        group.send_targets(np.array([1, 2, 3], np.int32))
        assert group.send_retries == 3
        got = [(m.arbitration_id, bytes(m.data).ljust(8, b"\0")) for m in iter(lambda: receiver.recv(0.2), None)]
        assert got == [(cob, data) for cob, _, data in cycle_frames([1, 2, 3])]       # once each, in order
        bus.refusals = 10 ** 6
        with pytest.raises(can.CanOperationError):
            group.send_targets(np.array([1, 2, 3], np.int32))
    finally:
        bus.shutdown()
        receiver.shutdown()


def test_the_capture_forwards_bursts_records_each_frame_and_keeps_nothing_per_cycle(channel):
    ring = Ring(FRAME, 1 << 12)
    receiver = can.Bus(interface="local", channel=channel)
    bus = CapturedBus(can.Bus(interface="local", channel=channel), ring)
    virtual = CapturedBus(can.Bus(interface="virtual", channel=channel), Ring(FRAME, 16))
    try:
        assert not hasattr(virtual, "send_burst")           # frame by frame where the bus has no bursts
        peer = raw_peer(bus.bus)
        group = group_on(bus)
        group.send_targets(np.array([5, 6, 7], np.int32))
        assert [len(p) for p in packets(peer)] == [4 * 16]
        messages, lost = FrameReader(ring).take()
        assert lost == 0
        assert [(m.arbitration_id, bytes(m.data).ljust(8, b"\0"), m.is_rx) for m in messages] == [
            (cob, data, False) for cob, _, data in cycle_frames([5, 6, 7])]
        peer.close()
        receiver.shutdown()                                 # no receiver whose queue would grow
        targets = np.array([5, 6, 7], np.int32)
        for _ in range(1000):
            group.send_targets(targets)
        before = sys.getallocatedblocks()
        for _ in range(20_000):
            group.send_targets(targets)
        assert sys.getallocatedblocks() - before < 100      # nothing kept per cycle (20,000 sent)
    finally:
        bus.shutdown()
        virtual.shutdown()
        ring.close()
        virtual._frames.close()


def test_the_simulated_drives_answer_a_sync_with_one_burst_of_their_tpdos(channel):
    from orthoglide.drivers.sim_drive import SimulatedDrives

    with SimulatedDrives("local", channel, NODES) as sims, can.Bus(interface="local", channel=channel) as bus:
        peer = raw_peer(sims._bus)
        bus.send(frames.message(frames.NMT, bytes([ds.NMT_START, 0])))
        packets(peer)                                      # the NMT start, heartbeats
        for _ in range(3):
            bus.send(frames.sync_message())
        got = [p for p in packets(peer) if len(p) > 16 or CAN_FRAME.unpack(p)[0] & ~0x7F != frames.HEARTBEAT]
        peer.close()
    assert len(got) == 3                                   # one packet per SYNC
    for packet in got:
        cobs = [CAN_FRAME.unpack_from(packet, 16 * i)[0] for i in range(len(packet) // 16)]
        assert [c for c in cobs if c & ~0x7F == frames.TPDO1] == [frames.TPDO1 + n for n in NODES]


def tpdo(node: int, statusword: int, position: int) -> bytes:
    return CAN_FRAME.pack(frames.TPDO1 + node, 6, frames.encode_tpdo1(statusword, position))


def test_a_burst_of_mixed_frames_is_decoded_in_order_without_messages(channel):
    with can.Bus(interface="local", channel=channel) as bus:
        peer = raw_peer(bus)
        group = group_on(bus)
        group.faults.arm()
        group.reset_feedback()
        peer.send(tpdo(1, 0x1237, -5) + tpdo(2, 0x1237, 7)
                  + CAN_FRAME.pack(frames.TPDO1 + 3, 2, b"\x01\x02")                  # too short: malformed
                  + CAN_FRAME.pack(0x80000000 | frames.TPDO1 + 3, 6, bytes(6))        # extended id: not the drive's
                  + CAN_FRAME.pack(0x40000000 | frames.TPDO1 + 3, 6, bytes(6))        # remote frame: no data of it
                  + CAN_FRAME.pack(0x123, 8, bytes(8))                                # another node's: passes
                  + CAN_FRAME.pack(frames.HEARTBEAT + 2, 1, bytes([ds.NMT_PRE_OPERATIONAL]))
                  + tpdo(1, 0x1637, -6)                                               # the later one wins
                  + CAN_FRAME.pack(frames.EMCY + 3, 8, frames.encode_emcy(0x2310, 0x03)))
        peer.send(tpdo(3, 0x0237, 99))                                                # a second packet
        time.sleep(0.05)
        group.receive()
        peer.close()
    feedback = group.feedback
    assert feedback.received_cycle.tolist() == [1, 0, 0]
    assert feedback.statusword.tolist() == [0x1637, 0x1237, 0x0237]
    assert feedback.position_actual_value.tolist() == [-6, 7, 99]
    assert feedback.malformed == 1
    assert [(f.node_id, f.source, f.code, f.register) for f in group.faults.log] == [
        (2, 'nmt', ds.EMCY_COMMUNICATION, 0), (3, 'emcy', 0x2310, 0x03)]


def test_read_frames_hands_over_what_recv_left_first_and_drops_a_malformed_packet(channel):
    with can.Bus(interface="local", channel=channel) as bus:
        peer = raw_peer(bus)
        peer.send(tpdo(1, 1, 1) + tpdo(1, 2, 2) + tpdo(1, 3, 3))
        peer.send(tpdo(2, 4, 4)[:15])                                    # no whole frame
        peer.send(tpdo(2, 5, 5))
        time.sleep(0.05)
        assert bytes(bus.recv(1.0).data) == frames.encode_tpdo1(1, 1)   # one of three handed over by recv
        out = np.zeros((2 * MAX_BURST, 16), np.uint8)
        count = bus.read_frames(out)
        assert bus.read_frames(out) == 0                                 # nothing more, and no wait
        peer.close()
    got = [CAN_FRAME.unpack_from(out, 16 * i) for i in range(count)]
    assert [(cob, data[:6]) for cob, _, data in got] == [
        (frames.TPDO1 + 1, frames.encode_tpdo1(2, 2)), (frames.TPDO1 + 1, frames.encode_tpdo1(3, 3)),
        (frames.TPDO1 + 2, frames.encode_tpdo1(5, 5))]
    assert bus.malformed == 1


@contextlib.contextmanager
def captured_group(channel):
    """(ring, a raw peer, a drive group) on a captured local bus, all closed after."""
    ring = Ring(FRAME, 1 << 8)
    bus = CapturedBus(can.Bus(interface="local", channel=channel), ring)
    try:
        peer = raw_peer(bus.bus)
        try:
            yield ring, peer, group_on(bus)
        finally:
            peer.close()
    finally:
        bus.shutdown()
        ring.close()


def test_the_capture_records_a_received_burst_in_order_as_received(channel):
    with captured_group(channel) as (ring, peer, group):
        peer.send(tpdo(1, 0x1237, 5) + CAN_FRAME.pack(0x80001234, 2, b"\x0a\x0b") + tpdo(3, 0x1237, 6))
        time.sleep(0.05)
        group.receive()
        messages, lost = FrameReader(ring).take()
    assert lost == 0
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data), m.is_rx) for m in messages] == [
        (frames.TPDO1 + 1, False, frames.encode_tpdo1(0x1237, 5), True), (0x1234, True, b"\x0a\x0b", True),
        (frames.TPDO1 + 3, False, frames.encode_tpdo1(0x1237, 6), True)]
    assert group.feedback.position_actual_value.tolist() == [5, 0, 6]


def test_receiving_keeps_nothing_per_cycle(channel):
    with captured_group(channel) as (_, peer, group):
        packet = tpdo(1, 0x1237, 1) + tpdo(2, 0x1237, 2) + tpdo(3, 0x1237, 3)
        peer.send(packet)
        time.sleep(0.05)
        for _ in range(1000):
            peer.send(packet)
            group.receive()
        before = sys.getallocatedblocks()
        for _ in range(20_000):
            peer.send(packet)
            group.receive()
        assert sys.getallocatedblocks() - before < 100       # nothing kept per cycle (20,000 received)
        assert group.feedback.received_cycle.tolist() == [21_000] * 3              # from -1, 21,001 TPDOs each


def test_the_capture_records_packets_across_the_rings_end_in_order_and_each_once(channel):
    ring = Ring(FRAME, 5)                                   # packets of 4 and 3 frames wrap it in most cycles
    bus = CapturedBus(can.Bus(interface="local", channel=channel), ring)
    try:
        peer = raw_peer(bus.bus)
        group = group_on(bus)
        reader = FrameReader(ring)
        got = []
        for n in range(6):
            group.send_targets(np.array([n, -n, 2 * n], np.int32))
            assert len(peer.recv(1 << 16)) == 4 * 16
            peer.send(tpdo(1, 0x1237, n) + tpdo(2, 0x1237, -n) + tpdo(3, 0x1237, 2 * n))
            messages, lost = reader.take()
            time.sleep(0.02)
            group.receive()
            more, lost_after = reader.take()
            assert (lost, lost_after) == (0, 0)
            got += messages + more
        peer.close()
    finally:
        bus.shutdown()
        ring.close()
    expected = []
    for n in range(6):
        expected += [(cob, data, False) for cob, _, data in cycle_frames([n, -n, 2 * n])]
        expected += [(frames.TPDO1 + node, frames.encode_tpdo1(0x1237, p).ljust(8, b"\0"), True)
                     for node, p in zip(NODES, (n, -n, 2 * n))]
    assert [(m.arbitration_id, bytes(m.data).ljust(8, b"\0"), m.is_rx) for m in got] == expected
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps) and len(set(stamps)) == 12          # one stamp per packet, in order


class CountingOperator:
    """An operator nobody commands that notes the interpreter's allocated blocks at two cycles."""

    def __init__(self, operator, at):
        self.operator, self.at, self.cycle = operator, at, 0
        self.blocks = [0] * len(at)

    def step(self):
        self.cycle += 1
        if self.cycle in self.at:
            self.blocks[self.at.index(self.cycle)] = sys.getallocatedblocks()
        return self.operator.step()

    def __getattr__(self, name):
        return getattr(self.operator, name)


def test_the_servo_cycle_keeps_nothing_per_cycle(channel):
    from orthoglide.drivers.sim_drive import SimulatedDrivesProcess
    from orthoglide.servo.loop import AxisChecks, Outcome, ServoLoop, StopRequest
    from orthoglide.servo.operate import STATUS
    from orthoglide.servo.shared import Slot
    from orthoglide.servo.state import CycleRecords
    from orthoglide.config.machine import load_machine
    from orthoglide.data import shipped
    from orthoglide.servo.process import drive_group
    from servofeed import idle_operator, stop_here, whole_feed

    machine = load_machine(shipped("machine.yaml"))
    cycles = 6000
    ring, records, status = Ring(FRAME, 1 << 15), CycleRecords(cycles + 10), Slot(STATUS)
    with SimulatedDrivesProcess("local", channel, [d.node_id for d in machine.drives]):
        bus = CapturedBus(can.Bus(interface="local", channel=channel), ring)
        try:
            with drive_group(machine, bus) as group:            # the shipped machine's drives, heartbeats
                counts = group.bring_up()
                targets = (counts[None, :] + 100 * np.arange(cycles)[:, None]).astype(np.int32)
                checks = AxisChecks(("table", "slider_a", "slider_b"), np.full(3, 1e8), np.full(3, 0.002), 100)
                operator = CountingOperator(idle_operator(), [1000, cycles - 1])
                result = ServoLoop(group, whole_feed(targets), 0.001, checks, records, StopRequest(), stop_here,
                                   operator, status).run()
                group.bring_down()
        finally:
            bus.shutdown()
            ring.close()
            status.close()
            records.close()
    assert result.outcome is Outcome.COMPLETED, result.reason
    assert operator.blocks[1] - operator.blocks[0] < 100          # nothing kept per cycle (5,000 cycles)
