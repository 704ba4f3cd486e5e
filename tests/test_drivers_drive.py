"""The controller-side driver against three simulated drives: bring-up, cycles, faults, bring-down.

Real parts only, on python-can's virtual bus (a channel per test): `SimulatedDrives`,
a `DriveGroup` on the controller's own connection, and a capture connection that
records every frame, so the CiA 402 start-up sequence can be checked frame by frame.
"""

import time
import uuid
from dataclasses import dataclass

import can
import numpy as np
import pytest

from orthoglide.drivers import cia402 as ds
from orthoglide.drivers import frames
from orthoglide.drivers.drive import DriveError, DriveGroup, PeriodicFrame, csp_configuration, send_periodic
from orthoglide.drivers.feedback import Feedback
from orthoglide.drivers.sim_drive import SimulatedDrives
from orthoglide.servo.clock import CycleClock

NODES = (1, 2, 3)
POSITIONS = (1000, -2000, 3_000_000)
WINDOW = 20_000                 # counts, each drive's following error window
HEARTBEAT = 0.05                # s: lost after 0.15 s


@dataclass
class Machine:
    sims: SimulatedDrives
    group: DriveGroup
    bus: can.BusABC             # the controller's connection, shared with the group
    capture: can.BusABC

    def run(self, targets, cycles, start=0, period=0.001):
        """Cycles start .. start + cycles - 1 of `targets` as the servo loop sends them (in the
        group's cyclic phase, on the production cycle clock), reading the bus and polling faults
        each cycle."""
        group = self.group
        clock = CycleClock(period, capacity=cycles)
        with group.cyclic():
            clock.start()
            for k in range(start, start + cycles):
                clock.wait_next()
                group.send_targets(targets[k])
                group.receive()
                group.poll_faults(time.monotonic())
        return start + cycles - 1

    def settle(self, cycle, nodes=NODES, timeout=1.0):
        """Wait until the TPDOs of `cycle` from `nodes` are in."""
        slots = [NODES.index(n) for n in nodes]
        end = time.monotonic() + timeout
        while np.any(self.group.feedback.received_cycle[slots] < cycle) and time.monotonic() < end:
            time.sleep(0.001)

    def frames(self) -> list[tuple[int, bytes]]:
        seen = []
        while (msg := self.capture.recv(0.02)) is not None:
            seen.append((msg.arbitration_id, bytes(msg.data)))
        return seen


@pytest.fixture
def machine():
    channel = f"drive-{uuid.uuid4().hex}"
    capture = can.Bus(interface="virtual", channel=channel)
    sims = SimulatedDrives("virtual", channel, NODES, positions=POSITIONS).start()
    bus = can.Bus(interface="virtual", channel=channel)
    group = DriveGroup(bus, NODES, cycle_time=0.001, heartbeat_period=HEARTBEAT,
                       following_error_windows=[WINDOW] * 3, timeout=0.3, boot_timeout=0.3).open()
    yield Machine(sims, group, bus, capture)
    group.close()
    bus.shutdown()
    sims.stop()
    capture.shutdown()
    assert sims.failure is None


def ramp(start, cycles, slope):
    return np.asarray(start, np.int64)[None, :] + slope * np.arange(cycles)[:, None]


def sdo_downloads(seen, node):
    """(index, sub-index, value) of the expedited SDO downloads to a node, in order."""
    writes = []
    for cob_id, data in seen:
        if cob_id == frames.SDO_REQUEST + node and data[0] & 0xE0 == 0x20:
            size = 4 - (data[0] >> 2 & 3)
            writes.append((int.from_bytes(data[1:3], "little"), data[3],
                           int.from_bytes(data[4:4 + size], "little")))
    return writes


def position_of(seen, frame, after=0):
    return seen.index(frame, after)


