"""Simulated CiA 402 servo drives: CANopen nodes on a python-can bus, like real ones.

This module owns the simulation of the drive, so that the controller, its tests and a
person without hardware can run the whole CSP job against nodes that the controller
cannot tell from real drives: it reaches them through the same bus, node ids, EDS,
NMT, SDO, PDO, heartbeat and EMCY as it would a servo on the machine.

Each node is built from an EDS or DCF (the project's own by default, or any vendor's,
read by `eds.load`) and behaves as that drive does out of the box:
  - its object dictionary, served by python-canopen's `LocalNode` SDO server (expedited
    and segmented transfers): objects the file lacks do not exist (SDO abort 0x06020000);
    the live objects (statusword, position actual value, ...) are read from the simulation;
  - NMT: reset node / reset communication (boot-up frame 0x700+n with 0x00, then
    PRE-OPERATIONAL; reset communication restores 0x1000..0x1FFF, the PDOs included, to
    the file's values), start, stop, enter pre-operational; heartbeat produced at the
    period written to 0x1017;
  - every PDO the file has, with the file's COB-IDs, transmission types and mappings:
    the default PDOs are active until disabled. RPDOs are decoded with their mapping and
    act on the next SYNC (synchronous types) or at once (254, 255); TPDOs of types 0..240
    go out on every n-th SYNC in NMT OPERATIONAL. Remapping follows CiA 301 7.5.2.36
    (PDO invalid, count 0, entries, count, valid), and what no PDO can carry (an object
    the file lacks, more than 64 bits, a type of 241..251, a 29-bit COB-ID, another
    CAN-ID while valid) is refused with the CiA 301 SDO abort code;
  - the CiA 402 state machine of `cia402.TRANSITIONS`, driven by controlword writes by
    SDO (at once) and by RPDO (on the next SYNC), in the modes 0x6502 lists; modes of
    operation display (0x6061) follows 0x6060 after `mode_switch_delay`;
  - CSP: on each SYNC, in NMT OPERATIONAL and OPERATION ENABLED, the last target
    received becomes the position demand; the servo is one cycle of transport delay and
    a first-order lag (time constant `time_constant`, cycle from 0x60C2) in counts;
  - a drive-side following error check (|demand - actual| > 0x6065) -> FAULT + EMCY;
  - a heartbeat consumer (0x1016): once a consumed node's first heartbeat has come, a
    heartbeat overdue by its consumer time is EMCY 0x8130, the reaction of 0x6007 (fault
    by default: the drive leaves OPERATION ENABLED) and the NMT state of 0x1029;
  - homing mode (6) for the methods of `cia402.HOMING_METHODS`: a rising edge of
    controlword bit 4 in OPERATION ENABLED starts it, 0 halts it; the drive moves at the
    speeds of 0x6099 (in time, not on SYNC) to the home switch's edge (`home_switch`, a
    position in the counts of power-on), the index pulse (every `index_pitch` counts of
    power-on) or nowhere (35, 37), and there its position actual value becomes the home
    offset (0x607C); statusword bits 10, 12 and 13 say how it went. The drive is then
    referenced until power-on or reset node (an incremental encoder's reference);
  - optionally, a FAULT at power-on (`power_on_fault`, an EMCY code), reset by a fault reset.

Faults can be injected (`SimulatedDrives.inject`) until `recover`: 'following_error'
(the servo stalls: the actual position stops moving), 'drive_fault' (FAULT at once with
EMCY 0x2310, and again after each fault reset or reset node while the cause persists),
'lost_heartbeat' (no more heartbeats, PDOs still answered), 'silent' (answers nothing),
'lost_emcy' (its EMCY frames never reach the bus, as when one is lost or 0x1014 is off:
the controller must find a fault from the statusword alone),
'disabled' (SWITCH ON DISABLED at once, without a fault, as a drive's local disable or
safe torque off input does: statusword 0x0240), 'warning' (statusword bit 7 set).

What the simulation leaves out: bus timing (frames take no time, as on python-can's
virtual bus, which does not implement rate limiting or ID arbitration); time between
SYNCs (the servo moves only on SYNC); quick stop option codes other than 2 and 6 (the
ramp at 0x6085 from the last cycle's velocity, then SWITCH ON DISABLED or QUICK STOP
ACTIVE: any other code stops at once and stays); the fault reaction time (FAULT
REACTION ACTIVE is passed through at once) and any brake; the following error time out
(0x6066: the first cycle over the window faults); reactions to leaving NMT OPERATIONAL
(the 402 state is kept); RTR and event-driven TPDOs (types 254 and 255 send nothing,
inhibit time and event timer are stored only), the homing moves' acceleration (0x609A
only sets how far the drive overshoots a switch edge it must come back to) and any hard
stop at the ends of the travel (homing runs until it finds what it looks for), type 0 TPDOs (sent on every SYNC), RPDO
objects other than the controlword and the target position (ignored), SDO block transfer
(canopen's server has none), LSS, the SYNC counter, 0x1006 (stored only), EMCY inhibit
time and non-volatile storage. Positions survive a reset, like an absolute encoder's.

All nodes share one bus connection and one thread, so that three drives and the
controller keep up with a 1 kHz cycle in one Python process. `serve` runs them as a
process until SIGINT or SIGTERM.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import signal
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

import can
import canopen
from canopen.sdo import SdoAbortedError

from . import EDS_PATH
from . import cia402 as ds
from . import eds
from . import frames
from .lifetime import die_with
from .pdo import PdoLayout, PdoLayoutError

logger = logging.getLogger(__name__)

FAULTS = ('following_error', 'drive_fault', 'lost_heartbeat', 'silent', 'lost_emcy', 'disabled', 'warning')
INJECTED_FAULT_CODE = ds.EMCY_CONTINUOUS_OVERCURRENT     # the EMCY of 'drive_fault'
_POWERED = ('SWITCHED ON', 'OPERATION ENABLED', 'QUICK STOP ACTIVE')
_IDLE_WAIT = 0.02     # s: longest the serving thread blocks, so that stop() is prompt
_HOMING_TICK = 0.002  # s: how often a homing drive's position moves on
_EXTENDED_FRAME = 1 << 29          # PDO COB-ID bit 29: a 29-bit identifier
_CAN_ID = 0x7FF
DEFAULT_INDEX_PITCH = 1_000_000    # counts between two index pulses of a simulated encoder


class _Pdo:
    """A simulated node's state of one PDO, as its communication and mapping parameters say."""

    def __init__(self, pdo: eds.Pdo, node_id: int):
        self.pdo = pdo
        self.message = frames.message(0, b"")
        self.node_id = node_id

    def load(self, drive: SimulatedDrive) -> None:
        """Read the parameters (stored, else the file's) into the simulation's state."""
        cob_id = drive._value(self.pdo.entry(ds.PDO_COB_ID, 32), ds.PDO_INVALID)
        self.valid = not cob_id & ds.PDO_INVALID
        self.cob_id = cob_id & _CAN_ID
        self.transmission_type = drive._value(self.pdo.entry(ds.PDO_TRANSMISSION_TYPE, 8),
                                              ds.TRANSMISSION_EVENT_PROFILE)
        self.count = drive._value(ds.Entry(self.pdo.mapping, 0, 8), 0)
        self.mapping = [ds.Entry.of_mapping(drive._value(ds.Entry(self.pdo.mapping, n, 32), 0))
                        for n in range(1, self._subs(drive) + 1)]
        self.syncs = 0
        self._relayout(drive)

    def _subs(self, drive: SimulatedDrive) -> int:
        mapping = drive.node.object_dictionary.get(self.pdo.mapping)
        return 0 if mapping is None else max(mapping.subindices)

    def _relayout(self, drive: SimulatedDrive) -> None:
        try:
            self.layout = PdoLayout.of(drive.node.object_dictionary, self.mapping[:self.count])
        except PdoLayoutError:            # the file's own default cannot be sent: the PDO is dead
            self.layout = None
        self.struct = None if self.layout is None else self.layout.struct
        self.message.arbitration_id = self.cob_id

    @property
    def active(self) -> bool:
        return self.valid and self.layout is not None and self.count > 0

    def write_communication(self, drive: SimulatedDrive, subindex: int, value: int) -> None:
        if subindex == ds.PDO_COB_ID:
            if value & _EXTENDED_FRAME or (self.valid and not value & ds.PDO_INVALID
                                           and value & _CAN_ID != self.cob_id):
                raise SdoAbortedError(ds.ABORT_VALUE_RANGE)
            self.valid = not value & ds.PDO_INVALID
            self.cob_id = value & _CAN_ID
            self.message.arbitration_id = self.cob_id
        elif subindex == ds.PDO_TRANSMISSION_TYPE:
            if ds.TRANSMISSION_SYNC_MAX < value < ds.TRANSMISSION_EVENT_MANUFACTURER:
                raise SdoAbortedError(ds.ABORT_VALUE_RANGE)
            self.transmission_type = value
            self.syncs = 0
        elif subindex == ds.PDO_INHIBIT_TIME and self.valid:
            raise SdoAbortedError(ds.ABORT_DEVICE_STATE)     # CiA 301: only while invalid
        drive._pdos_changed()

    def write_mapping(self, drive: SimulatedDrive, subindex: int, value: int) -> None:
        """CiA 301 7.5.2.36: change a mapping only with the PDO invalid and sub 0 at 0."""
        if self.valid:
            raise SdoAbortedError(ds.ABORT_DEVICE_STATE)
        od = drive.node.object_dictionary
        try:
            if subindex == 0:
                if value > len(self.mapping):
                    raise SdoAbortedError(ds.ABORT_PDO_LENGTH)
                PdoLayout.of(od, self.mapping[:value])
                self.count = value
                self._relayout(drive)
            elif self.count != 0:
                raise SdoAbortedError(ds.ABORT_DEVICE_STATE)
            else:
                entry = ds.Entry.of_mapping(value)
                PdoLayout.of(od, [entry])
                self.mapping[subindex - 1] = entry
        except PdoLayoutError as exc:
            raise SdoAbortedError(exc.abort) from None
        drive._pdos_changed()


