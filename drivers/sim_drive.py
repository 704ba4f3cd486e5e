"""Simulated CiA 402 servo drives: CANopen nodes on a python-can bus, like real ones.

This module owns the simulation of the drive, so that the controller, its tests and a
person without hardware can run the whole CSP job against nodes that the controller
cannot tell from real drives: it reaches them through the same bus, node ids, EDS,
NMT, SDO, PDO, heartbeat and EMCY as it would a servo on the machine.

Each node has:
  - the object dictionary of config/orthoglide-drive.eds, served by python-canopen's
    `LocalNode` SDO server (expedited and segmented transfers); the live objects
    (statusword, position actual value, ...) are read from the simulation;
  - NMT: reset node / reset communication (boot-up frame 0x700+n with 0x00, then
    PRE-OPERATIONAL), start, stop, enter pre-operational; heartbeat produced at the
    period written to 0x1017;
  - the CiA 402 state machine of `cia402.TRANSITIONS`, driven by controlword writes by
    SDO (at once) and by RPDO1 (on the next SYNC, as synchronous RPDOs are);
  - CSP: on each SYNC, in NMT OPERATIONAL and OPERATION ENABLED, the last target
    received becomes the position demand; the servo is one cycle of transport delay and
    a first-order lag (time constant `time_constant`, cycle from 0x60C2) in counts;
  - TPDO1 (statusword, position actual value) sent on every SYNC in NMT OPERATIONAL;
  - a drive-side following error check (|demand - actual| > 0x6065) -> FAULT + EMCY;
  - PDO configuration checks: the default mapping (RPDO1 = 0x6040 + 0x607A, TPDO1 =
    0x6041 + 0x6064), the default COB-IDs and TPDO transmission type 1 are all it can
    do, and anything else is refused with the CiA 301 SDO abort code.

Faults can be injected (`SimulatedDrives.inject`) until `recover`: 'following_error'
(the servo stalls: the actual position stops moving), 'drive_fault' (FAULT at once with
EMCY 0x2310, and again after each fault reset or reset node while the cause persists),
'lost_heartbeat' (no more heartbeats, PDOs still answered), 'silent' (answers nothing).

What the simulation leaves out: bus timing (frames take no time, as on python-can's
virtual bus, which does not implement rate limiting or ID arbitration); time between
SYNCs (the servo moves only on SYNC); the quick stop ramp (the drive stops at once and
stays in QUICK STOP ACTIVE, quick stop option code 6); the fault reaction time (FAULT
REACTION ACTIVE is passed through at once) and any brake; the following error time out
(0x6066: the first cycle over the window faults); reactions to leaving NMT OPERATIONAL
(the 402 state is kept); RTR, event-driven and every-n-th-SYNC PDOs, SDO block transfer
(canopen's server has none), LSS, the SYNC counter, heartbeat consumption, EMCY inhibit
time and non-volatile storage. Positions survive a reset, like an absolute encoder's.

All nodes share one bus connection and one thread, so that three drives and the
controller keep up with a 1 kHz cycle in one Python process. `serve` runs them as a
process until SIGINT or SIGTERM.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import can
import canopen
from canopen.sdo import SdoAbortedError

from . import EDS_PATH
from . import cia402 as ds
from . import frames

logger = logging.getLogger(__name__)

FAULTS = ('following_error', 'drive_fault', 'lost_heartbeat', 'silent')
INJECTED_FAULT_CODE = ds.EMCY_CONTINUOUS_OVERCURRENT     # the EMCY of 'drive_fault'
_POWERED = ('SWITCHED ON', 'OPERATION ENABLED', 'QUICK STOP ACTIVE')
_IDLE_WAIT = 0.02     # s: longest the serving thread blocks, so that stop() is prompt


class _PdoSpec(NamedTuple):
    """One PDO as this drive implements it: the only configuration it can do."""

    cob_base: int                          # COB-ID = cob_base + node id, 11-bit only
    cob_id: ds.Entry
    transmission_type: ds.Entry
    supports_type: Callable[[int], bool]
    mapped_objects: ds.Entry               # mapping sub-index 0; sub n maps mapping[n - 1]
    mapping: tuple[ds.Entry, ...]


#: RPDO1 acts on the next SYNC whatever its synchronous type; TPDO1 goes out on every SYNC.
_RPDO1 = _PdoSpec(frames.RPDO1, ds.RPDO1_COB_ID, ds.RPDO1_TRANSMISSION_TYPE,
                  lambda t: t <= ds.TRANSMISSION_SYNC_MAX, ds.RPDO1_MAPPED_OBJECTS, ds.RPDO1_MAPPING)
_TPDO1 = _PdoSpec(frames.TPDO1, ds.TPDO1_COB_ID, ds.TPDO1_TRANSMISSION_TYPE,
                  lambda t: t == ds.TRANSMISSION_SYNC_EVERY, ds.TPDO1_MAPPED_OBJECTS, ds.TPDO1_MAPPING)


class _Pdo:
    """A simulated node's state of one PDO."""

    def __init__(self, spec: _PdoSpec):
        self.spec = spec
        self.valid = False      # COB-ID bit 31 clear: the PDO exists
        self.mapped = 0         # number of mapped objects (mapping sub-index 0)


