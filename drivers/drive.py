"""The controller side of the CiA 402 drives: bring-up and bring-down, by NMT and SDO.

This module owns what the controller does to its drives outside the cyclic loop, so
that the loop itself only sends frames and polls arrays (see `feedback`):

  - `Cia402Drive`: one node, through python-canopen (a `RemoteNode` with the EDS on a
    `canopen.Network` attached to the caller's python-can bus): NMT reset and boot-up,
    SDO configuration for CSP (modes of operation, interpolation period, following error
    window, heartbeat, and the PDO mapping written by SDO the CiA 301 way), the actual
    position, and the CiA 402 state machine walked by SDO with `cia402.ENABLE_PATH` /
    `DISABLE_PATH` until the wanted state or a `DriveError` naming node and state;
  - `DriveGroup`: the machine's drives brought up and down together, with the
    `feedback.Feedback` and `feedback.Faults` that the bus thread fills for the loop.

The cyclic hot path stays out of canopen and its threads: in `cyclic()` the loop sends
the RPDO1s, SYNC and the controller's heartbeat (`send_targets`) and reads the bus
itself (`receive`). On a bus that carries packed `can_frame`s (`send_frames` and
`read_frames`, the local bus's) neither side makes a python-can `Message`: the cycle's
frames are one packed array whose RPDO payloads are a view of the layout's dtype, and what
comes back is decoded from tables by COB-ID. Sketch (`bus` is the bus given to the group):

    counts = group.bring_up()                     # actual positions; the first targets
    group.feedback.reset()                        # TPDO k answers SYNC k
    with group.cyclic():
        for k in range(N):
            ...wait for the cycle's start...
            group.send_targets(targets[k])        # (drives,) counts
            group.receive()
            if group.faults.poll(time.monotonic()):   # int: faults recorded so far
                ...stop: group.faults.first says which drive and why...
            ...check group.feedback.received_cycle and .position_actual_value...
    group.bring_down()
"""

from __future__ import annotations

import logging
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Sequence

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from . import EDS_PATH
from . import cia402 as ds
from . import eds as edsfile
from . import frames
from .feedback import HEARTBEAT_TIMEOUT_PERIODS, Faults, Feedback
from .localbus import FRAME, FRAME_BYTES, MAX_PACKET
from .outputs import Output, OutputAnswers, OutputError, OutputNodes
from .pdo import PdoLayout, PdoLayoutError

logger = logging.getLogger(__name__)

RECEIVE_PACKETS = 4                # whole packets the cyclic reader takes per call (what is left: next cycle)
_TPDO, _EMCY, _HEARTBEAT, _OUTPUT = range(4)    # what a frame received in the cyclic phase is
_NOTIFIER_CYCLE = 0.02             # s: longest receive wait, so that close() is prompt
SEND_RETRY_FRACTION = 0.5          # of a cycle: how long a refused cyclic frame is sent again
SEND_RETRY_PAUSE = 50e-6           # s between two tries (a frame is 47 to 135 us at 1 Mbit/s)
SEND_RETRY_TRIES = 4               # tries of a refused frame, however long the pauses took
SDO_RETRY_PAUSE = 0.005            # s between two tries of an SDO frame the bus refused
MODE_SWITCH_TIMEOUT = 1.0          # s: longest 0x6061 may take to show CSP (canopen waits 0.5 s)
NMT_RESETS = {'node': ds.NMT_RESET_NODE, 'communication': ds.NMT_RESET_COMMUNICATION, 'none': None}
#: What the controller writes to 0x6007 (where the drive has it): a lost controller is a fault.
ABORT_CONNECTION = ds.ABORT_CONNECTION_FAULT
#: Objects a drive must have for the controller to run it in CSP.
REQUIRED = (ds.CONTROLWORD, ds.STATUSWORD, ds.MODES_OF_OPERATION, ds.MODES_OF_OPERATION_DISPLAY,
            ds.POSITION_ACTUAL_VALUE, ds.TARGET_POSITION, ds.RPDO1_COB_ID, ds.TPDO1_COB_ID,
            ds.RPDO1_MAPPED_OBJECTS, ds.TPDO1_MAPPED_OBJECTS, ds.PRODUCER_HEARTBEAT_TIME)


def send_periodic(bus: can.BusABC, message: can.Message, period: float):
    """`message` every `period` s until the returned task's `stop()`, through frames the bus refuses.

    An interface with periodic sending of its own (SocketCAN's kernel broadcast manager)
    does it. Elsewhere python-can's task is a thread that stops, raising, at the first frame
    the bus refuses (a transmit queue full for a moment): the controller's heartbeat would
    end there, during bring-up or homing, and every drive stop a consumer time later. So
    there a thread of ours sends it (`PeriodicFrame`).
    """
    if type(bus)._send_periodic_internal is not can.BusABC._send_periodic_internal:
        return bus.send_periodic(message, period)
    return PeriodicFrame(bus, message, period)