class SimulatedDrive:
    """One simulated node: object dictionary, NMT, CiA 402 state machine and servo.

    Built and run by `SimulatedDrives`; every method runs under its lock. Attributes
    are the simulation's state, for tests to look at.
    """

    def __init__(self, network: canopen.Network, node_id: int, eds_path: str | Path,
                 position: int, time_constant: float, mode_switch_delay: float = 0.0,
                 home_switch: int | None = None, index_pitch: int | None = None):
        self.id = node_id
        self.home_switch = home_switch         # counts of power-on: the home switch's edge
        self.index_pitch = index_pitch         # counts between index pulses (one at 0 of power-on)
        self.shift = 0.0                       # counts: position actual value - counts of power-on
        self.node = network.create_node(node_id, eds.load(eds_path, node_id))
        # The simulation produces the heartbeat itself (see SimulatedDrives); canopen's
        # NmtSlave would start a second producer, in a thread of its own, on 0x1017 writes.
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.send = network.bus.send
        self.time_constant = time_constant
        self.mode_switch_delay = mode_switch_delay
        self.position = float(position)       # counts, the servo's output
        self.sampled = round(self.position)    # counts, the position of the last SYNC
        self.velocity = 0.0                    # counts/s, of the last cycle moved
        self.faults: set[str] = set()          # injected, see FAULTS
        od = self.node.object_dictionary
        self.pdos = tuple(_Pdo(p, node_id) for p in eds.pdos(od))
        self._pdo_parameters = {}
        for pdo in self.pdos:
            self._pdo_parameters[pdo.pdo.communication] = pdo.write_communication
            self._pdo_parameters[pdo.pdo.mapping] = pdo.write_mapping
        modes = self._value(ds.SUPPORTED_DRIVE_MODES, 1 << ds.MODE_CYCLIC_SYNCHRONOUS_POSITION - 1)
        self.supported_modes = {m for m in range(1, 33) if modes >> (m - 1) & 1}
        self._pending: dict[tuple[int, int], int] = {}   # RPDO writes to act on at the next SYNC
        self._heartbeat = frames.message(frames.HEARTBEAT + node_id, b"\x00")
        self._reset(application=True)                         # power-on

    # ------------------------------------------------------------ NMT and heartbeat
    def boot(self, application: bool = True) -> None:
        """Reset node (application) or reset communication, boot-up, PRE-OPERATIONAL."""
        self._reset(application)
        if 'silent' not in self.faults:
            self.send(frames.message(frames.HEARTBEAT + self.id,
                                     frames.encode_heartbeat(ds.NMT_INITIALISING)))
        self.nmt_state = ds.NMT_PRE_OPERATIONAL
        self._heartbeat.data = frames.encode_heartbeat(self.nmt_state)
        self._persisting_fault()

    def on_nmt(self, command: int) -> None:
        state = ds.NMT_TRANSITIONS.get(command)
        if state is None or 'silent' in self.faults:
            return
        if state == ds.NMT_INITIALISING:
            self.boot(application=command == ds.NMT_RESET_NODE)
        else:
            self._nmt(state)

    def _nmt(self, state: int) -> None:
        self.nmt_state = state
        self._heartbeat.data = frames.encode_heartbeat(state)

    def beat(self, now: float) -> None:
        """Send the heartbeat due at self.next_heartbeat and schedule the next."""
        if not self.faults & {'lost_heartbeat', 'silent'}:
            self.send(self._heartbeat)
        self.next_heartbeat += self.heartbeat_period
        if self.next_heartbeat <= now:               # fell behind: keep the period, not the phase
            self.next_heartbeat = now + self.heartbeat_period

    def on_heartbeat_of(self, node_id: int, now: float) -> None:
        """A heartbeat of another node: feeds its consumer, if this drive consumes it."""
        consumer = self.consumers.get(node_id)
        if consumer is not None:
            consumer[1] = now + consumer[0]
            self.next_deadline = min(d for _, d in self.consumers.values())

    def check_consumers(self, now: float) -> None:
        """Act on every consumed heartbeat overdue (once per loss)."""
        for node_id, consumer in self.consumers.items():
            if now > consumer[1]:
                consumer[1] = math.inf
                self._heartbeat_lost(node_id)
        self.next_deadline = min((d for _, d in self.consumers.values()), default=math.inf)

    def _heartbeat_lost(self, node_id: int) -> None:
        logger.warning("drive %d: heartbeat of node %d lost (%s)", self.id, node_id, self.state)
        reaction = self._value(ds.ABORT_CONNECTION_OPTION, ds.ABORT_CONNECTION_FAULT)
        if reaction == ds.ABORT_CONNECTION_FAULT:
            self.fault(ds.EMCY_HEARTBEAT)
        else:
            self._emcy(ds.EMCY_HEARTBEAT)
            if reaction == ds.ABORT_CONNECTION_DISABLE_VOLTAGE and self.state in _POWERED:
                self._enter('SWITCH ON DISABLED')
            elif reaction == ds.ABORT_CONNECTION_QUICK_STOP and self.state == 'OPERATION ENABLED':
                self._enter('QUICK STOP ACTIVE')
        behaviour = self._value(ds.ERROR_BEHAVIOUR, ds.ERROR_BEHAVIOUR_PRE_OPERATIONAL)
        if behaviour == ds.ERROR_BEHAVIOUR_PRE_OPERATIONAL and self.nmt_state == ds.NMT_OPERATIONAL:
            self._nmt(ds.NMT_PRE_OPERATIONAL)
        elif behaviour == ds.ERROR_BEHAVIOUR_STOPPED:
            self._nmt(ds.NMT_STOPPED)

    # ------------------------------------------------------------ SDO, PDO, SYNC
    def on_sdo(self, msg: can.Message) -> None:
        if self.nmt_state != ds.NMT_STOPPED and 'silent' not in self.faults:
            self.node.sdo.on_request(msg.arbitration_id, msg.data, msg.timestamp)

    def on_rpdo(self, msg: can.Message) -> None:
        pdo = self.rpdo_by_cob_id.get(msg.arbitration_id)
        if (pdo is None or self.nmt_state != ds.NMT_OPERATIONAL or len(msg.data) != pdo.layout.nbytes
                or 'silent' in self.faults):
            return
        values = pdo.struct.unpack(msg.data)
        if pdo.transmission_type <= ds.TRANSMISSION_SYNC_MAX:
            for entry, value in zip(pdo.layout.entries, values):
                self._pending[entry[:2]] = value
        else:
            for entry, value in zip(pdo.layout.entries, values):
                self._act(entry[:2], value)

    def _act(self, key: tuple[int, int], value: int) -> None:
        act = _RPDO_ACTS.get(key)
        if act is not None:
            act(self, value)

    def on_sync(self) -> list[can.Message]:
        """Act on the last RPDOs, move the servo one cycle; the TPDOs to send."""
        if self.nmt_state != ds.NMT_OPERATIONAL or 'silent' in self.faults:
            return []
        if self._pending:
            for key, act in _RPDO_ACTS.items():
                if key in self._pending:
                    act(self, self._pending[key])
            self._pending.clear()
        self.sampled = round(self.position)
        if self.state == 'OPERATION ENABLED' and self.mode == ds.MODE_CYCLIC_SYNCHRONOUS_POSITION:
            if abs(self.demand - self.position) > self.window:
                self.following_error = True
                self.fault(ds.EMCY_FOLLOWING_ERROR)
            else:
                self.demand = self.target
                if 'following_error' not in self.faults:
                    step = self.lag * (self.demand - self.position)
                    self.position += step
                    self.velocity = step / self._period
        elif self.state == 'QUICK STOP ACTIVE' and self.velocity:
            self._quick_stop_ramp()
        self._update_statusword()
        due = []
        for pdo in self.sync_tpdos:
            pdo.syncs += 1
            if pdo.syncs >= max(pdo.transmission_type, 1):
                pdo.syncs = 0
                pdo.message.data = pdo.struct.pack(*[self._pdo_value(e) for e in pdo.layout.entries])
                due.append(pdo.message)
        return due

    def _pdo_value(self, entry: ds.Entry) -> int:
        read = _PDO_READS.get(entry[:2]) or _READS.get(entry[:2])
        return read(self) if read is not None else self._value(entry, 0)

    def _pdos_changed(self) -> None:
        active = [p for p in self.pdos if p.active]
        self.rpdo_by_cob_id = {p.cob_id: p for p in active if p.pdo.receive}
        self.sync_tpdos = [p for p in active if not p.pdo.receive
                           and p.transmission_type <= ds.TRANSMISSION_SYNC_MAX]

    # ------------------------------------------------------------ CiA 402
    def _command(self, controlword: int) -> None:
        command = ds.command_of(controlword, self.controlword)
        previous, self.controlword = self.controlword, controlword
        state = ds.TRANSITIONS.get((self.state, command))
        if state is not None:
            self._enter(state)
        if self.state == 'OPERATION ENABLED' and self.mode == ds.MODE_HOMING:
            if controlword & ds.CW_HOMING_START and not previous & ds.CW_HOMING_START:
                self._start_homing()
            elif not controlword & ds.CW_HOMING_START and self.homing is not None:
                self.homing = None                       # halted: homing interrupted
                self._update_statusword()

    # ------------------------------------------------------------ homing
    def _start_homing(self) -> None:
        """Plan the homing method's moves (0x6098, 0x6099, 0x609A); a method the simulation
        cannot do here (unknown, no switch or index, a speed of 0) is a homing error."""
        method = ds.HOMING_METHODS.get(self._value(ds.HOMING_METHOD, 0))
        fast, slow = self._value(ds.HOMING_SPEED_SWITCH, 0), self._value(ds.HOMING_SPEED_ZERO, 0)
        acceleration = self._value(ds.HOMING_ACCELERATION, 0)
        self.referenced = self.homing_error = False
        moves: list[tuple[float, float]] = []
        at = self.position
        if method is None or (method.direction and not (fast if method.switch else slow) > 0):
            method = None
        elif method.switch:
            if self.home_switch is None or not slow > 0 or not acceleration > 0:
                method = None
            else:
                edge = self.home_switch + self.shift
                if (at - edge) * method.direction < 0:      # before the edge: straight to it
                    moves.append((edge, fast))
                else:                                       # past it: over it, then back slowly
                    overshoot = max(fast * fast / (2.0 * acceleration), 1.0)
                    moves += [(edge - method.direction * overshoot, fast), (edge, slow)]
                at = edge
        if method is not None and method.index:
            if not self.index_pitch:
                method = None
            else:
                pulses = (at - self.shift) / self.index_pitch
                pulse = math.floor(pulses) + 1 if method.direction > 0 else math.ceil(pulses) - 1
                moves.append((pulse * self.index_pitch + self.shift, slow))
        if method is None:
            self.homing_error = True
            logger.warning("drive %d: homing method %s cannot be done here", self.id, self._value(ds.HOMING_METHOD))
        else:
            self.homing, self._homing_at = moves, time.monotonic()
            self.advance_homing(self._homing_at)
        self._update_statusword()

    def advance_homing(self, now: float) -> None:
        """Move on along the homing moves at their speeds; at their end, the home offset."""
        budget, self._homing_at = now - self._homing_at, now
        while self.homing and budget > 0 and 'following_error' not in self.faults:
            target, speed = self.homing[0]
            distance = abs(target - self.position)
            if distance <= speed * budget:
                self.position = float(target)
                budget -= distance / speed
                self.homing.pop(0)
            else:
                self.position += math.copysign(speed * budget, target - self.position)
                budget = 0.0
        if self.homing == []:
            offset = self._value(ds.HOME_OFFSET, 0)
            self.shift += offset - self.position
            self.position = float(offset)
            self.sampled = self.target = offset
            self.demand = self.position
            self.homing, self.referenced = None, True
            logger.info("drive %d: homed, position %d counts", self.id, offset)
        self._update_statusword()

    def _quick_stop_ramp(self) -> None:
        """One cycle of the quick stop ramp: the velocity down by 0x6085 (counts/s^2) at once
        where the option code (0x605A) ramps on it, at once to rest where it does not."""
        option = self._value(ds.QUICK_STOP_OPTION_CODE, ds.QUICK_STOP_RAMP_THEN_HOLD)
        deceleration = self._value(ds.QUICK_STOP_DECELERATION, 0) if option in ds.QUICK_STOP_RAMPS else 0
        before = self.velocity
        self.velocity = 0.0 if not deceleration else math.copysign(
            max(abs(before) - deceleration * self._period, 0.0), before)
        self.position += (before + self.velocity) / 2 * self._period
        self.demand = self.position
        if not self.velocity and option == ds.QUICK_STOP_RAMP_THEN_DISABLE:
            self._enter('SWITCH ON DISABLED')

    def _enter(self, state: str) -> None:
        reset = self.state == 'FAULT' and state == 'SWITCH ON DISABLED'     # 15: fault reset
        if reset:
            self.error_code = self.error_register = 0
            self.following_error = False
            self._emcy(ds.EMCY_NO_ERROR)
        self.state = state
        if state != 'OPERATION ENABLED':
            self.homing = None                # leaving it interrupts homing
        self.demand = self.position           # enabling holds the position; so does stopping
        if state != 'QUICK STOP ACTIVE':
            self.velocity = 0.0               # only the quick stop ramp goes on moving
        self._update_statusword()
        if reset:
            self._persisting_fault()

    def _persisting_fault(self) -> None:
        """An injected drive fault whose cause is still there faults again."""
        if 'drive_fault' in self.faults:
            self.fault(INJECTED_FAULT_CODE)

    def fault(self, code: int) -> None:
        """A drive fault: transitions 13 and 14, with the EMCY and 0x603F/0x1001 set."""
        self._enter(ds.FAULT_REACTION)
        self.error_code = code
        self.error_register = ds.ER_GENERIC | ds.EMCY_REGISTER.get(code, 0)
        self._emcy(code)
        self._enter(ds.AUTOMATIC[ds.FAULT_REACTION])

    def _emcy(self, code: int) -> None:
        if (self.nmt_state in (ds.NMT_PRE_OPERATIONAL, ds.NMT_OPERATIONAL)
                and not self.faults & {'silent', 'lost_emcy'}):
            self.send(frames.message(frames.EMCY + self.id, frames.encode_emcy(code, self.error_register)))

    @property
    def mode(self) -> int:
        """Modes of operation display: 0x6060's value once `mode_switch_delay` has passed."""
        if self._mode_pending is not None and time.monotonic() >= self._mode_at:
            self._mode, self._mode_pending = self._mode_pending, None
        return self._mode

    def _update_statusword(self) -> None:
        csp = self.mode == ds.MODE_CYCLIC_SYNCHRONOUS_POSITION
        homing = self.mode == ds.MODE_HOMING
        self.statusword = (ds.SW_STATES[self.state][1] | ds.SW_REMOTE
                           | (ds.SW_TARGET_REACHED if homing and self.homing is None else 0)
                           | (ds.SW_HOMING_ATTAINED if homing and self.homing is None and self.referenced else 0)
                           | (ds.SW_HOMING_ERROR if homing and self.homing_error else 0)
                           | (ds.SW_VOLTAGE_ENABLED if self.state in _POWERED else 0)
                           | (ds.SW_CSP_FOLLOWING if csp and self.state == 'OPERATION ENABLED' else 0)
                           | (ds.SW_CSP_FOLLOWING_ERROR if self.following_error else 0)
                           | (ds.SW_WARNING if 'warning' in self.faults else 0))

    # ------------------------------------------------------------ object dictionary
    def _value(self, entry: ds.Entry, missing=None):
        """The entry's value (stored, else the file's); `missing` if the drive has no such object."""
        if not eds.has(self.node.object_dictionary, entry):
            return missing
        return self.node.object_dictionary.get_variable(entry.index, entry.subindex).decode_raw(
            self.node.get_data(entry.index, entry.subindex))

    def _reset(self, application: bool) -> None:
        """Back to the EDS values: all of them, or (application False) CiA 301's only."""
        self.nmt_state = ds.NMT_INITIALISING
        store = self.node.data_store
        for index in [i for i in store if application or i < 0x2000]:
            del store[index]
        self._set_heartbeat(self._value(ds.PRODUCER_HEARTBEAT_TIME, 0))
        for pdo in self.pdos:
            pdo.load(self)
        self._pdos_changed()
        self._load_consumers()
        if not application:
            return
        self.homing: list[tuple[float, float]] | None = None   # (position, speed) still to go
        self.homing_error = False
        self.referenced = False
        self.following_error = False
        self.error_code = self.error_register = 0
        self.controlword = 0
        self._mode = self._value(ds.MODES_OF_OPERATION, 0)
        self._mode_pending, self._mode_at = None, 0.0
        self.target = round(self.position)
        self._set_window(self._value(ds.FOLLOWING_ERROR_WINDOW, ds.FOLLOWING_ERROR_WINDOW_OFF))
        value = self._value(ds.INTERPOLATION_PERIOD_VALUE)
        self._period = 0.001 if not value else ds.period_of(value, self._value(ds.INTERPOLATION_PERIOD_INDEX, -3))
        self._set_lag()
        self.state = 'NOT READY TO SWITCH ON'                 # transition 0
        self._enter(ds.AUTOMATIC[self.state])                 # transition 1

    def _load_consumers(self) -> None:
        """The heartbeat consumers of 0x1016: {node: [consumer time s, deadline]}."""
        self.consumers: dict[int, list[float]] = {}
        obj = self.node.object_dictionary.get(ds.CONSUMER_HEARTBEAT_TIME.index)
        for sub in ([] if obj is None or not hasattr(obj, 'subindices') else obj.subindices):
            if sub:
                self._set_consumer(sub, self._value(ds.Entry(ds.CONSUMER_HEARTBEAT_TIME.index, sub, 32), 0))
        self.next_deadline = math.inf

    def _set_consumer(self, subindex: int, value: int) -> None:
        node_id, ms = value >> 16 & 0x7F, value & 0xFFFF
        self._consumer_slots = getattr(self, '_consumer_slots', {})
        old = self._consumer_slots.pop(subindex, None)
        if old is not None:
            self.consumers.pop(old, None)
        if node_id and ms:
            self._consumer_slots[subindex] = node_id
            self.consumers[node_id] = [ms / 1000.0, math.inf]      # armed by the first heartbeat

    def _on_read(self, index: int, subindex: int, od) -> int | None:
        read = _READS.get((index, subindex))
        return None if read is None else read(self)

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        write = _WRITES.get((index, subindex))
        if write is not None:
            write(self, od.decode_raw(data))       # raises SdoAbortedError to refuse
        elif index in self._pdo_parameters:
            self._pdo_parameters[index](self, subindex, od.decode_raw(data))
        elif index == ds.CONSUMER_HEARTBEAT_TIME.index and subindex:
            self._set_consumer(subindex, od.decode_raw(data))

    def _set_heartbeat(self, ms: int) -> None:
        self.heartbeat_period = ms / 1000.0
        self.next_heartbeat = time.monotonic() + self.heartbeat_period if ms else math.inf

    def _set_controlword(self, value: int) -> None:
        self._command(value)

    def _set_target(self, value: int) -> None:
        self.target = value

    def _set_mode(self, value: int) -> None:
        if value not in self.supported_modes:
            raise SdoAbortedError(ds.ABORT_VALUE_RANGE)
        self._mode_pending, self._mode_at = value, time.monotonic() + self.mode_switch_delay
        self._update_statusword()

    def _set_window(self, value: int) -> None:
        self.window = math.inf if value == ds.FOLLOWING_ERROR_WINDOW_OFF else value

    def _set_period_value(self, value: int) -> None:
        if value == 0:
            raise SdoAbortedError(ds.ABORT_VALUE_RANGE)
        self._period = ds.period_of(value, self._value(ds.INTERPOLATION_PERIOD_INDEX, -3))
        self._set_lag()

    def _set_period_index(self, value: int) -> None:
        if not -6 <= value <= 0:
            raise SdoAbortedError(ds.ABORT_VALUE_RANGE)
        self._period = ds.period_of(self._value(ds.INTERPOLATION_PERIOD_VALUE, 1), value)
        self._set_lag()

    def _set_lag(self) -> None:
        self.lag = 1.0 - math.exp(-self._period / self.time_constant)