class SimulatedDrive:
    """One simulated node: object dictionary, NMT, CiA 402 state machine and servo.

    Built and run by `SimulatedDrives`; every method runs under its lock. Attributes
    are the simulation's state, for tests to look at.
    """

    def __init__(self, network: canopen.Network, node_id: int, eds: str | Path,
                 position: int, time_constant: float):
        self.id = node_id
        self.node = network.create_node(node_id, canopen.import_od(str(eds), node_id))
        # The simulation produces the heartbeat itself (see SimulatedDrives); canopen's
        # NmtSlave would start a second producer, in a thread of its own, on 0x1017 writes.
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.send = network.bus.send
        self.time_constant = time_constant
        self.position = float(position)       # counts, the servo's output
        self.faults: set[str] = set()          # injected, see FAULTS
        self.rpdo = _Pdo(_RPDO1)
        self.tpdo = _Pdo(_TPDO1)
        self._pending: tuple[int, int] | None = None    # RPDO1 to act on at the next SYNC
        self._tpdo = frames.message(frames.TPDO1 + node_id, bytes(frames.PDO1_BYTES))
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
            self.nmt_state = state
            self._heartbeat.data = frames.encode_heartbeat(state)

    def beat(self, now: float) -> None:
        """Send the heartbeat due at self.next_heartbeat and schedule the next."""
        if not self.faults & {'lost_heartbeat', 'silent'}:
            self.send(self._heartbeat)
        self.next_heartbeat += self.heartbeat_period
        if self.next_heartbeat <= now:               # fell behind: keep the period, not the phase
            self.next_heartbeat = now + self.heartbeat_period

    # ------------------------------------------------------------ SDO, PDO, SYNC
    def on_sdo(self, msg: can.Message) -> None:
        if self.nmt_state != ds.NMT_STOPPED and 'silent' not in self.faults:
            self.node.sdo.on_request(msg.arbitration_id, msg.data, msg.timestamp)

    def on_rpdo(self, msg: can.Message) -> None:
        if (self.nmt_state == ds.NMT_OPERATIONAL and self.rpdo.valid and self.rpdo.mapped
                and len(msg.data) == frames.PDO1_BYTES and 'silent' not in self.faults):
            self._pending = frames.decode_rpdo1(msg.data)

    def on_sync(self) -> can.Message | None:
        """Act on the last RPDO, move the servo one cycle; the TPDO1 to send, if any."""
        if self.nmt_state != ds.NMT_OPERATIONAL or 'silent' in self.faults:
            return None
        if self._pending is not None:
            controlword, self.target = self._pending
            self._pending = None
            self._command(controlword)
        sampled = round(self.position)
        if self.state == 'OPERATION ENABLED' and self.mode == ds.MODE_CYCLIC_SYNCHRONOUS_POSITION:
            if abs(self.demand - self.position) > self.window:
                self.following_error = True
                self.fault(ds.EMCY_FOLLOWING_ERROR)
            else:
                self.demand = self.target
                if 'following_error' not in self.faults:
                    self.position += self.lag * (self.demand - self.position)
        if not (self.tpdo.valid and self.tpdo.mapped):
            return None
        self._tpdo.data = frames.encode_tpdo1(self.statusword, sampled)
        return self._tpdo

    # ------------------------------------------------------------ CiA 402
    def _command(self, controlword: int) -> None:
        command = ds.command_of(controlword, self.controlword)
        self.controlword = controlword
        state = ds.TRANSITIONS.get((self.state, command))
        if state is not None:
            self._enter(state)

    def _enter(self, state: str) -> None:
        reset = self.state == 'FAULT' and state == 'SWITCH ON DISABLED'     # 15: fault reset
        if reset:
            self.error_code = self.error_register = 0
            self.following_error = False
            self._emcy(ds.EMCY_NO_ERROR)
        self.state = state
        self.demand = self.position           # enabling holds the position; so does stopping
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
        if self.nmt_state in (ds.NMT_PRE_OPERATIONAL, ds.NMT_OPERATIONAL) and 'silent' not in self.faults:
            self.send(frames.message(frames.EMCY + self.id, frames.encode_emcy(code, self.error_register)))

    def _update_statusword(self) -> None:
        csp = self.mode == ds.MODE_CYCLIC_SYNCHRONOUS_POSITION
        self.statusword = (ds.SW_STATES[self.state][1] | ds.SW_REMOTE
                           | (ds.SW_VOLTAGE_ENABLED if self.state in _POWERED else 0)
                           | (ds.SW_CSP_FOLLOWING if csp and self.state == 'OPERATION ENABLED' else 0)
                           | (ds.SW_CSP_FOLLOWING_ERROR if self.following_error else 0))

    # ------------------------------------------------------------ object dictionary
    def _value(self, entry: ds.Entry):
        return self.node.object_dictionary.get_variable(entry.index, entry.subindex).decode_raw(
            self.node.get_data(entry.index, entry.subindex))

    def _reset(self, application: bool) -> None:
        """Back to the EDS values: all of them, or (application False) CiA 301's only."""
        self.nmt_state = ds.NMT_INITIALISING
        store = self.node.data_store
        for index in [i for i in store if application or i < 0x2000]:
            del store[index]
        self._set_heartbeat(self._value(ds.PRODUCER_HEARTBEAT_TIME))
        for pdo in (self.rpdo, self.tpdo):
            pdo.valid = not self._value(pdo.spec.cob_id) & ds.PDO_INVALID
            pdo.mapped = self._value(pdo.spec.mapped_objects)
        if not application:
            return
        self.following_error = False
        self.error_code = self.error_register = 0
        self.controlword = 0
        self.mode = self._value(ds.MODES_OF_OPERATION)
        self.target = round(self.position)
        self._set_window(self._value(ds.FOLLOWING_ERROR_WINDOW))
        self._period = ds.period_of(self._value(ds.INTERPOLATION_PERIOD_VALUE),
                                    self._value(ds.INTERPOLATION_PERIOD_INDEX))
        self._set_lag()
        self.state = 'NOT READY TO SWITCH ON'                 # transition 0
        self._enter(ds.AUTOMATIC[self.state])                 # transition 1

    def _on_read(self, index: int, subindex: int, od) -> int | None:
        read = _READS.get((index, subindex))
        return None if read is None else read(self)

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        write = _WRITES.get((index, subindex))
        if write is not None:
            write(self, od.decode_raw(data))       # raises SdoAbortedError to refuse

    def _set_heartbeat(self, ms: int) -> None:
        self.heartbeat_period = ms / 1000.0
        self.next_heartbeat = time.monotonic() + self.heartbeat_period if ms else math.inf

    def _set_controlword(self, value: int) -> None:
        self._command(value)

    def _set_target(self, value: int) -> None:
        self.target = value

    def _set_mode(self, value: int) -> None:
        if value != ds.MODE_CYCLIC_SYNCHRONOUS_POSITION:
            raise SdoAbortedError(ds.ABORT_VALUE_RANGE)
        self.mode = value
        self._update_statusword()

    def _set_window(self, value: int) -> None:
        self.window = math.inf if value == ds.FOLLOWING_ERROR_WINDOW_OFF else value

    def _set_period_value(self, value: int) -> None:
        if value == 0:
            raise SdoAbortedError(ds.ABORT_VALUE_RANGE)
        self._period = ds.period_of(value, self._value(ds.INTERPOLATION_PERIOD_INDEX))
        self._set_lag()

    def _set_period_index(self, value: int) -> None:
        if not -6 <= value <= 0:
            raise SdoAbortedError(ds.ABORT_VALUE_RANGE)
        self._period = ds.period_of(self._value(ds.INTERPOLATION_PERIOD_VALUE), value)
        self._set_lag()

    def _set_lag(self) -> None:
        self.lag = 1.0 - math.exp(-self._period / self.time_constant)

    def _set_cob_id(self, pdo: _Pdo, value: int) -> None:
        """Only the pre-defined 11-bit COB-ID; bit 31 destroys or creates the PDO."""
        can_id = value & ~(ds.PDO_INVALID | ds.PDO_NO_RTR)
        if can_id != pdo.spec.cob_base + self.id:
            raise SdoAbortedError(ds.ABORT_VALUE_RANGE)
        pdo.valid = not value & ds.PDO_INVALID

    def _set_transmission_type(self, pdo: _Pdo, value: int) -> None:
        if not pdo.spec.supports_type(value):
            raise SdoAbortedError(ds.ABORT_VALUE_RANGE)

    def _set_mapping(self, pdo: _Pdo, subindex: int, value: int) -> None:
        """CiA 301 7.5.2.36: change a mapping only with the PDO invalid and sub 0 at 0."""
        mapping = pdo.spec.mapping
        if pdo.valid:
            raise SdoAbortedError(ds.ABORT_DEVICE_STATE)
        if subindex == 0:
            if value > len(mapping):
                raise SdoAbortedError(ds.ABORT_PDO_LENGTH)
            if value not in (0, len(mapping)):
                raise SdoAbortedError(ds.ABORT_INCOMPATIBLE)
            pdo.mapped = value
        elif pdo.mapped != 0:
            raise SdoAbortedError(ds.ABORT_DEVICE_STATE)
        elif value != mapping[subindex - 1].mapping:
            raise SdoAbortedError(ds.ABORT_CANNOT_MAP)