class PeriodicFrame:
    """A frame sent every period on absolute deadlines by a thread of its own; a frame the bus
    refuses is logged and the next goes out on time. A bus that refuses them for longer than
    the drives' heartbeat consumer time still stops the drives: that is the watchdog's job."""

    def __init__(self, bus: can.BusABC, message: can.Message, period: float):
        self.refused = 0
        self._stopped = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(bus, message, period), daemon=True,
                                        name=f"periodic frame 0x{message.arbitration_id:03X}")
        self._thread.start()

    def _run(self, bus: can.BusABC, message: can.Message, period: float) -> None:
        due = time.monotonic()
        while not self._stopped.is_set():
            try:
                bus.send(message)
            except can.CanError as exc:
                self.refused += 1
                logger.warning("the bus refused frame 0x%03X (%s); the next goes out in %g s",
                               message.arbitration_id, exc, period)
            due += period
            self._stopped.wait(max(0.0, due - time.monotonic()))

    def stop(self) -> None:
        self._stopped.set()
        self._thread.join()


class DriveError(Exception):
    """A drive did not do what bring-up or bring-down asked of it."""

    def __init__(self, node_id: int, state: str, message: str, what: str = "drive"):
        self.node_id = node_id
        self.state = state
        self.detail = message
        super().__init__(f"{what} {node_id} ({state}): {message}")


def csp_configuration(node_id: int, cycle_time: float, heartbeat_period: float,
                      following_error_window: int) -> tuple[tuple[ds.Entry, int], ...]:
    """The SDO writes that set a drive up for CSP, in order.

    Each PDO is remapped as CiA 301 7.5.2.36 says: destroy it (COB-ID bit 31), set the
    transmission type, set the number of mapped objects to 0, write the entries, set the
    number, create it again. TPDO1 goes out on every SYNC (type 1) and refuses RTR.
    """
    period_value, period_index = ds.interpolation_period(cycle_time)
    heartbeat_ms = round(heartbeat_period * 1000)
    if not 1 <= heartbeat_ms <= 0xFFFF:
        raise ValueError(f"heartbeat period must be 1..65535 ms, got {heartbeat_period!r} s")
    if not 0 <= following_error_window <= 0xFFFFFFFF:
        raise ValueError(f"following error window must be u32 counts, got {following_error_window!r}")
    writes = []
    for cob_id, can_id, flags, transmission_type, count, mapping_index, mapping in (
            (ds.RPDO1_COB_ID, frames.RPDO1 + node_id, 0, ds.RPDO1_TRANSMISSION_TYPE,
             ds.RPDO1_MAPPED_OBJECTS, ds.RPDO1_MAPPING_PARAMETER, ds.RPDO1_MAPPING),
            (ds.TPDO1_COB_ID, frames.TPDO1 + node_id, ds.PDO_NO_RTR, ds.TPDO1_TRANSMISSION_TYPE,
             ds.TPDO1_MAPPED_OBJECTS, ds.TPDO1_MAPPING_PARAMETER, ds.TPDO1_MAPPING)):
        writes += [(cob_id, ds.PDO_INVALID | flags | can_id),
                   (transmission_type, ds.TRANSMISSION_SYNC_EVERY),
                   (count, 0)]
        writes += [(ds.Entry(mapping_index, n, 32), entry.mapping)
                   for n, entry in enumerate(mapping, start=1)]
        writes += [(count, len(mapping)), (cob_id, flags | can_id)]
        if mapping_index == ds.TPDO1_MAPPING_PARAMETER:      # before it is created again
            writes[-2:-2] = [(ds.TPDO1_INHIBIT_TIME, 0), (ds.TPDO1_EVENT_TIMER, 0)]
    writes += [(ds.INTERPOLATION_PERIOD_VALUE, period_value),
               (ds.INTERPOLATION_PERIOD_INDEX, period_index),
               (ds.COMMUNICATION_CYCLE_PERIOD, round(cycle_time * 1e6)),
               (ds.FOLLOWING_ERROR_WINDOW, following_error_window),
               (ds.PRODUCER_HEARTBEAT_TIME, heartbeat_ms)]
    return tuple(writes)


def watchdog_configuration(controller_node_id: int | None,
                           consumer_time: float) -> tuple[tuple[ds.Entry, int], ...]:
    """The SDO writes that make a drive stop by itself when the controller's heartbeat stops:
    heartbeat consumer 1 (0x1016:1) for the controller, 0x6007 (fault) and 0x1029 (NMT
    pre-operational) on a communication error."""
    if controller_node_id is None:
        return ()
    ms = round(consumer_time * 1000)
    if not 1 <= ms <= 0xFFFF:
        raise ValueError(f"heartbeat consumer time must be 1..65535 ms, got {consumer_time!r} s")
    return ((ds.CONSUMER_HEARTBEAT_TIME, controller_node_id << 16 | ms),
            (ds.ABORT_CONNECTION_OPTION, ABORT_CONNECTION),
            (ds.ERROR_BEHAVIOUR, ds.ERROR_BEHAVIOUR_PRE_OPERATIONAL))


def quick_stop_configuration(od: canopen.ObjectDictionary,
                             deceleration: int | None) -> tuple[tuple[ds.Entry, int], ...]:
    """The SDO writes that make a quick stop (the E-stop's) decelerate on the quick stop ramp:
    0x6085 = deceleration (counts/s^2) and, where the drive lets it be written, 0x605A = 6
    (ramp, then hold in QUICK STOP ACTIVE: the controller disables once every axis is at rest).
    A read-only 0x605A is checked by `Cia402Drive.configure` instead."""
    writes = () if deceleration is None else ((ds.QUICK_STOP_DECELERATION, deceleration),)
    if edsfile.has(od, ds.QUICK_STOP_OPTION_CODE) and od.get_variable(*ds.QUICK_STOP_OPTION_CODE[:2]).writable:
        writes += ((ds.QUICK_STOP_OPTION_CODE, ds.QUICK_STOP_RAMP_THEN_HOLD),)
    return writes