#: Objects whose SDO read comes from the simulation, not from the stored value.
_READS: dict[tuple[int, int], Callable[[SimulatedDrive], int]] = {
    ds.ERROR_REGISTER[:2]: lambda d: d.error_register,
    ds.ERROR_CODE[:2]: lambda d: d.error_code,
    ds.CONTROLWORD[:2]: lambda d: d.controlword,
    ds.STATUSWORD[:2]: lambda d: d.statusword,
    ds.MODES_OF_OPERATION_DISPLAY[:2]: lambda d: d.mode,
    ds.POSITION_ACTUAL_VALUE[:2]: lambda d: round(d.position),
    ds.TARGET_POSITION[:2]: lambda d: d.target,
    ds.FOLLOWING_ERROR_ACTUAL[:2]: lambda d: round(d.demand - d.position),
}
#: What a TPDO carries differently from an SDO read: the position sampled at the SYNC.
_PDO_READS: dict[tuple[int, int], Callable[[SimulatedDrive], int]] = {
    ds.POSITION_ACTUAL_VALUE[:2]: lambda d: d.sampled,
}
#: Objects whose SDO write the simulation acts on (or refuses, with an abort code).
_WRITES: dict[tuple[int, int], Callable[[SimulatedDrive, int], None]] = {
    ds.PRODUCER_HEARTBEAT_TIME[:2]: SimulatedDrive._set_heartbeat,
    ds.CONTROLWORD[:2]: SimulatedDrive._set_controlword,
    ds.MODES_OF_OPERATION[:2]: SimulatedDrive._set_mode,
    ds.FOLLOWING_ERROR_WINDOW[:2]: SimulatedDrive._set_window,
    ds.TARGET_POSITION[:2]: SimulatedDrive._set_target,
    ds.INTERPOLATION_PERIOD_VALUE[:2]: SimulatedDrive._set_period_value,
    ds.INTERPOLATION_PERIOD_INDEX[:2]: SimulatedDrive._set_period_index,
}
#: Objects an RPDO acts on, in the order they act (the target before the controlword).
_RPDO_ACTS = {ds.TARGET_POSITION[:2]: SimulatedDrive._set_target,
              ds.CONTROLWORD[:2]: SimulatedDrive._set_controlword}


