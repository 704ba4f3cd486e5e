"""The local bus carries CAN frames between connections and processes as a CAN bus would."""

from __future__ import annotations

import multiprocessing
import os
import signal
import socket
import tempfile

from pathlib import Path

import can
import pytest

from orthoglide.drivers import localbus

CONTEXT = multiprocessing.get_context("spawn")


@pytest.fixture
def channel(runtime_dir, request):
    return request.node.name[5:25]


def frame(cob, data=b"", **kw):
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False, **kw)


def drain(bus, timeout=0.2):
    got = []
    while (msg := bus.recv(timeout)) is not None:
        got.append(msg)
    return got


def test_every_frame_reaches_every_other_connection_in_order_and_not_its_sender(channel):
    buses = [can.Bus(interface="local", channel=channel) for _ in range(3)]
    try:
        for n in range(50):
            buses[0].send(frame(0x201, n.to_bytes(2, "little") + b"\x01\x02"))
        buses[2].send(frame(0x181, b"\xaa"))
        ext = can.Message(arbitration_id=0x1ABCDEF, data=b"\x05", is_extended_id=True)
        buses[1].send(ext)
        got0, got1, got2 = (drain(b) for b in buses)
        assert [(m.arbitration_id, bytes(m.data)) for m in got0] == [(0x181, b"\xaa"), (0x1ABCDEF, b"\x05")] \
            or [(m.arbitration_id, bytes(m.data)) for m in got0] == [(0x1ABCDEF, b"\x05"), (0x181, b"\xaa")]
        assert got0[[m.arbitration_id for m in got0].index(0x1ABCDEF)].is_extended_id
        for got in (got1, got2):
            firsts = [m for m in got if m.arbitration_id == 0x201]
            assert [int.from_bytes(m.data[:2], "little") for m in firsts] == list(range(50))
            assert all(m.dlc == 4 and bytes(m.data[2:]) == b"\x01\x02" for m in firsts)
        assert {m.arbitration_id for m in got1} == {0x201, 0x181}
        assert {m.arbitration_id for m in got2} == {0x201, 0x1ABCDEF}
    finally:
        for bus in buses:
            bus.shutdown()


def test_recv_with_timeout_zero_returns_at_once_and_a_remote_frame_keeps_its_flag(channel):
    a, b = (can.Bus(interface="local", channel=channel) for _ in range(2))
    try:
        assert b.recv(0) is None
        a.send(can.Message(arbitration_id=0x701, is_remote_frame=True, is_extended_id=False))
        msg = b.recv(1.0)
        assert msg.arbitration_id == 0x701 and msg.is_remote_frame and msg.is_rx
    finally:
        a.shutdown()
        b.shutdown()


def echo(channel, runtime_dir, count):
    os.environ["XDG_RUNTIME_DIR"] = runtime_dir
    with can.Bus(interface="local", channel=channel) as bus:
        bus.send(frame(0x700))                       # ready
        seen = 0
        while seen < count:
            msg = bus.recv(5.0)
            if msg is None:
                return
            if msg.arbitration_id == 0x201:
                seen += 1
                bus.send(frame(0x181, bytes(msg.data)))


def test_frames_cross_processes_both_ways(channel, runtime_dir):
    with can.Bus(interface="local", channel=channel) as bus:
        worker = CONTEXT.Process(target=echo, args=(channel, runtime_dir, 200))
        worker.start()
        try:
            assert bus.recv(10.0).arbitration_id == 0x700
            answers = []
            for n in range(200):
                bus.send(frame(0x201, n.to_bytes(4, "little")))
                answers.append(bus.recv(2.0))
            assert [int.from_bytes(m.data, "little") for m in answers] == list(range(200))
        finally:
            worker.join(5)
            assert worker.exitcode == 0


def sleeper(channel, runtime_dir):
    os.environ["XDG_RUNTIME_DIR"] = runtime_dir
    bus = can.Bus(interface="local", channel=channel)
    bus.send(frame(0x700))
    signal.pause()


def test_a_killed_peer_is_dropped_and_a_full_peer_costs_frames_not_time(channel, runtime_dir):
    with can.Bus(interface="local", channel=channel) as bus:
        worker = CONTEXT.Process(target=sleeper, args=(channel, runtime_dir))
        worker.start()
        assert bus.recv(10.0).arbitration_id == 0x700
        for n in range(20000):                      # nobody reads: its queue fills, sends never block
            bus.send(frame(0x201, bytes(8)))
        assert bus.overruns > 0
        overruns = bus.overruns
        worker.kill()
        worker.join()
        bus.send(frame(0x201, bytes(8)))            # the dead peer is noticed and dropped
        bus.send(frame(0x201, bytes(8)))
        assert bus.overruns == overruns
        assert bus._peers == {}
        with can.Bus(interface="local", channel=channel) as late:   # removes what the dead one left
            assert sorted(os.listdir(localbus.channel_directory(channel))) == sorted([bus._path.name,
                                                                                     late._path.name])


def test_a_socket_file_left_by_a_killed_process_is_removed_by_the_next_connection(channel):
    directory = localbus.channel_directory(channel)
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    stale.bind(str(directory / "99999.1"))
    stale.close()                                   # the file stays, nobody listens
    with can.Bus(interface="local", channel=channel) as bus:
        assert sorted(os.listdir(directory)) == [bus._path.name]


@pytest.mark.parametrize("name", ["", "a/b", "..", ".hidden"])
def test_a_channel_that_is_not_a_plain_name_is_refused(channel, name):
    with pytest.raises(can.CanInitializationError, match="plain name"):
        can.Bus(interface="local", channel=name)


def test_a_channel_folder_others_may_enter_is_refused(channel, runtime_dir):
    root = Path(runtime_dir) / f"orthoglide-can-{os.getuid()}"
    root.mkdir(mode=0o755)
    root.chmod(0o755)
    with pytest.raises(can.CanInitializationError, match="not private"):
        can.Bus(interface="local", channel=channel)
