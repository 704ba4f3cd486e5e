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

The cyclic hot path stays out of canopen: the loop sends `frames.Rpdo1Stream` frames
and the SYNC straight through python-can. Sketch (`bus` is the bus given to the group):

    counts = group.bring_up()                     # actual positions; the first targets
    streams = group.streams(targets)              # (N, drives) int32, before the job
    group.feedback.reset()                        # TPDO k answers SYNC k
    for k in range(N):
        ...wait for the cycle's start...
        for stream in streams:
            bus.send(stream.frame(k))
        bus.send(group.sync)
        if group.faults.poll(time.monotonic()):   # int: faults recorded so far
            ...stop: group.faults.first says which drive and why...
        ...check group.feedback.received_cycle and .position_actual_value...
    group.bring_down()
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Sequence

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from . import EDS_PATH
from . import cia402 as ds
from . import frames
from .feedback import HEARTBEAT_TIMEOUT_PERIODS, Faults, Feedback

logger = logging.getLogger(__name__)

_NOTIFIER_CYCLE = 0.02             # s: longest receive wait, so that close() is prompt


class DriveError(Exception):
    """A drive did not do what bring-up or bring-down asked of it."""

    def __init__(self, node_id: int, state: str, message: str):
        self.node_id = node_id
        self.state = state
        super().__init__(f"drive {node_id} ({state}): {message}")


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
    writes += [(ds.MODES_OF_OPERATION, ds.MODE_CYCLIC_SYNCHRONOUS_POSITION),
               (ds.INTERPOLATION_PERIOD_VALUE, period_value),
               (ds.INTERPOLATION_PERIOD_INDEX, period_index),
               (ds.FOLLOWING_ERROR_WINDOW, following_error_window),
               (ds.PRODUCER_HEARTBEAT_TIME, heartbeat_ms)]
    return tuple(writes)


class Cia402Drive:
    """One CiA 402 drive in Cyclic Synchronous Position mode, set up by NMT and SDO."""

    def __init__(self, network: canopen.Network, node_id: int, *, cycle_time: float,
                 heartbeat_period: float, following_error_window: int,
                 eds: str | Path = EDS_PATH, timeout: float = 1.0, boot_timeout: float = 5.0):
        """following_error_window: counts (0x6065); timeout: for each state machine walk."""
        self.id = node_id
        self.configuration = csp_configuration(node_id, cycle_time, heartbeat_period,
                                               following_error_window)
        self.timeout = timeout
        self.boot_timeout = boot_timeout
        self.node: canopen.RemoteNode = network.add_node(node_id, str(eds))
        self.known_state = 'UNKNOWN'        # last NMT or CiA 402 state seen, for errors
        self._booted = threading.Event()
        self.node.nmt.add_heartbeat_callback(self._on_heartbeat)

    def _on_heartbeat(self, nmt_state: int) -> None:
        if nmt_state == ds.NMT_INITIALISING:
            self._booted.set()

    # ------------------------------------------------------------ NMT
    def request_reset(self) -> None:
        """NMT reset node; `wait_for_boot` then waits for its boot-up message."""
        self._booted.clear()
        self.node.nmt.send_command(ds.NMT_RESET_NODE)
        self.known_state = 'RESETTING'

    def wait_for_boot(self) -> None:
        if not self._booted.wait(self.boot_timeout):
            raise DriveError(self.id, self.known_state,
                             f"no boot-up message within {self.boot_timeout:g} s of reset node")
        self.known_state = 'PRE-OPERATIONAL'

    def start(self) -> None:
        """NMT start: PDOs flow from the next SYNC."""
        self.node.nmt.send_command(ds.NMT_START)

    def enter_pre_operational(self) -> None:
        """NMT enter pre-operational: PDOs stop, SDO still answers."""
        self.node.nmt.send_command(ds.NMT_ENTER_PRE_OPERATIONAL)

    # ------------------------------------------------------------ SDO
    def read(self, entry: ds.Entry) -> int:
        variable = self.node.object_dictionary.get_variable(entry.index, entry.subindex)
        try:
            return variable.decode_raw(self.node.sdo.upload(entry.index, entry.subindex))
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise DriveError(self.id, self.known_state,
                             f"SDO read of 0x{entry.index:04X}:{entry.subindex} failed: {exc}") from exc

    def write(self, entry: ds.Entry, value: int) -> None:
        variable = self.node.object_dictionary.get_variable(entry.index, entry.subindex)
        try:
            self.node.sdo.download(entry.index, entry.subindex, variable.encode_raw(value))
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise DriveError(self.id, self.known_state,
                             f"SDO write of 0x{entry.index:04X}:{entry.subindex} = 0x{value & 0xFFFFFFFF:X} "
                             f"refused: {exc}") from exc

    def configure(self) -> None:
        """Check that the node is a CSP servo, then write `csp_configuration` (pre-operational)."""
        device_type = self.read(ds.DEVICE_TYPE)
        if device_type & 0xFFFF != ds.DEVICE_PROFILE_DRIVES:
            raise DriveError(self.id, self.known_state,
                             f"device type 0x{device_type:08X} is not a CiA 402 drive")
        if not self.read(ds.SUPPORTED_DRIVE_MODES) >> (ds.MODE_CYCLIC_SYNCHRONOUS_POSITION - 1) & 1:
            raise DriveError(self.id, self.known_state, "does not support Cyclic Synchronous Position")
        logger.info("drive %d: vendor 0x%08X product 0x%08X", self.id,
                    self.read(ds.VENDOR_ID), self.read(ds.PRODUCT_CODE))
        for entry, value in self.configuration:
            self.write(entry, value)
        mode = self.read(ds.MODES_OF_OPERATION_DISPLAY)
        if mode != ds.MODE_CYCLIC_SYNCHRONOUS_POSITION:
            raise DriveError(self.id, self.known_state, f"modes of operation display is {mode}, not CSP")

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
                detail = f", error code 0x{self.read(ds.ERROR_CODE):04X}" if state == 'FAULT' else ""
                raise DriveError(self.id, state,
                                 f"did not reach {target} within {self.timeout:g} s{detail}")
            if state == commanded:               # written already: the drive is on its way
                time.sleep(0.001)
                continue
            if state == 'FAULT':
                logger.warning("drive %d: resetting FAULT, error code 0x%04X", self.id,
                               self.read(ds.ERROR_CODE))
            for controlword in path.get(state, ()):
                self.write(ds.CONTROLWORD, controlword)
            commanded = state