class SimulatedDrives:
    """Simulated CiA 402 drives on one python-can bus connection, served by one thread.

    `SimulatedDrives('virtual', 'orthoglide', [1, 2, 3])` opens its own connection to the
    channel (a virtual bus delivers frames only between connections), boots the nodes
    (boot-up frames) on start() and serves them until stop(); also a context manager.
    """

    def __init__(self, interface: str, channel: str, node_ids: Sequence[int], *,
                 positions: Sequence[int] | None = None, time_constant: float = 0.001,
                 eds: str | Path | Sequence[str | Path] = EDS_PATH, mode_switch_delay: float = 0.0,
                 power_on_fault: int | None = None, home_switches: Sequence[int | None] | None = None,
                 index_pitch: int | None = DEFAULT_INDEX_PITCH, **bus_options):
        """positions: each node's position actual value at power-on (counts, default 0);
        eds: one file for all nodes or one per node; power_on_fault: an EMCY code to power
        up in FAULT with (reset by a fault reset); home_switches: each node's home switch
        edge in counts of power-on (default 0, None: no switch); index_pitch: counts between
        index pulses, for every node (None: no index pulse)."""
        if positions is not None and len(positions) != len(node_ids):
            raise ValueError(f"{len(positions)} positions for {len(node_ids)} nodes")
        if home_switches is not None and len(home_switches) != len(node_ids):
            raise ValueError(f"{len(home_switches)} home switches for {len(node_ids)} nodes")
        if not time_constant > 0:
            raise ValueError(f"time constant must be > 0 s, got {time_constant!r}")
        files = [eds] * len(node_ids) if isinstance(eds, (str, Path)) else list(eds)
        if len(files) != len(node_ids):
            raise ValueError(f"{len(files)} EDS files for {len(node_ids)} nodes")
        self.interface = interface
        self.channel = channel
        self.node_ids = tuple(node_ids)
        self.positions = tuple(positions) if positions is not None else (0,) * len(node_ids)
        self.time_constant = time_constant
        self.eds = tuple(files)
        self.mode_switch_delay = mode_switch_delay
        self.power_on_fault = power_on_fault
        self.home_switches = tuple(home_switches) if home_switches is not None else (0,) * len(node_ids)
        self.index_pitch = index_pitch
        self.bus_options = bus_options
        self.drives: dict[int, SimulatedDrive] = {}
        self.failure: BaseException | None = None   # what stopped the serving thread
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._bus: can.BusABC | None = None

    def start(self) -> SimulatedDrives:
        self._bus = can.Bus(interface=self.interface, channel=self.channel, **self.bus_options)
        network = canopen.Network(self._bus)            # for canopen's SDO server
        self.drives = {n: SimulatedDrive(network, n, f, p, self.time_constant, self.mode_switch_delay,
                                         switch, self.index_pitch)
                       for n, p, f, switch in zip(self.node_ids, self.positions, self.eds, self.home_switches)}
        self._dispatch = {frames.NMT: self._on_nmt, frames.SYNC: self._on_sync}
        for drive in self.drives.values():
            self._dispatch[frames.SDO_REQUEST + drive.id] = drive.on_sdo
            drive.boot(application=False)               # power-on was the application reset
            if self.power_on_fault is not None:
                drive.fault(self.power_on_fault)
        self._stopping.clear()
        self._thread = threading.Thread(target=self._serve, name="sim-drives", daemon=True)
        self._thread.start()
        logger.info("simulated drives %s on %s %s", self.node_ids, self.interface, self.channel)
        return self

    def stop(self) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> SimulatedDrives:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def inject(self, node_id: int, fault: str) -> None:
        """Make one node misbehave: one of FAULTS (see the module docstring)."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}, expected one of {', '.join(FAULTS)}")
        with self._lock:
            drive = self.drives[node_id]
            drive.faults.add(fault)
            if fault == 'drive_fault':
                drive.fault(INJECTED_FAULT_CODE)
            elif fault == 'disabled':
                drive._enter('SWITCH ON DISABLED')
            drive._update_statusword()

    def recover(self, node_id: int) -> None:
        """Lift the injected faults of a node (a latched FAULT still needs a fault reset)."""
        with self._lock:
            self.drives[node_id].faults.clear()

    def _on_nmt(self, msg: can.Message) -> None:
        if len(msg.data) == 2:
            command, node_id = msg.data
            for drive in self.drives.values():
                if node_id in (0, drive.id):
                    drive.on_nmt(command)

    def _on_sync(self, msg: can.Message) -> None:
        """Every drive's TPDOs due at this SYNC: one burst where the bus sends bursts, else frame by frame."""
        due = [tpdo for drive in self.drives.values() for tpdo in drive.on_sync()]
        burst = getattr(self._bus, "send_burst", None)
        if burst is not None:
            burst(due)
        else:
            for tpdo in due:
                self._bus.send(tpdo)

    def _on_other(self, msg: can.Message) -> None:
        """An RPDO (at whatever COB-ID it was given) or another node's heartbeat."""
        can_id = msg.arbitration_id
        if frames.HEARTBEAT < can_id <= frames.HEARTBEAT + 0x7F and len(msg.data) == 1:
            now = time.monotonic()
            for drive in self.drives.values():
                drive.on_heartbeat_of(can_id - frames.HEARTBEAT, now)
        else:
            for drive in self.drives.values():
                if can_id in drive.rpdo_by_cob_id:
                    drive.on_rpdo(msg)

    def _serve(self) -> None:
        recv, dispatch, drives = self._bus.recv, self._dispatch, tuple(self.drives.values())
        other = self._on_other
        try:
            while not self._stopping.is_set():
                wait = min(min(d.next_heartbeat, d.next_deadline) for d in drives) - time.monotonic()
                homing = any(d.homing is not None for d in drives)
                msg = recv(min(max(wait, 0.0), _HOMING_TICK if homing else _IDLE_WAIT))
                with self._lock:
                    if msg is not None and not msg.is_remote_frame:
                        dispatch.get(msg.arbitration_id, other)(msg)
                    now = time.monotonic()
                    for drive in drives:
                        if now >= drive.next_heartbeat:
                            drive.beat(now)
                        if now > drive.next_deadline:
                            drive.check_consumers(now)
                        if drive.homing is not None:
                            drive.advance_homing(now)
        except Exception as exc:       # a bug or a dead bus: stop serving, visibly
            logger.exception("simulated drives stopped")
            self.failure = exc