def test_bring_up_cycles_and_bring_down_follow_the_cia402_start_up_sequence(machine):
    group = machine.group
    counts = group.bring_up()
    assert counts.tolist() == list(POSITIONS)
    targets = ramp(counts, 300, 50).astype(np.int32)
    last = machine.run(targets, 300)
    machine.settle(last)
    feedback = group.feedback
    assert feedback.received_cycle.tolist() == [last] * 3
    assert [ds.state_of(sw) for sw in feedback.statusword] == ['OPERATION ENABLED'] * 3
    lag = targets[-1] - feedback.position_actual_value            # one cycle late, then the servo lag
    assert np.all((lag > 50) & (lag < 200)), lag
    assert group.faults.poll(time.monotonic()) == 0
    group.bring_down()
    seen = machine.frames()

    for i, node in enumerate(NODES):
        reset = position_of(seen, (frames.NMT, bytes([0x82, node])))     # reset communication
        boot_up = position_of(seen, (frames.HEARTBEAT + node, b"\x00"), after=reset)
        start = position_of(seen, (frames.NMT, bytes([0x01, node])))
        pre_operational = position_of(seen, (frames.NMT, bytes([0x80, node])))
        assert reset < boot_up < start < pre_operational
        target = POSITIONS[i] & 0xFFFFFFFF
        assert sdo_downloads(seen, node) == [
            (0x1400, 1, 0x80000200 + node), (0x1400, 2, 1), (0x1600, 0, 0),          # RPDO1 remap
            (0x1600, 1, 0x60400010), (0x1600, 2, 0x607A0020), (0x1600, 0, 2), (0x1400, 1, 0x200 + node),
            (0x1800, 1, 0xC0000180 + node), (0x1800, 2, 1), (0x1A00, 0, 0),          # TPDO1 remap
            (0x1A00, 1, 0x60410010), (0x1A00, 2, 0x60640020), (0x1800, 3, 0), (0x1800, 5, 0),
            (0x1A00, 0, 2), (0x1800, 1, 0x40000180 + node),
            (0x60C2, 1, 1), (0x60C2, 2, 0xFD), (0x1006, 0, 1000), (0x6065, 0, WINDOW), (0x1017, 0, 50),
            (0x6060, 0, 8),
            (0x607A, 0, target),                                                       # hold the actual position
            (0x6040, 0, 0x06), (0x6040, 0, 0x07), (0x6040, 0, 0x0F),                   # to OPERATION ENABLED
            (0x6040, 0, 0x00)]                                                         # bring-down
        requests = [k for k, (cob_id, _) in enumerate(seen) if cob_id == frames.SDO_REQUEST + node]
        configured, enabling = requests[0], max(k for k in requests if k < start)
        assert boot_up < configured < enabling < start            # configured in pre-operational
        rpdos = [k for k, (cob_id, _) in enumerate(seen) if cob_id == frames.RPDO1 + node]
        assert len(rpdos) == 300 and start < rpdos[0] and rpdos[-1] < pre_operational
        assert seen[rpdos[0]][1] == frames.encode_rpdo1(0x0F, POSITIONS[i])
        assert sum(cob_id == frames.TPDO1 + node for cob_id, _ in seen) == 300
    assert sum(cob_id == frames.SYNC for cob_id, _ in seen) == 300
    assert {d.state for d in machine.sims.drives.values()} == {'SWITCH ON DISABLED'}
    assert {d.nmt_state for d in machine.sims.drives.values()} == {ds.NMT_PRE_OPERATIONAL}


def test_enable_resets_a_fault_whose_cause_is_gone(machine):
    counts = machine.group.bring_up()
    machine.sims.inject(2, 'drive_fault')
    machine.sims.recover(2)
    drive = machine.group.drives[1]
    assert drive.state() == 'FAULT'
    drive.enable(int(counts[1]))
    assert drive.state() == 'OPERATION ENABLED'
    assert [f.code for f in machine.group.faults.log] == [0x2310]     # not the error reset 0x0000


def test_bring_up_fails_naming_the_drive_and_its_state_when_a_fault_persists(machine):
    machine.sims.inject(3, 'drive_fault')
    with pytest.raises(DriveError) as failed:
        machine.group.bring_up()
    assert (failed.value.node_id, failed.value.state) == (3, 'FAULT')
    assert "drive 3 (FAULT)" in str(failed.value) and "0x2310" in str(failed.value)
    assert machine.group.drives[1].state() == 'SWITCH ON DISABLED'      # the others brought down
    assert machine.sims.drives[2].nmt_state == ds.NMT_PRE_OPERATIONAL   # (SDO answered: NMT done)


def test_bring_up_fails_naming_a_drive_that_never_boots(machine):
    machine.sims.inject(2, 'silent')
    with pytest.raises(DriveError, match="drive 2 .*boot-up"):
        machine.group.bring_up()


def test_quick_stop_then_bring_down(machine):
    machine.group.bring_up()
    machine.group.quick_stop()
    assert [d.state() for d in machine.group.drives] == ['QUICK STOP ACTIVE'] * 3
    machine.group.bring_down()
    assert [d.state() for d in machine.group.drives] == ['SWITCH ON DISABLED'] * 3


def test_injected_following_error_reaches_the_controller_as_emcy_0x8611(machine):
    group = machine.group
    counts = group.bring_up()
    machine.sims.inject(1, 'following_error')
    machine.run(ramp(counts, 60, 1000), 60)             # 20 cycles to leave the window
    time.sleep(0.02)
    assert group.faults.poll(time.monotonic()) >= 1
    first = group.faults.first
    assert (first.node_id, first.source, first.code) == (1, 'emcy', 0x8611)
    assert set(group.faults.first_by_node) == {1}
    assert group.feedback.statusword[0] & ds.SW_FAULT
    assert group.feedback.position_actual_value[0] == POSITIONS[0]   # it never moved


def test_injected_drive_fault_reaches_the_controller_as_its_emcy(machine):
    group = machine.group
    counts = group.bring_up()
    targets = ramp(counts, 100, 10)
    machine.run(targets, 50)
    assert group.faults.poll(time.monotonic()) == 0
    machine.sims.inject(2, 'drive_fault')
    last = machine.run(targets, 50, start=50)
    machine.settle(last)
    assert group.faults.poll(time.monotonic()) == 1
    assert (group.faults.first.node_id, group.faults.first.code, group.faults.first.register) == (2, 0x2310, 0x03)
    assert ds.state_of(int(group.feedback.statusword[1])) == 'FAULT'