def _pdo_writes(spec: _PdoSpec, pdo: Callable[[SimulatedDrive], _Pdo]) -> dict:
    """The SDO writes of one PDO's communication and mapping parameters."""
    writes = {spec.cob_id[:2]: lambda d, value: d._set_cob_id(pdo(d), value),
              spec.transmission_type[:2]: lambda d, value: d._set_transmission_type(pdo(d), value)}
    for sub in range(len(spec.mapping) + 1):
        writes[spec.mapped_objects.index, sub] = (
            lambda d, value, sub=sub: d._set_mapping(pdo(d), sub, value))
    return writes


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
#: Objects whose SDO write the simulation acts on (or refuses, with an abort code).
_WRITES: dict[tuple[int, int], Callable[[SimulatedDrive, int], None]] = {
    ds.PRODUCER_HEARTBEAT_TIME[:2]: SimulatedDrive._set_heartbeat,
    **_pdo_writes(_RPDO1, lambda d: d.rpdo),
    **_pdo_writes(_TPDO1, lambda d: d.tpdo),
    ds.CONTROLWORD[:2]: SimulatedDrive._set_controlword,
    ds.MODES_OF_OPERATION[:2]: SimulatedDrive._set_mode,
    ds.FOLLOWING_ERROR_WINDOW[:2]: SimulatedDrive._set_window,
    ds.TARGET_POSITION[:2]: SimulatedDrive._set_target,
    ds.INTERPOLATION_PERIOD_VALUE[:2]: SimulatedDrive._set_period_value,
    ds.INTERPOLATION_PERIOD_INDEX[:2]: SimulatedDrive._set_period_index,
}