class DriveGroup:
    """The machine's drives, brought up and down together over one shared python-can bus.

    The bus stays the caller's: the group attaches a canopen.Network to it (whose
    notifier thread receives for SDO, NMT, EMCY, heartbeats and `feedback`), and the
    cyclic loop sends on it directly. Also a context manager (open/close).
    """

    def __init__(self, bus: can.BusABC, node_ids: Sequence[int], *, cycle_time: float,
                 heartbeat_period: float, following_error_windows: Sequence[int],
                 eds: str | Path = EDS_PATH, timeout: float = 1.0, boot_timeout: float = 5.0):
        """following_error_windows: counts, one per node (0x6065)."""
        if len(following_error_windows) != len(node_ids):
            raise ValueError(f"{len(following_error_windows)} following error windows "
                             f"for {len(node_ids)} drives")
        self.bus = bus
        self.node_ids = tuple(node_ids)
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = _NOTIFIER_CYCLE
        self.drives = tuple(
            Cia402Drive(self.network, node_id, cycle_time=cycle_time, heartbeat_period=heartbeat_period,
                        following_error_window=window, eds=eds, timeout=timeout,
                        boot_timeout=boot_timeout)
            for node_id, window in zip(self.node_ids, following_error_windows))
        self.feedback = Feedback(self.node_ids)
        self.faults = Faults(self.node_ids, HEARTBEAT_TIMEOUT_PERIODS * heartbeat_period)
        self.sync = frames.sync_message()
        for drive in self.drives:
            drive.node.emcy.add_callback(lambda emcy, n=drive.id: self.faults.on_emcy(n, emcy))
            drive.node.nmt.add_heartbeat_callback(lambda state, n=drive.id: self.faults.on_heartbeat(n, state))
        self.network.listeners.append(self.feedback)

    def open(self) -> DriveGroup:
        self.network.connect()          # only starts the notifier: the bus is already open
        return self

    def close(self) -> None:
        """Stop receiving; the bus is left open, for its owner to shut down."""
        if self.network.notifier is not None:
            self.network.notifier.stop()
            self.network.notifier = None

    def __enter__(self) -> DriveGroup:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def configure(self) -> np.ndarray:
        """Reset and configure every drive for CSP; their actual positions (counts), by SDO.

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
        """Every drive to SWITCH ON DISABLED, then NMT pre-operational; the first error raised."""
        self.faults.disarm()
        self._each(Cia402Drive.disable, Cia402Drive.enter_pre_operational)

    def quick_stop(self) -> None:
        """Quick stop every drive by SDO (stop sending enabling RPDOs first)."""
        self._each(Cia402Drive.quick_stop)

    def streams(self, target_positions: np.ndarray,
                controlword: int = ds.CW_ENABLE_OPERATION) -> tuple[frames.Rpdo1Stream, ...]:
        """RPDO1 frames of a whole job: target_positions is (cycles, drives) counts."""
        targets = np.asarray(target_positions)
        if targets.ndim != 2 or targets.shape[1] != len(self.drives):
            raise ValueError(f"target positions must be (cycles, {len(self.drives)}), got {targets.shape}")
        return tuple(frames.Rpdo1Stream(node_id, targets[:, i], controlword)
                     for i, node_id in enumerate(self.node_ids))

    # ------------------------------------------------------------ what the cyclic loop calls
    def load(self, target_positions: np.ndarray, controlword: int = ds.CW_ENABLE_OPERATION) -> None:
        """Encode the RPDO1 frames of (cycles, drives) target counts for `send_cycle` (before the loop)."""
        self._streams = self.streams(target_positions, controlword)

    def send_cycle(self, row: int) -> None:
        """One cycle on the bus: every drive's RPDO1 of `row` of the loaded targets, then SYNC."""
        send = self.bus.send
        for stream in self._streams:
            send(stream.frame(row))
        send(self.sync)

    def reset_feedback(self) -> None:
        """Count TPDOs from here: call before the loop's first SYNC."""
        self.feedback.reset()

    def read_feedback(self, received: np.ndarray, statusword: np.ndarray, position: np.ndarray) -> None:
        """Copy the latest feedback into the caller's arrays (see `Feedback.snapshot`)."""
        self.feedback.snapshot(received, statusword, position)

    def poll_faults(self, now: float) -> str | None:
        """The first fault recorded (EMCY, heartbeat lost, NMT state), or None."""
        return str(self.faults.first) if self.faults.poll(now) else None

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