def csp_layouts(od: canopen.ObjectDictionary, node_id: int, eds_name: str) -> tuple[PdoLayout, PdoLayout]:
    """RPDO1's and TPDO1's layouts in a drive's object dictionary; a `DriveError` naming
    the object, before anything is written, if its EDS cannot do what CSP needs."""
    missing = [e for e in REQUIRED if not edsfile.has(od, e)]
    if missing:
        raise DriveError(node_id, 'NOT CONFIGURED', f"its EDS {eds_name} has no " + ", ".join(
            f"0x{e.index:04X}:{e.subindex}" for e in missing))
    if not (edsfile.has(od, ds.INTERPOLATION_PERIOD_VALUE) or edsfile.has(od, ds.COMMUNICATION_CYCLE_PERIOD)):
        raise DriveError(node_id, 'NOT CONFIGURED', f"its EDS {eds_name} has neither 0x60C2 "
                         "(interpolation time period) nor 0x1006 (communication cycle period)")
    if edsfile.has(od, ds.SUPPORTED_DRIVE_MODES):
        _check_modes(node_id, 'NOT CONFIGURED', edsfile.value(od, ds.SUPPORTED_DRIVE_MODES), f"its EDS {eds_name}")
    try:
        return PdoLayout.of(od, ds.RPDO1_MAPPING), PdoLayout.of(od, ds.TPDO1_MAPPING)
    except PdoLayoutError as exc:
        raise DriveError(node_id, 'NOT CONFIGURED', f"its EDS {eds_name}: {exc}") from None


def _check_modes(node_id: int, state: str, modes: int, where: str) -> None:
    if not modes >> (ds.MODE_CYCLIC_SYNCHRONOUS_POSITION - 1) & 1:
        raise DriveError(node_id, state, f"{where} says supported drive modes (0x6502) = 0x{modes:08X}: "
                         "no Cyclic Synchronous Position (bit 7)")