def serve(interface: str, channel: str, node_ids: Sequence[int], *,
          positions: Sequence[int] | None = None, time_constant: float = 0.001,
          eds: str | Path | Sequence[str | Path] = EDS_PATH, **options) -> int:
    """Run simulated drives until SIGINT or SIGTERM; exit status 0, or 1 if they failed."""
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    drives = SimulatedDrives(interface, channel, node_ids, positions=positions,
                             time_constant=time_constant, eds=eds, **options)
    try:
        drives.start()
        while not stop.wait(0.1) and drives.failure is None:
            pass
    except (can.CanError, OSError) as exc:
        logger.error("cannot serve simulated drives on %s %s: %s", interface, channel, exc)
        return 1
    finally:
        drives.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0 if drives.failure is None else 1


class SimulatedDrivesProcess:
    """`SimulatedDrives` in a process of their own (spawned), from `__enter__` until `__exit__`.

    So that the controller's measurements are of the controller: on a bus that crosses
    processes (`local`, `socketcan`), the simulation takes no time from its interpreter.
    """

    def __init__(self, interface: str, channel: str, node_ids: Sequence[int], **options):
        context = multiprocessing.get_context("spawn")
        self._ready, self._done = context.Event(), context.Event()
        self._process = context.Process(target=_serve_simulated, name="orthoglide-sim-drives", daemon=True,
                                        args=(interface, channel, tuple(node_ids), options, self._ready, self._done,
                                              os.getpid()))

    def __enter__(self) -> SimulatedDrivesProcess:
        self._process.start()
        while not self._ready.wait(0.05):
            if not self._process.is_alive():
                raise RuntimeError(f"the simulated drives did not start (exit code {self._process.exitcode})")
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        self._process.join(5.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()


def _serve_simulated(interface, channel, node_ids, options, ready, done, parent) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)        # the controller decides when they stop
    die_with(parent)                                    # and they end with it (SIGTERM's default)
    with SimulatedDrives(interface, channel, node_ids, **options):
        ready.set()
        done.wait()