def test_lost_heartbeat_is_a_fault_after_three_periods_while_pdos_continue(machine):
    group = machine.group
    counts = group.bring_up()
    machine.sims.inject(3, 'lost_heartbeat')
    lost = time.monotonic()                  # the last heartbeat came at most one period before
    last = machine.run(ramp(counts, 300, 10), 300)
    machine.settle(last)
    faults = [(f.node_id, f.source, f.code) for f in group.faults.log]
    assert faults == [(3, 'heartbeat', 0x8130)]
    # overdue three periods after the last heartbeat: 2 to 3 periods after the loss, plus a poll
    assert 2 * HEARTBEAT - 0.005 <= group.faults.log[0].time - lost <= 3 * HEARTBEAT + 0.1
    assert group.feedback.received_cycle.tolist() == [last] * 3


def test_silent_drive_stops_its_feedback_and_its_heartbeat(machine):
    group = machine.group
    counts = group.bring_up()
    targets = ramp(counts, 300, 10)
    machine.run(targets, 20)
    machine.settle(19)
    machine.sims.inject(1, 'silent')
    last = machine.run(targets, 280, start=20)
    machine.settle(last, nodes=(2, 3))
    received = group.feedback.received_cycle.tolist()
    assert received[0] <= 20 and received[1:] == [last, last]
    assert [(f.node_id, f.source) for f in group.faults.log] == [(1, 'heartbeat')]


def test_a_drive_leaving_nmt_operational_is_a_fault(machine):
    machine.group.bring_up()
    machine.bus.send(frames.message(frames.NMT, frames.encode_nmt(ds.NMT_ENTER_PRE_OPERATIONAL, 2)))
    end = time.monotonic() + 1.0
    while machine.group.faults.poll(time.monotonic()) == 0 and time.monotonic() < end:
        time.sleep(0.005)
    first = machine.group.faults.first
    assert (first.node_id, first.source, first.code) == (2, 'nmt', 0x8100)


def test_feedback_copies_each_tpdo_into_its_drives_slot_and_counts_the_syncs_answered():
    feedback = Feedback([5, 7])
    feedback.on_message_received(frames.message(frames.TPDO1 + 7, frames.encode_tpdo1(0x1237, -124)))
    feedback.on_message_received(frames.message(frames.TPDO1 + 7, frames.encode_tpdo1(0x1237, -123)))
    feedback.on_message_received(frames.message(frames.TPDO1 + 5, frames.encode_tpdo1(0x0240, 2**31 - 1)))
    feedback.on_message_received(frames.message(frames.TPDO1 + 6, frames.encode_tpdo1(1, 1)))   # not ours
    feedback.on_message_received(frames.message(frames.TPDO1 + 7, b"\x01\x02"))                # too short
    assert feedback.statusword.tolist() == [0x0240, 0x1237]
    assert feedback.position_actual_value.tolist() == [2**31 - 1, -123]
    assert feedback.received_cycle.tolist() == [0, 1]
    feedback.reset()
    assert feedback.received_cycle.tolist() == [-1, -1]
    assert feedback.malformed == 1


@pytest.mark.parametrize("cycle_time, heartbeat, window", [
    (0.00123456, 0.1, 1000), (0.001, 0.0, 1000), (0.001, 70.0, 1000), (0.001, 0.1, -1), (0.001, 0.1, 2**32)])
def test_csp_configuration_refuses_what_the_objects_cannot_carry(cycle_time, heartbeat, window):
    with pytest.raises(ValueError):
        csp_configuration(1, cycle_time, heartbeat, window)


def test_the_controllers_heartbeat_goes_on_through_frames_the_bus_refuses():
    """A transmit queue full for two beats: python-can's own periodic task would stop at the
    first (and the drives a consumer time later); ours logs it and beats on time."""
    import adapterbus
    channel = f"beats-{uuid.uuid4().hex[:8]}"
    sender = adapterbus.AdapterBus(channel, refuse_from=0, refuse_count=2)
    listener = can.Bus(interface="virtual", channel=channel)
    beat = can.Message(arbitration_id=frames.HEARTBEAT + 127, is_extended_id=False,
                       data=frames.encode_heartbeat(ds.NMT_OPERATIONAL))
    try:
        task = send_periodic(sender, beat, 0.01)
        try:
            time.sleep(0.2)
        finally:
            task.stop()
        received = []
        while (msg := listener.recv(0)) is not None:
            received.append(msg)
        assert isinstance(task, PeriodicFrame) and task.refused == 2
        assert 14 <= len(received) <= 20 and {m.arbitration_id for m in received} == {0x77F}
        assert listener.recv(0.05) is None               # stopped
    finally:
        sender.shutdown()
        listener.shutdown()