class Cia402Drive:
    """One CiA 402 drive in Cyclic Synchronous Position mode, set up by NMT and SDO."""

    def __init__(self, network: canopen.Network, node_id: int, *, cycle_time: float,
                 heartbeat_period: float, following_error_window: int,
                 eds: str | Path = EDS_PATH, timeout: float = 1.0, boot_timeout: float = 5.0,
                 mode_timeout: float = MODE_SWITCH_TIMEOUT, nmt_reset: str = 'communication',
                 controller_node_id: int | None = None, consumer_time: float = 0.3,
                 quick_stop_deceleration: int | None = None):
        """following_error_window: counts (0x6065); timeout: for each state machine walk;
        nmt_reset: 'communication' (default), 'node' or 'none' (see `configure`);
        controller_node_id: whose heartbeat the drive consumes, for consumer_time s;
        quick_stop_deceleration: counts/s^2 (0x6085), None: the drive's own."""
        self.id = node_id
        self.od = _load_eds(eds, node_id)
        self.eds_name = Path(eds).name
        self.nmt_reset = NMT_RESETS[nmt_reset]
        writes = (csp_configuration(node_id, cycle_time, heartbeat_period, following_error_window)
                  + watchdog_configuration(controller_node_id, consumer_time)
                  + quick_stop_configuration(self.od, quick_stop_deceleration))
        self.configuration = tuple((e, v) for e, v in writes if edsfile.has(self.od, e) or e in REQUIRED)
        self.rpdo_layout, self.tpdo_layout = csp_layouts(self.od, node_id, self.eds_name)
        self.timeout = timeout
        self.boot_timeout = boot_timeout
        self.mode_timeout = mode_timeout
        self.node: canopen.RemoteNode = network.add_node(node_id, self.od)
        self.known_state = 'UNKNOWN'        # last NMT or CiA 402 state seen, for errors
        self._booted = threading.Event()
        self.node.nmt.add_heartbeat_callback(self._on_heartbeat)

    def _on_heartbeat(self, nmt_state: int) -> None:
        if nmt_state == ds.NMT_INITIALISING:
            self._booted.set()

    def has(self, entry: ds.Entry) -> bool:
        """Whether the drive has this object (by its EDS)."""
        return edsfile.has(self.od, entry)

    # ------------------------------------------------------------ NMT
    def request_reset(self) -> None:
        """The NMT reset the machine file asks for (none: enter pre-operational)."""
        self._booted.clear()
        if self.nmt_reset is None:
            self.enter_pre_operational()
            self._booted.set()
            return
        self._nmt(self.nmt_reset)
        self.known_state = 'RESETTING'

    def wait_for_boot(self) -> None:
        if not self._booted.wait(self.boot_timeout):
            raise DriveError(self.id, self.known_state,
                             f"no boot-up message within {self.boot_timeout:g} s of the NMT reset")
        self.known_state = 'PRE-OPERATIONAL'

    def start(self) -> None:
        """NMT start: PDOs flow from the next SYNC."""
        self._nmt(ds.NMT_START)

    def enter_pre_operational(self) -> None:
        """NMT enter pre-operational: PDOs stop, SDO still answers."""
        self._nmt(ds.NMT_ENTER_PRE_OPERATIONAL)

    def release_watchdog(self) -> None:
        """Stop consuming the controller's heartbeat (0x1016:1 = 0), where it was asked to: a
        disabled drive the controller leaves on purpose has nothing to fault for."""
        if any(e == ds.CONSUMER_HEARTBEAT_TIME for e, _ in self.configuration):
            self.write(ds.CONSUMER_HEARTBEAT_TIME, 0)

    def _nmt(self, command: int) -> None:
        try:
            self.node.nmt.send_command(command)
        except can.CanError as exc:
            raise DriveError(self.id, self.known_state, f"NMT command 0x{command:02X} not sent: {exc}") from exc

    # ------------------------------------------------------------ SDO
    def read(self, entry: ds.Entry) -> int:
        variable = self.node.object_dictionary.get_variable(entry.index, entry.subindex)
        try:
            return variable.decode_raw(self._sdo(self.node.sdo.upload, entry.index, entry.subindex))
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
            raise DriveError(self.id, self.known_state,
                             f"SDO read of 0x{entry.index:04X}:{entry.subindex} failed: {exc}") from exc

    def write(self, entry: ds.Entry, value: int) -> None:
        variable = self.node.object_dictionary.get_variable(entry.index, entry.subindex)
        try:
            self._sdo(self.node.sdo.download, entry.index, entry.subindex, variable.encode_raw(value))
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
            raise DriveError(self.id, self.known_state,
                             f"SDO write of 0x{entry.index:04X}:{entry.subindex} = 0x{value & 0xFFFFFFFF:X} "
                             f"refused: {exc}") from exc

    def _sdo(self, transfer, *args):
        """An SDO transfer, sent again while the bus refuses its frame (a full transmit queue),
        for `timeout` at most: a quick stop after a burst of refusals still gets through."""
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                return transfer(*args)
            except can.CanError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(SDO_RETRY_PAUSE)

    def configure(self) -> None:
        """Check that the node is a CSP servo, then configure it (NMT pre-operational).

        Reads first (device type, 0x6502, a read-only 0x605A), writing nothing to a drive
        that cannot do CSP or would not ramp on a quick stop; then: every PDO besides RPDO1
        and TPDO1 disabled (COB-ID bit 31), RPDO1 and TPDO1 mapped (`csp_configuration`),
        the heartbeat watchdogs (`watchdog_configuration`), the quick stop ramp
        (`quick_stop_configuration`), each write only where the drive has the object;
        then 0x6060 = CSP, and 0x6061 polled until it shows CSP or `mode_timeout`.
        """
        device_type = self.read(ds.DEVICE_TYPE)
        if device_type & 0xFFFF != ds.DEVICE_PROFILE_DRIVES:
            raise DriveError(self.id, self.known_state,
                             f"device type 0x{device_type:08X} is not a CiA 402 drive")
        _check_modes(self.id, self.known_state, self.read(ds.SUPPORTED_DRIVE_MODES), "0x6502 read from the drive")
        if self.has(ds.QUICK_STOP_OPTION_CODE) and all(e != ds.QUICK_STOP_OPTION_CODE for e, _ in self.configuration):
            code = self.read(ds.QUICK_STOP_OPTION_CODE)
            if code not in ds.QUICK_STOP_RAMPS:
                raise DriveError(self.id, self.known_state, f"quick stop option code (0x605A, read-only) is {code}: "
                                 "an E-stop would not decelerate on the quick stop ramp (0x6085), as codes "
                                 f"{' and '.join(map(str, ds.QUICK_STOP_RAMPS))} do")
        logger.info("drive %d: vendor 0x%08X product 0x%08X", self.id,
                    self.read(ds.VENDOR_ID) if self.has(ds.VENDOR_ID) else 0,
                    self.read(ds.PRODUCT_CODE) if self.has(ds.PRODUCT_CODE) else 0)
        for pdo in edsfile.pdos(self.od):
            if pdo.number == 1:
                continue
            cob_id = pdo.entry(ds.PDO_COB_ID, 32)
            value = self.read(cob_id)
            if not value & ds.PDO_INVALID:
                self.write(cob_id, value | ds.PDO_INVALID)
                logger.info("drive %d: %s disabled", self.id, pdo.name)
        for entry, value in self.configuration:
            self.write(entry, value)
        self.set_mode(ds.MODE_CYCLIC_SYNCHRONOUS_POSITION)

    def set_mode(self, mode: int) -> None:
        """0x6060 = mode, then 0x6061 polled until it shows it, `mode_timeout` at most."""
        self.write(ds.MODES_OF_OPERATION, mode)
        deadline = time.monotonic() + self.mode_timeout
        while (shown := self.read(ds.MODES_OF_OPERATION_DISPLAY)) != mode:
            if time.monotonic() > deadline:
                name = "CSP" if mode == ds.MODE_CYCLIC_SYNCHRONOUS_POSITION else f"mode {mode}"
                raise DriveError(self.id, self.known_state, f"modes of operation display (0x6061) is "
                                 f"{shown}, not {name}, {self.mode_timeout:g} s after 0x6060 = {mode}")
            time.sleep(0.002)

    def position(self) -> int:
        """Position actual value (0x6064), counts."""
        return self.read(ds.POSITION_ACTUAL_VALUE)

    def state(self) -> str:
        """CiA 402 state, from the statusword read by SDO."""
        self.known_state = ds.state_of(self.read(ds.STATUSWORD))
        return self.known_state

    # ------------------------------------------------------------ CiA 402
    def enable(self, target_position: int) -> None:
        """Hold target_position (counts; the actual one), then walk to OPERATION ENABLED."""
        self.write(ds.TARGET_POSITION, target_position)
        self._walk(ds.ENABLE_PATH, 'OPERATION ENABLED')

    def disable(self) -> None:
        """Walk to SWITCH ON DISABLED (a FAULT is logged, then reset)."""
        self._walk(ds.DISABLE_PATH, 'SWITCH ON DISABLED')

    def quick_stop(self) -> None:
        """Controlword quick stop by SDO: OPERATION ENABLED -> QUICK STOP ACTIVE.

        RPDOs still carrying enable operation would enable the drive again on the next
        SYNC (transition 16): stop sending them first.
        """
        self.write(ds.CONTROLWORD, ds.CW_QUICK_STOP)

    def _walk(self, path: dict[str, tuple[int, ...]], target: str) -> None:
        deadline = time.monotonic() + self.timeout
        commanded = None
        while (state := self.state()) != target:
            if time.monotonic() > deadline:
                detail = f", error code 0x{self._error_code():04X}" if state == 'FAULT' and self.has(ds.ERROR_CODE) else ""
                raise DriveError(self.id, state,
                                 f"did not reach {target} within {self.timeout:g} s{detail}")
            if state == commanded:               # written already: the drive is on its way
                time.sleep(0.001)
                continue
            if state == 'FAULT':
                logger.warning("drive %d: resetting FAULT%s", self.id,
                               f", error code 0x{self._error_code():04X}" if self.has(ds.ERROR_CODE) else "")
            for controlword in path.get(state, ()):
                self.write(ds.CONTROLWORD, controlword)
            commanded = state


    def _error_code(self) -> int:
        """0x603F, or 0 if the drive will not tell (the reset goes ahead all the same)."""
        try:
            return self.read(ds.ERROR_CODE)
        except DriveError:
            return 0