class SimulatedDrives:
    """Simulated CiA 402 drives on one python-can bus connection, served by one thread.

    `SimulatedDrives('virtual', 'orthoglide', [1, 2, 3])` opens its own connection to the
    channel (a virtual bus delivers frames only between connections), boots the nodes
    (boot-up frames) on start() and serves them until stop(); also a context manager.
    """

    def __init__(self, interface: str, channel: str, node_ids: Sequence[int], *,
                 positions: Sequence[int] | None = None, time_constant: float = 0.001,
                 eds: str | Path = EDS_PATH, **bus_options):
        """positions: each node's position actual value at power-on (counts, default 0)."""
        if positions is not None and len(positions) != len(node_ids):
            raise ValueError(f"{len(positions)} positions for {len(node_ids)} nodes")
        if not time_constant > 0:
            raise ValueError(f"time constant must be > 0 s, got {time_constant!r}")
        self.interface = interface
        self.channel = channel
        self.node_ids = tuple(node_ids)
        self.positions = tuple(positions) if positions is not None else (0,) * len(node_ids)
        self.time_constant = time_constant
        self.eds = eds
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
        self.drives = {n: SimulatedDrive(network, n, self.eds, p, self.time_constant)
                       for n, p in zip(self.node_ids, self.positions)}
        self._dispatch = {frames.NMT: self._on_nmt, frames.SYNC: self._on_sync}
        for drive in self.drives.values():
            self._dispatch[frames.RPDO1 + drive.id] = drive.on_rpdo
            self._dispatch[frames.SDO_REQUEST + drive.id] = drive.on_sdo
            drive.boot()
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
        send = self._bus.send
        for drive in self.drives.values():
            tpdo = drive.on_sync()
            if tpdo is not None:
                send(tpdo)

    def _serve(self) -> None:
        recv, dispatch, drives = self._bus.recv, self._dispatch, tuple(self.drives.values())
        try:
            while not self._stopping.is_set():
                wait = min(d.next_heartbeat for d in drives) - time.monotonic()
                msg = recv(min(max(wait, 0.0), _IDLE_WAIT))
                with self._lock:
                    if msg is not None:
                        handler = dispatch.get(msg.arbitration_id)
                        if handler is not None and not msg.is_remote_frame:
                            handler(msg)
                    now = time.monotonic()
                    for drive in drives:
                        if now >= drive.next_heartbeat:
                            drive.beat(now)
        except Exception as exc:       # a bug or a dead bus: stop serving, visibly
            logger.exception("simulated drives stopped")
            self.failure = exc


def serve(interface: str, channel: str, node_ids: Sequence[int], *,
          positions: Sequence[int] | None = None, time_constant: float = 0.001,
          eds: str | Path = EDS_PATH, **bus_options) -> int:
    """Run simulated drives until SIGINT or SIGTERM; exit status 0, or 1 if they failed."""
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    drives = SimulatedDrives(interface, channel, node_ids, positions=positions,
                             time_constant=time_constant, eds=eds, **bus_options)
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
