"""The simulated CiA 402 drive, seen from the bus: NMT, SDO, PDO checks, CSP, heartbeat, faults.

Every test runs real parts on python-can's virtual bus, on a channel of its own: the
simulated drives, a canopen client (SDO) and a capture connection that sees every frame.
"""

import math
import signal
import statistics
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field

import can
import canopen
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from orthoglide.drivers import EDS_PATH, frames
from orthoglide.drivers import cia402 as ds
from orthoglide.drivers.sim_drive import SimulatedDrives, serve

NODE = 1
START = 1000                 # counts, the drive's position at power-on
TAU = 0.002                  # s, servo time constant in these tests
LAG = 1 - math.exp(-0.001 / TAU)


@dataclass
class Rig:
    sims: SimulatedDrives
    capture: can.BusABC      # sees every frame on the channel
    bus: can.BusABC          # the test's own connection, for raw frames
    node: canopen.RemoteNode
    passed: list = field(default_factory=list)

    def send(self, cob_id, data=b""):
        self.bus.send(frames.message(cob_id, data))

    def expect(self, cob_id, timeout=1.0) -> can.Message:
        """The next frame with that COB-ID; the others on the way are kept in `passed`."""
        end = time.monotonic() + timeout
        while (msg := self.capture.recv(max(end - time.monotonic(), 0))) is not None:
            if msg.arbitration_id == cob_id:
                return msg
            self.passed.append(msg)
        raise AssertionError(f"no frame 0x{cob_id:03X} within {timeout} s")

    def emcys(self) -> list[tuple[int, int]]:
        """(code, register) of the EMCYs seen since the last drain."""
        while (msg := self.capture.recv(0.01)) is not None:
            self.passed.append(msg)
        return [frames.decode_emcy(bytes(m.data)) for m in self.passed
                if m.arbitration_id == frames.EMCY + NODE]

    def absent(self, cob_id, wait=0.05) -> bool:
        end = time.monotonic() + wait
        while (msg := self.capture.recv(max(end - time.monotonic(), 0))) is not None:
            if msg.arbitration_id == cob_id:
                return False
        return True

    def seen(self, wait=0.1) -> set[int]:
        """COB-IDs of the frames the capture sees within `wait` s."""
        end, ids = time.monotonic() + wait, set()
        while (msg := self.capture.recv(max(end - time.monotonic(), 0))) is not None:
            ids.add(msg.arbitration_id)
        return ids

    def drain(self):
        self.passed = []
        while self.capture.recv(0) is not None:
            pass

    def write(self, entry, value):
        variable = self.node.object_dictionary.get_variable(entry.index, entry.subindex)
        data = (variable.encode_raw(value) if variable is not None
                else value.to_bytes(entry.bits // 8, "little"))          # not in the EDS
        self.node.sdo.download(entry.index, entry.subindex, data)

    def read(self, entry):
        variable = self.node.object_dictionary.get_variable(entry.index, entry.subindex)
        return variable.decode_raw(self.node.sdo.upload(entry.index, entry.subindex))

    def nmt(self, command):
        self.send(frames.NMT, frames.encode_nmt(command, NODE))

    def reset(self):
        self.drain()
        self.nmt(ds.NMT_RESET_NODE)
        assert bytes(self.expect(frames.HEARTBEAT + NODE).data) == b"\x00"

    def enable(self):
        """CSP, NMT operational, OPERATION ENABLED holding START (all by SDO and NMT)."""
        self.write(ds.FOLLOWING_ERROR_WINDOW, ds.FOLLOWING_ERROR_WINDOW_OFF)
        self.write(ds.MODES_OF_OPERATION, ds.MODE_CYCLIC_SYNCHRONOUS_POSITION)
        self.write(ds.TARGET_POSITION, START)
        self.nmt(ds.NMT_START)
        for controlword in (ds.CW_SHUTDOWN, ds.CW_SWITCH_ON, ds.CW_ENABLE_OPERATION):
            self.write(ds.CONTROLWORD, controlword)
        assert ds.state_of(self.read(ds.STATUSWORD)) == 'OPERATION ENABLED'

    def cycle(self, target, controlword=ds.CW_ENABLE_OPERATION) -> tuple[int, int]:
        """RPDO1 then SYNC; the (statusword, position) of the TPDO1 that answers."""
        self.drain()
        self.send(frames.RPDO1 + NODE, frames.encode_rpdo1(controlword, target))
        self.send(frames.SYNC)
        return frames.decode_tpdo1(bytes(self.expect(frames.TPDO1 + NODE).data))


@pytest.fixture
def rig():
    channel = f"sim-{uuid.uuid4().hex}"
    capture = can.Bus(interface="virtual", channel=channel)
    sims = SimulatedDrives("virtual", channel, [NODE], positions=[START], time_constant=TAU).start()
    bus = can.Bus(interface="virtual", channel=channel)
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = 0.02            # so that stopping its notifier takes no second
    network.connect()
    node = network.add_node(NODE, str(EDS_PATH))
    yield Rig(sims, capture, bus, node)
    network.notifier.stop()
    bus.shutdown()
    sims.stop()
    capture.shutdown()
    assert sims.failure is None


# ---------------------------------------------------------------- NMT and heartbeat

def test_boots_to_pre_operational_with_a_boot_up_message(rig):
    assert bytes(rig.expect(frames.HEARTBEAT + NODE).data) == b"\x00"
    assert rig.sims.drives[NODE].nmt_state == ds.NMT_PRE_OPERATIONAL
    assert rig.read(ds.STATUSWORD) & 0x4F == 0x40                  # SWITCH ON DISABLED
    assert rig.read(ds.POSITION_ACTUAL_VALUE) == START


def test_reset_node_boots_again_back_to_eds_values_keeping_the_position(rig):
    rig.write(ds.PRODUCER_HEARTBEAT_TIME, 50)
    rig.write(ds.CONTROLWORD, ds.CW_SHUTDOWN)
    rig.reset()
    assert rig.read(ds.PRODUCER_HEARTBEAT_TIME) == 0
    assert ds.state_of(rig.read(ds.STATUSWORD)) == 'SWITCH ON DISABLED'
    assert rig.read(ds.POSITION_ACTUAL_VALUE) == START


def test_reset_communication_boots_again_keeping_the_cia402_state(rig):
    rig.write(ds.PRODUCER_HEARTBEAT_TIME, 50)
    rig.write(ds.CONTROLWORD, ds.CW_SHUTDOWN)
    rig.drain()
    rig.nmt(ds.NMT_RESET_COMMUNICATION)
    assert bytes(rig.expect(frames.HEARTBEAT + NODE).data) == b"\x00"
    assert rig.read(ds.PRODUCER_HEARTBEAT_TIME) == 0
    assert ds.state_of(rig.read(ds.STATUSWORD)) == 'READY TO SWITCH ON'


def test_heartbeat_comes_at_the_period_written_to_0x1017_and_tells_the_nmt_state(rig):
    rig.write(ds.PRODUCER_HEARTBEAT_TIME, 20)
    rig.drain()
    beats = [rig.expect(frames.HEARTBEAT + NODE) for _ in range(12)]
    assert {bytes(b.data) for b in beats} == {bytes([ds.NMT_PRE_OPERATIONAL])}
    intervals = [b.timestamp - a.timestamp for a, b in zip(beats, beats[1:])]
    assert statistics.median(intervals) == pytest.approx(0.020, abs=0.004)
    rig.nmt(ds.NMT_STOP)
    rig.drain()
    assert bytes(rig.expect(frames.HEARTBEAT + NODE).data) == bytes([ds.NMT_STOPPED])
    rig.nmt(ds.NMT_START)
    rig.drain()
    assert bytes(rig.expect(frames.HEARTBEAT + NODE).data) == bytes([ds.NMT_OPERATIONAL])


def test_heartbeat_off_by_default_and_when_0x1017_is_zero(rig):
    rig.drain()
    assert rig.absent(frames.HEARTBEAT + NODE, wait=0.15)
    rig.write(ds.PRODUCER_HEARTBEAT_TIME, 10)
    rig.expect(frames.HEARTBEAT + NODE)
    rig.write(ds.PRODUCER_HEARTBEAT_TIME, 0)
    rig.drain()
    assert rig.absent(frames.HEARTBEAT + NODE, wait=0.1)


def test_stopped_node_answers_no_sdo(rig):
    rig.nmt(ds.NMT_STOP)
    with pytest.raises(SdoCommunicationError):
        rig.read(ds.STATUSWORD)
    rig.nmt(ds.NMT_ENTER_PRE_OPERATIONAL)
    assert rig.read(ds.POSITION_ACTUAL_VALUE) == START


# ---------------------------------------------------------------- SDO and the PDO configuration

def test_sdo_reads_and_writes_of_the_mapped_objects(rig):
    assert rig.read(ds.DEVICE_TYPE) == 0x00020192
    rig.write(ds.TARGET_POSITION, -123456)
    assert rig.read(ds.TARGET_POSITION) == -123456
    rig.write(ds.MODES_OF_OPERATION, 8)
    assert rig.read(ds.MODES_OF_OPERATION_DISPLAY) == 8
    rig.write(ds.CONTROLWORD, ds.CW_SHUTDOWN)
    assert rig.read(ds.CONTROLWORD) == ds.CW_SHUTDOWN
    assert rig.read(ds.STATUSWORD) & 0x6F == 0x21                  # READY TO SWITCH ON
    assert rig.read(ds.POSITION_ACTUAL_VALUE) == START
    assert (rig.read(ds.ERROR_CODE), rig.read(ds.ERROR_REGISTER)) == (0, 0)


def test_accepts_its_default_mapping_written_the_cia301_way(rig):
    for entry, value in [
            (ds.TPDO1_COB_ID, 0xC0000181), (ds.TPDO1_TRANSMISSION_TYPE, 1), (ds.TPDO1_MAPPED_OBJECTS, 0),
            (ds.Entry(0x1A00, 1, 32), 0x60410010), (ds.Entry(0x1A00, 2, 32), 0x60640020),
            (ds.TPDO1_MAPPED_OBJECTS, 2), (ds.TPDO1_COB_ID, 0x40000181),
            (ds.RPDO1_COB_ID, 0x80000201), (ds.RPDO1_TRANSMISSION_TYPE, 1), (ds.RPDO1_MAPPED_OBJECTS, 0),
            (ds.Entry(0x1600, 1, 32), 0x60400010), (ds.Entry(0x1600, 2, 32), 0x607A0020),
            (ds.RPDO1_MAPPED_OBJECTS, 2), (ds.RPDO1_COB_ID, 0x00000201)]:
        rig.write(entry, value)
    rig.enable()
    assert rig.cycle(START + 7)[1] == START


DESTROY_TPDO = [(ds.TPDO1_COB_ID, 0x80000181)]
UNMAP_TPDO = DESTROY_TPDO + [(ds.TPDO1_MAPPED_OBJECTS, 0)]


@pytest.mark.parametrize("before, entry, value, abort", [
    ([], ds.Entry(0x1A00, 1, 32), 0x60410010, 0x08000022),              # PDO still valid
    (DESTROY_TPDO, ds.Entry(0x1A00, 1, 32), 0x60410010, 0x08000022),    # sub 0 not 0
    (UNMAP_TPDO, ds.Entry(0x1A00, 1, 32), 0x20000020, 0x06040041),      # an object it does not have
    (UNMAP_TPDO, ds.Entry(0x1A00, 2, 32), 0x60770010, 0x06040041),
    (UNMAP_TPDO, ds.Entry(0x1A00, 1, 32), 0x60640010, 0x06040041),      # with the wrong size
    (DESTROY_TPDO, ds.TPDO1_MAPPED_OBJECTS, 3, 0x06040042),             # more entries than it has
    ([], ds.TPDO1_TRANSMISSION_TYPE, 241, 0x06090030),                  # reserved types
    ([], ds.TPDO1_TRANSMISSION_TYPE, 251, 0x06090030),
    ([], ds.RPDO1_TRANSMISSION_TYPE, 245, 0x06090030),
    ([], ds.TPDO1_COB_ID, 0x00000190, 0x06090030),                      # another CAN-ID
    ([], ds.RPDO1_COB_ID, 0x20000201, 0x06090030),                      # 29-bit frame
    ([], ds.MODES_OF_OPERATION, 1, 0x06090030),                         # profile position
    ([], ds.INTERPOLATION_PERIOD_VALUE, 0, 0x06090030),
    ([], ds.Entry(0x1600, 3, 32), 0x60410010, 0x06090011),              # no such sub-index
    ([], ds.STATUSWORD, 0, 0x06010002),                                 # read-only
])
def test_refuses_with_the_cia301_abort_code_what_it_cannot_do(rig, before, entry, value, abort):
    for setup_entry, setup_value in before:
        rig.write(setup_entry, setup_value)
    with pytest.raises(SdoAbortedError) as refused:
        rig.write(entry, value)
    assert refused.value.code == abort


def test_a_refused_write_changes_nothing(rig):
    rig.write(ds.TPDO1_COB_ID, 0x80000181)
    with pytest.raises(SdoAbortedError):
        rig.write(ds.TPDO1_MAPPED_OBJECTS, 3)
    assert rig.read(ds.TPDO1_MAPPED_OBJECTS) == 2


# ---------------------------------------------------------------- the CiA 402 state machine by SDO

ROUTES = {                  # controlwords from SWITCH ON DISABLED to each state
    'SWITCH ON DISABLED': (),
    'READY TO SWITCH ON': (0x06,),
    'SWITCHED ON': (0x06, 0x07),
    'OPERATION ENABLED': (0x06, 0x07, 0x0F),
    'QUICK STOP ACTIVE': (0x06, 0x07, 0x0F, 0x02),
}
# (from, controlword, to, statusword & 0x6F the standard gives `to`)
TRANSITIONS = [
    ('SWITCH ON DISABLED', 0x06, 'READY TO SWITCH ON', 0x21),      # 2
    ('READY TO SWITCH ON', 0x07, 'SWITCHED ON', 0x23),             # 3
    ('READY TO SWITCH ON', 0x0F, 'OPERATION ENABLED', 0x27),       # 3 + 4
    ('SWITCHED ON', 0x0F, 'OPERATION ENABLED', 0x27),              # 4
    ('OPERATION ENABLED', 0x07, 'SWITCHED ON', 0x23),              # 5
    ('SWITCHED ON', 0x06, 'READY TO SWITCH ON', 0x21),             # 6
    ('READY TO SWITCH ON', 0x00, 'SWITCH ON DISABLED', 0x40),      # 7
    ('READY TO SWITCH ON', 0x02, 'SWITCH ON DISABLED', 0x40),      # 7
    ('OPERATION ENABLED', 0x06, 'READY TO SWITCH ON', 0x21),       # 8
    ('OPERATION ENABLED', 0x00, 'SWITCH ON DISABLED', 0x40),       # 9
    ('SWITCHED ON', 0x00, 'SWITCH ON DISABLED', 0x40),             # 10
    ('SWITCHED ON', 0x02, 'SWITCH ON DISABLED', 0x40),             # 10
    ('OPERATION ENABLED', 0x02, 'QUICK STOP ACTIVE', 0x07),        # 11
    ('QUICK STOP ACTIVE', 0x00, 'SWITCH ON DISABLED', 0x40),       # 12
    ('FAULT', 0x80, 'SWITCH ON DISABLED', 0x40),                   # 15
    ('QUICK STOP ACTIVE', 0x0F, 'OPERATION ENABLED', 0x27),        # 16
    # no transition: the state stays
    ('SWITCH ON DISABLED', 0x07, 'SWITCH ON DISABLED', 0x40),
    ('SWITCH ON DISABLED', 0x0F, 'SWITCH ON DISABLED', 0x40),
    ('READY TO SWITCH ON', 0x06, 'READY TO SWITCH ON', 0x21),
    ('QUICK STOP ACTIVE', 0x06, 'QUICK STOP ACTIVE', 0x07),
    ('QUICK STOP ACTIVE', 0x07, 'QUICK STOP ACTIVE', 0x07),
    ('FAULT', 0x0F, 'FAULT', 0x08),
    ('FAULT', 0x06, 'FAULT', 0x08),
]


def _go(rig, state):
    if state == 'FAULT':
        rig.sims.inject(NODE, 'drive_fault')
        rig.sims.recover(NODE)            # the cause is gone; the FAULT stays latched
    for controlword in ROUTES.get(state, ()):
        rig.write(ds.CONTROLWORD, controlword)
    assert ds.state_of(rig.read(ds.STATUSWORD)) == state


@pytest.mark.parametrize("frm, controlword, to, pattern", TRANSITIONS)
def test_state_machine_by_sdo_controlword_writes(rig, frm, controlword, to, pattern):
    rig.write(ds.CONTROLWORD, 0x00)
    _go(rig, frm)
    rig.write(ds.CONTROLWORD, controlword)
    statusword = rig.read(ds.STATUSWORD)
    assert statusword & (0x4F if pattern in (0x40, 0x08) else 0x6F) == pattern
    assert statusword & ds.SW_REMOTE


def test_fault_reset_needs_a_rising_edge_of_bit_7(rig):
    rig.sims.inject(NODE, 'drive_fault')
    rig.sims.recover(NODE)
    rig.write(ds.CONTROLWORD, 0x80)
    assert ds.state_of(rig.read(ds.STATUSWORD)) == 'SWITCH ON DISABLED'
    rig.sims.inject(NODE, 'drive_fault')
    rig.sims.recover(NODE)
    rig.write(ds.CONTROLWORD, 0x80)                                     # still high: no edge
    assert ds.state_of(rig.read(ds.STATUSWORD)) == 'FAULT'
    rig.write(ds.CONTROLWORD, 0x00)
    rig.write(ds.CONTROLWORD, 0x80)
    assert ds.state_of(rig.read(ds.STATUSWORD)) == 'SWITCH ON DISABLED'


# ---------------------------------------------------------------- PDO, SYNC and CSP

def test_tpdo_only_on_sync_and_only_in_nmt_operational(rig):
    rig.drain()
    rig.send(frames.SYNC)
    assert rig.absent(frames.TPDO1 + NODE)                              # pre-operational
    rig.nmt(ds.NMT_START)
    assert rig.absent(frames.TPDO1 + NODE)                              # no SYNC yet
    rig.send(frames.SYNC)
    statusword, position = frames.decode_tpdo1(bytes(rig.expect(frames.TPDO1 + NODE).data))
    assert (statusword & 0x4F, position) == (0x40, START)
    rig.nmt(ds.NMT_STOP)
    rig.drain()
    rig.send(frames.SYNC)
    assert rig.absent(frames.TPDO1 + NODE)


def test_rpdo_is_ignored_outside_nmt_operational(rig):
    rig.enable()
    rig.nmt(ds.NMT_ENTER_PRE_OPERATIONAL)
    rig.send(frames.RPDO1 + NODE, frames.encode_rpdo1(ds.CW_ENABLE_OPERATION, START + 5000))
    rig.nmt(ds.NMT_START)
    rig.send(frames.SYNC)
    rig.send(frames.SYNC)
    assert rig.read(ds.TARGET_POSITION) == START


def test_csp_follows_targets_one_cycle_late_through_a_first_order_lag(rig):
    rig.enable()
    assert rig.cycle(START) == (rig.read(ds.STATUSWORD), START)
    step = 10_000
    reported = [rig.cycle(START + step)[1] for _ in range(6)]
    model, expected = float(START), []
    for _ in range(6):                        # TPDO k reports before the move of cycle k
        expected.append(round(model))
        model += LAG * (START + step - model)
    assert reported == expected
    assert reported[0] == START and reported[1] == round(START + LAG * step)


def test_statusword_in_csp_says_the_drive_follows_the_target(rig):
    rig.enable()
    statusword, _ = rig.cycle(START)
    assert statusword & 0x6F == 0x27 and statusword & ds.SW_CSP_FOLLOWING


def test_controlword_in_the_rpdo_acts_on_sync(rig):
    rig.enable()
    statusword, _ = rig.cycle(START, controlword=ds.CW_SHUTDOWN)
    assert ds.state_of(statusword) == 'READY TO SWITCH ON'


def test_drive_side_following_error_faults_with_emcy_0x8611(rig):
    rig.enable()
    rig.write(ds.FOLLOWING_ERROR_WINDOW, 100)
    rig.cycle(START)
    rig.cycle(START + 1000)                   # the target is taken: the servo starts moving
    statusword, position = rig.cycle(START + 1000)
    assert ds.state_of(statusword) == 'FAULT' and statusword & ds.SW_CSP_FOLLOWING_ERROR
    assert rig.emcys() == [(0x8611, 0x21)]
    assert rig.read(ds.ERROR_CODE) == 0x8611
    assert position == round(START + LAG * 1000)


# ---------------------------------------------------------------- injected faults

def test_injected_following_error_stalls_the_servo_until_the_window_trips(rig):
    rig.enable()
    rig.write(ds.FOLLOWING_ERROR_WINDOW, 2000)
    rig.sims.inject(NODE, 'following_error')
    reports = [rig.cycle(START + 1000 * k) for k in range(1, 5)]
    assert {position for _, position in reports} == {START}
    assert [ds.state_of(statusword) for statusword, _ in reports] == ['OPERATION ENABLED'] * 3 + ['FAULT']
    assert rig.emcys() == [(0x8611, 0x21)]


def test_injected_drive_fault_persists_until_recovered(rig):
    rig.drain()
    rig.sims.inject(NODE, 'drive_fault')
    assert rig.emcys() == [(0x2310, 0x03)]
    rig.write(ds.CONTROLWORD, ds.CW_FAULT_RESET)
    assert ds.state_of(rig.read(ds.STATUSWORD)) == 'FAULT'             # the cause is still there
    assert rig.emcys() == [(0x2310, 0x03), (0x0000, 0x00), (0x2310, 0x03)]
    rig.sims.recover(NODE)
    rig.write(ds.CONTROLWORD, 0x00)
    rig.write(ds.CONTROLWORD, ds.CW_FAULT_RESET)
    assert ds.state_of(rig.read(ds.STATUSWORD)) == 'SWITCH ON DISABLED'
    assert (rig.read(ds.ERROR_CODE), rig.read(ds.ERROR_REGISTER)) == (0, 0)


def test_injected_lost_heartbeat_keeps_answering_pdos(rig):
    rig.write(ds.PRODUCER_HEARTBEAT_TIME, 10)
    rig.enable()
    rig.sims.inject(NODE, 'lost_heartbeat')
    rig.drain()
    assert rig.absent(frames.HEARTBEAT + NODE, wait=0.1)
    assert rig.cycle(START)[1] == START


def test_injected_silence_answers_nothing(rig):
    rig.write(ds.PRODUCER_HEARTBEAT_TIME, 10)
    rig.enable()
    rig.sims.inject(NODE, 'silent')
    rig.drain()
    rig.send(frames.SYNC)
    rig.nmt(ds.NMT_RESET_NODE)
    with pytest.raises(SdoCommunicationError):
        rig.read(ds.STATUSWORD)
    assert rig.seen() & {frames.TPDO1 + NODE, frames.HEARTBEAT + NODE, frames.SDO_RESPONSE + NODE} == set()


# ---------------------------------------------------------------- as a process

def test_serve_runs_until_sigterm_and_exits_0():
    code = ("import logging, sys; logging.basicConfig(level=logging.INFO);"
            "from orthoglide.drivers.sim_drive import serve; sys.exit(serve('virtual', 'serve-test', [1, 2, 3]))")
    process = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    watchdog = threading.Timer(10, process.kill)
    watchdog.start()
    try:
        for line in process.stderr:
            if "simulated drives" in line:
                break
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=5) == 0
    finally:
        watchdog.cancel()
        process.kill()


def test_serve_exits_1_when_the_bus_cannot_be_opened():
    assert serve("socketcan", "no-such-can-interface", [1]) == 1