def _load_eds(path: str | Path, node_id: int) -> canopen.ObjectDictionary:
    try:
        return edsfile.load(path, node_id)
    except edsfile.EdsError as exc:
        raise DriveError(node_id, 'NOT CONFIGURED', str(exc)) from None


class DriveGroup:
    """The machine's drives, brought up and down together over one shared python-can bus.

    The bus stays the caller's: the group attaches a canopen.Network to it (whose
    notifier thread receives for SDO, NMT, EMCY, heartbeats and `feedback`), and the
    cyclic loop sends on it directly. Also a context manager (open/close).
    """

    def __init__(self, bus: can.BusABC, node_ids: Sequence[int], *, cycle_time: float,
                 heartbeat_period: float, following_error_windows: Sequence[int],
                 eds: str | Path | Sequence[str | Path] = EDS_PATH, timeout: float = 1.0,
                 boot_timeout: float = 5.0, mode_timeout: float = MODE_SWITCH_TIMEOUT,
                 nmt_reset: str = 'communication', controller_node_id: int | None = None,
                 controller_heartbeat_period: float = 0.1,
                 quick_stop_decelerations: Sequence[int | None] | None = None,
                 outputs: Sequence[Output] = ()):
        """following_error_windows: counts, one per node (0x6065); eds: one file for all
        drives or one per drive; controller_node_id: the id the controller's heartbeat
        (every controller_heartbeat_period s) goes out with, which each drive consumes
        with a consumer time of HEARTBEAT_TIMEOUT_PERIODS periods (None: no watchdog);
        quick_stop_decelerations: counts/s^2, one per node (0x6085; None: the drives' own);
        outputs: the tool signals wired to output bits (see `orthoglide.drivers.outputs`)."""
        if len(following_error_windows) != len(node_ids):
            raise ValueError(f"{len(following_error_windows)} following error windows "
                             f"for {len(node_ids)} drives")
        decelerations = [None] * len(node_ids) if quick_stop_decelerations is None else list(quick_stop_decelerations)
        if len(decelerations) != len(node_ids):
            raise ValueError(f"{len(decelerations)} quick stop decelerations for {len(node_ids)} drives")
        files = [eds] * len(node_ids) if isinstance(eds, (str, Path)) else list(eds)
        if len(files) != len(node_ids):
            raise ValueError(f"{len(files)} EDS files for {len(node_ids)} drives")
        self.bus = bus
        self.node_ids = tuple(node_ids)
        self.cycle_time = cycle_time
        self.heartbeat_period = heartbeat_period
        self.controller_node_id = controller_node_id
        self.controller_heartbeat_period = controller_heartbeat_period
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = _NOTIFIER_CYCLE
        self.drives = tuple(
            Cia402Drive(self.network, node_id, cycle_time=cycle_time, heartbeat_period=heartbeat_period,
                        following_error_window=window, eds=path, timeout=timeout,
                        boot_timeout=boot_timeout, mode_timeout=mode_timeout, nmt_reset=nmt_reset,
                        controller_node_id=controller_node_id,
                        consumer_time=HEARTBEAT_TIMEOUT_PERIODS * controller_heartbeat_period,
                        quick_stop_deceleration=deceleration)
            for node_id, window, path, deceleration in zip(self.node_ids, following_error_windows, files,
                                                           decelerations))
        self.rpdo_layout, self.tpdo_layout = self.drives[0].rpdo_layout, self.drives[0].tpdo_layout
        for drive in self.drives:
            if drive.rpdo_layout != self.rpdo_layout or drive.tpdo_layout.dtype != self.tpdo_layout.dtype:
                raise DriveError(drive.id, 'NOT CONFIGURED', "its EDS types the CSP objects differently "
                                 f"from drive {self.drives[0].id}'s")
        self.outputs = OutputNodes(self.network, outputs, self.node_ids)
        self.output_answers = OutputAnswers({o.node_id for o in outputs})
        self._output_watchdog = (watchdog_configuration(
            controller_node_id, HEARTBEAT_TIMEOUT_PERIODS * controller_heartbeat_period)[0]
            if controller_node_id is not None else None)
        self._heartbeat = None                          # the controller's heartbeat task while it runs
        self._retry_until = 0.0
        self.send_retries = 0           # cyclic frames sent again after the bus refused them
        self.feedback = Feedback(self.node_ids, self.tpdo_layout)
        self.faults = Faults(self.node_ids, HEARTBEAT_TIMEOUT_PERIODS * heartbeat_period)
        self.sync = frames.sync_message()
        for drive in self.drives:
            drive.node.emcy.add_callback(lambda emcy, n=drive.id: self.faults.on_emcy(n, emcy))
            drive.node.nmt.add_heartbeat_callback(lambda state, n=drive.id: self.faults.on_heartbeat(n, state))
        self.network.listeners.append(self.feedback)
        self._rpdo = np.zeros(len(self.drives), self.rpdo_layout.dtype)        # the cyclic frames' payloads
        self._rpdo_view = memoryview(self._rpdo.view(np.uint8))
        n = self.rpdo_layout.nbytes
        self._rpdo_bytes = [(n * i, n * (i + 1)) for i in range(len(self.drives))]
        self._rpdo_messages = [frames.message(frames.RPDO1 + node_id, bytes(n)) for node_id in self.node_ids]
        self._tpdo_nodes = {frames.TPDO1 + node_id: node_id for node_id in self.node_ids}
        self._emcy_nodes = {frames.EMCY + node_id: node_id for node_id in self.node_ids}
        self._heartbeat_nodes = {frames.HEARTBEAT + node_id: node_id for node_id in self.node_ids}
        self._heartbeat_message = (frames.message(frames.HEARTBEAT + controller_node_id,
                                                  frames.encode_heartbeat(ds.NMT_OPERATIONAL))
                                   if controller_node_id is not None else None)
        self._heartbeat_every = 0
        self._cycles, self._beat_period = 0, -1
        # A cycle's frames, in order, for a bus that sends several as one (`send_burst`, the local bus's)
        self._send_burst = getattr(bus, "send_burst", None)
        self._cycle_frames = (*self._rpdo_messages, self.sync)
        self._beating_frames = self._cycle_frames + ((self._heartbeat_message,)
                                                     if self._heartbeat_message is not None else ())
        # ... and for a bus of packed can_frames, the same frames packed, the payloads a view of them
        self._send_frames = getattr(bus, "send_frames", None)
        self._read_frames = getattr(bus, "read_frames", None)
        self._packed = np.zeros((len(self._beating_frames), FRAME_BYTES), np.uint8)
        for row, msg in zip(self._packed, self._beating_frames):
            FRAME.pack_into(row, 0, msg.arbitration_id, len(msg.data), bytes(msg.data))
        packed_rpdo = np.ndarray((len(self.drives),), self.rpdo_layout.dtype, self._packed, 8, (FRAME_BYTES,))
        self._packed_controlword = packed_rpdo["controlword"]
        self._controlword = None                                        # what they hold (None: not yet written)
        self._packed_target = packed_rpdo["target_position"]
        self._packed_cycle = self._packed[:len(self._cycle_frames)]
        self._received = np.zeros((RECEIVE_PACKETS * MAX_PACKET // FRAME_BYTES, FRAME_BYTES), np.uint8)
        self._received_bytes = memoryview(self._received).cast("B")
        self._received_kinds = {
            **{frames.TPDO1 + n: (_TPDO, i) for i, n in enumerate(self.node_ids)},
            **{frames.EMCY + n: (_EMCY, n) for n in self.node_ids},
            **{frames.HEARTBEAT + n: (_HEARTBEAT, n) for n in self.node_ids},
            **{cob: (_OUTPUT, None) for cob in self.output_answers.cob_ids}}

    def frames_per_cycle(self) -> tuple:
        """Every frame this configuration puts on the bus, per cycle (see `busload.csp_frames`)."""
        from .busload import csp_frames
        return csp_frames(len(self.drives), self.cycle_time, drive_heartbeat_period=self.heartbeat_period,
                          controller_heartbeat_period=(self.controller_heartbeat_period
                                                       if self.controller_node_id is not None else None),
                          rpdo_bytes=self.rpdo_layout.nbytes, tpdo_bytes=self.tpdo_layout.nbytes)

    def open(self, heartbeat: bool = True) -> DriveGroup:
        """Start receiving and, with a controller node id, producing the controller's heartbeat."""
        self.network.notifier = can.Notifier(self.bus, self.network.listeners, self.network.NOTIFIER_CYCLE)
        if heartbeat and self.controller_node_id is not None:
            self._heartbeat = send_periodic(self.bus, self._heartbeat_message, self.controller_heartbeat_period)
        return self

    def close(self) -> None:
        """Stop the heartbeat and receiving; the bus is left open, for its owner to shut down."""
        if self._heartbeat is not None:
            self._heartbeat.stop()
            self._heartbeat = None
        if self.network.notifier is not None:
            self.network.notifier.stop()
            self.network.notifier = None

    def __enter__(self) -> DriveGroup:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def configure(self) -> np.ndarray:
        """NMT-reset (as asked) and configure every drive for CSP; their actual positions (counts).

        Nothing is enabled yet: the caller validates its whole job from these positions
        before `enable`. On failure the drives are left disabled and the DriveError raised.
        """
        try:
            for drive in self.drives:
                drive.request_reset()
            for drive in self.drives:
                drive.wait_for_boot()
            for drive in self.drives:
                drive.configure()
            try:
                self.outputs.configure(self._output_watchdog)
            except OutputError as exc:
                raise DriveError(exc.node_id, 'NOT CONFIGURED', exc.detail, "output node") from None
            return np.array([drive.position() for drive in self.drives], np.int32)
        except DriveError:
            self._each(Cia402Drive.enter_pre_operational, quiet=True)
            raise

    def enable(self, positions: np.ndarray) -> None:
        """Start every drive (NMT operational) and enable it holding `positions` (counts).

        The loop's first targets must be these positions. On failure the drives are
        brought down again and the DriveError raised.
        """
        try:
            for drive in self.drives:
                drive.start()
            for drive, position in zip(self.drives, positions):
                drive.enable(int(position))
        except DriveError:
            self._each(Cia402Drive.disable, Cia402Drive.enter_pre_operational, quiet=True)
            raise
        self.feedback.position_actual_value[:] = positions
        self.faults.arm()
        logger.info("drives %s enabled at %s counts", self.node_ids, np.asarray(positions).tolist())

    def bring_up(self) -> np.ndarray:
        """`configure` then `enable` at the actual positions, which it returns (counts)."""
        positions = self.configure()
        self.enable(positions)
        return positions

    def bring_down(self) -> None:
        """Every tool output off; every drive to SWITCH ON DISABLED, then NMT pre-operational,
        then its watchdog of the controller released (the controller's heartbeat stops when
        it closes); the first error raised, once all of it was tried."""
        self.faults.disarm()
        outputs = None
        try:
            self.outputs.switch_off()
        except OutputError as exc:
            logger.error("%s", exc)
            outputs = exc
        self._each(Cia402Drive.disable, Cia402Drive.enter_pre_operational, Cia402Drive.release_watchdog)
        if outputs is not None:
            raise DriveError(outputs.node_id, 'OUTPUTS ON', outputs.detail, "output node")

    def quick_stop(self) -> None:
        """Quick stop every drive by SDO (stop sending enabling RPDOs first)."""
        self._each(Cia402Drive.quick_stop)

    # ------------------------------------------------------------ the cyclic phase
    @contextmanager
    def cyclic(self):
        """The cyclic phase: the caller's thread alone on the bus, no thread of python-can's or canopen's.

        canopen's notifier (which receives for SDO, EMCY and heartbeats) and python-can's
        heartbeat task stop; the loop reads the bus itself (`receive`) and sends the
        controller's heartbeat with its cycles (`send_targets`), so a stalled loop is seen
        by the drives' heartbeat consumers. Both are started again afterwards, for the
        quick stop and bring-down by SDO.
        """
        heartbeat = self._heartbeat is not None
        self.close()
        self._cycles, self._beat_period = 0, -1
        self._heartbeat_every = (max(1, round(self.controller_heartbeat_period / self.cycle_time))
                                 if heartbeat else 0)
        try:
            yield self
        finally:
            self._heartbeat_every = 0
            self.open(heartbeat=heartbeat)

    def send_targets(self, targets: np.ndarray, controlword: int = ds.CW_ENABLE_OPERATION,
                     cycle: int | None = None) -> None:
        """One cycle on the bus: every drive's RPDO1 carrying its target (counts), SYNC, and
        every `controller_heartbeat_period` the controller's heartbeat.

        `cycle` is the cycle's index on the clock's grid (None: the calls are counted): the
        heartbeat goes out in the first cycle sent of each heartbeat period, so a loop that
        misses cycles still beats at the period, and one that stalls does not beat at all.

        Where the bus offers `send_burst` the cycle's frames go as one burst (one system call
        on the local bus), else one by one. A frame (or burst) the bus refuses with
        `can.CanOperationError` (on SocketCAN: ENOBUFS, or "Transmit buffer full", when the
        adapter's transmit queue is full) is sent again every `SEND_RETRY_PAUSE` until
        `SEND_RETRY_FRACTION` of a cycle has passed since the cycle's first refusal (and
        `SEND_RETRY_TRIES` times at least), then the error is raised: the queue drains at
        the bus's pace, so a short burst is absorbed within the cycle, a dead bus is a fault.
        """
        self._retry_until = 0.0
        beat = False
        if self._heartbeat_every:
            period = (self._cycles if cycle is None else cycle) // self._heartbeat_every
            beat = period != self._beat_period
        if self._send_frames is not None:
            if controlword != self._controlword:          # the frames keep it: written when it changes
                self._packed_controlword.fill(controlword)
                self._controlword = controlword
            self._packed_target[:] = targets
            self._send(self._send_frames, self._packed if beat else self._packed_cycle)
            if self._heartbeat_every:
                self._beat_period = period
                self._cycles += 1
            return
        payload = self._rpdo
        payload["controlword"] = controlword
        payload["target_position"] = targets
        for msg, (start, stop) in zip(self._rpdo_messages, self._rpdo_bytes):
            msg.data = self._rpdo_view[start:stop].tobytes()
        frames = self._beating_frames if beat else self._cycle_frames
        if self._send_burst is not None:
            self._send(self._send_burst, frames)
        else:
            send = self.bus.send
            for msg in frames:
                self._send(send, msg)
        if self._heartbeat_every:
            self._beat_period = period
            self._cycles += 1

    def receive(self) -> None:
        """Everything the bus holds, non-blocking, into `feedback` and `faults` (the cyclic phase's reader).

        Frames of other COB-IDs are other nodes' business and pass, as on a CAN bus; a TPDO1 of
        the wrong length is counted (`feedback.malformed`) and dropped; an EMCY needs its 3
        bytes, a heartbeat its one, an output node's SDO answer goes to `output_answers`.
        """
        if self._read_frames is not None:
            self._receive_packed()
            return
        bus, tpdo, emcy, heartbeat = self.bus, self._tpdo_nodes, self._emcy_nodes, self._heartbeat_nodes
        while (msg := bus.recv(0)) is not None:
            cob = msg.arbitration_id
            if cob in tpdo:
                self.feedback.on_message_received(msg)
            elif cob in emcy and len(msg.data) >= 3:
                code, register = frames.decode_emcy(bytes(msg.data[:8]).ljust(8, b"\0"))
                self.faults.on_emcy_code(emcy[cob], code, register)
            elif cob in heartbeat and msg.data:
                self.faults.on_heartbeat(heartbeat[cob], msg.data[0] & 0x7F)
            elif cob in self.output_answers.cob_ids:
                self.output_answers.on_message(msg)

    def _receive_packed(self) -> None:
        """`receive` on a bus of packed can_frames: what waits, decoded from the tables by COB-ID
        (with its flags: an extended, remote or error frame is no frame of the drives')."""
        while count := self._read_frames(self._received_bytes):
            kinds, feedback, faults = self._received_kinds, self.feedback, self.faults
            with feedback.lock:
                for cob, dlc, data in FRAME.iter_unpack(self._received_bytes[:count * FRAME_BYTES]):
                    kind = kinds.get(cob)
                    if kind is None:
                        continue
                    what, which = kind
                    if what == _TPDO:
                        feedback.put(which, dlc, data)
                    elif what == _EMCY:
                        if dlc >= 3:
                            faults.on_emcy_code(which, *frames.decode_emcy(data))
                    elif what == _HEARTBEAT:
                        if dlc:
                            faults.on_heartbeat(which, data[0] & 0x7F)
                    else:
                        self.output_answers.on_message(can.Message(arbitration_id=cob, data=data[:dlc], check=False))
            if count * FRAME_BYTES <= len(self._received_bytes) - MAX_PACKET:
                return                       # room was left: nothing more was waiting

    def send_outputs(self, writes: Sequence[can.Message]) -> None:
        """A tool event's output writes (`outputs.event_writes`), each to be answered in time."""
        for msg in writes:
            self._send(self.bus.send, msg)
            self.output_answers.sent(msg, time.monotonic())

    def _send(self, send, frames) -> None:
        """`send(frames)`: a frame by `bus.send` or a burst by `bus.send_burst`, with the retry rule."""
        try:
            send(frames)
        except can.CanOperationError as exc:
            self._send_again(send, frames, exc)

    def _send_again(self, send, frames, error: can.CanOperationError) -> None:
        now = time.perf_counter()
        if not self._retry_until:
            self._retry_until = now + SEND_RETRY_FRACTION * self.cycle_time
        tries = 0
        while now < self._retry_until or tries < SEND_RETRY_TRIES:   # a pause may oversleep: try a few anyway
            tries += 1
            time.sleep(SEND_RETRY_PAUSE)
            self.send_retries += 1
            try:
                send(frames)
                return
            except can.CanOperationError as exc:
                error = exc
            now = time.perf_counter()
        raise error

    def reset_feedback(self) -> None:
        """Count TPDOs from here: call before the loop's first SYNC."""
        self.feedback.reset()

    def read_feedback(self, received: np.ndarray, statusword: np.ndarray, position: np.ndarray) -> None:
        """Copy the latest feedback into the caller's arrays (see `Feedback.snapshot`)."""
        self.feedback.snapshot(received, statusword, position)

    def poll_faults(self, now: float) -> str | None:
        """The first fault recorded (EMCY, heartbeat lost, NMT state, an output write), or None."""
        return str(self.faults.first) if self.faults.poll(now) else self.output_answers.poll(now)

    def _each(self, *steps, quiet: bool = False) -> None:
        """Every step on every drive, whatever fails; then the first DriveError, unless quiet."""
        errors = []
        for step in steps:
            for drive in self.drives:
                try:
                    step(drive)
                except DriveError as exc:
                    logger.error("%s", exc)
                    errors.append(exc)
        if errors and not quiet:
            raise errors[0]
