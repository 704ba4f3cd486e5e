"""Referencing a drive in CiA 402 homing mode (6), and asking a drive whether it is referenced.

A drive with an incremental encoder knows where it is only after homing: the drive
itself runs the homing method (0x6098) at its speeds (0x6099) and acceleration (0x609A),
and at the home point its position actual value becomes the home offset (0x607C). The
controller starts it (controlword bit 4), watches it by SDO and stops it if it goes
wrong. Whether a drive is referenced is what the drive says in homing mode: statusword
bit 12 (homing attained) without bit 13 (homing error), read by `attained`, which the
bring-up of a job asks of every drive that needs homing before anything is enabled.

Everything here talks to one `drive.Cia402Drive`, by SDO, outside the cyclic loop.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from . import cia402 as ds
from . import eds as edsfile
from .drive import Cia402Drive, DriveError

logger = logging.getLogger(__name__)

#: Objects a drive must have to be homed by the controller.
REQUIRED = (ds.HOME_OFFSET, ds.HOMING_METHOD, ds.HOMING_SPEED_SWITCH, ds.HOMING_SPEED_ZERO,
            ds.HOMING_ACCELERATION)
POLL_PERIOD = 0.01          # s between two looks at a homing drive


@dataclass(frozen=True)
class Homing:
    """What homing writes to one drive, in its own units (counts, counts/s, counts/s^2)."""

    method: int                  # 0x6098, one of cia402.HOMING_METHODS
    offset: int                  # 0x607C: the position actual value at the home point
    speeds: tuple[int, int]      # 0x6099: search for the switch, search for zero (index or edge)
    acceleration: int            # 0x609A
    travel: int                  # counts: the joint's whole travel, farther than any homing move may go
    timeout: float               # s: the longest homing may take


def check_objects(od, node_id: int, eds_name: str) -> None:
    """A `DriveError` naming the object if the drive's EDS cannot home (before anything is written)."""
    missing = [e for e in REQUIRED if not edsfile.has(od, e)]
    if missing:
        raise DriveError(node_id, 'NOT CONFIGURED', f"its EDS {eds_name} has no " + ", ".join(
            f"0x{e.index:04X}:{e.subindex}" for e in missing) + " (needed for homing)")
    modes = edsfile.value(od, ds.SUPPORTED_DRIVE_MODES) if edsfile.has(od, ds.SUPPORTED_DRIVE_MODES) else 0
    if not modes >> (ds.MODE_HOMING - 1) & 1:
        raise DriveError(node_id, 'NOT CONFIGURED', f"its EDS {eds_name} says supported drive modes (0x6502) = "
                         f"0x{modes:08X}: no Homing Mode (bit 5)")


def attained(drive: Cia402Drive, restore: int | None = None) -> bool:
    """Whether the drive says it is referenced (homing mode, statusword bit 12 and not 13).

    The drive must not be enabled (a mode change under way would stop a move): this is
    refused on an enabled drive. Afterwards 0x6060 is set to `restore` if given.
    """
    state = drive.state()
    if state in ('OPERATION ENABLED', 'QUICK STOP ACTIVE'):
        raise DriveError(drive.id, state, "is enabled: its homing state is not asked while it may move")
    drive.set_mode(ds.MODE_HOMING)
    statusword = drive.read(ds.STATUSWORD)
    if restore is not None:
        drive.set_mode(restore)
    return bool(statusword & ds.SW_HOMING_ATTAINED) and not statusword & ds.SW_HOMING_ERROR


def home(drive: Cia402Drive, homing: Homing) -> int:
    """Home one configured, disabled drive; its position actual value afterwards (counts).

    Writes the homing objects, enters homing mode, enables the drive (NMT start, the CiA
    402 walk), raises controlword bit 4 and watches statusword and position by SDO until
    the drive says homing attained. A fault, a homing error (bit 13), a move farther than
    the joint's whole travel from where it started, or `timeout` stops it: bit 4 low
    (halt), then the drive is disabled, in every case, and a `DriveError` says why.
    """
    for entry, value in ((ds.HOMING_METHOD, homing.method), (ds.HOMING_SPEED_SWITCH, homing.speeds[0]),
                         (ds.HOMING_SPEED_ZERO, homing.speeds[1]), (ds.HOMING_ACCELERATION, homing.acceleration),
                         (ds.HOME_OFFSET, homing.offset)):
        drive.write(entry, value)
    drive.set_mode(ds.MODE_HOMING)
    drive.start()
    start = drive.position()
    drive.enable(start)
    try:
        drive.write(ds.CONTROLWORD, ds.CW_ENABLE_OPERATION | ds.CW_HOMING_START)
        logger.info("drive %d: homing, method %d, from %d counts", drive.id, homing.method, start)
        deadline = time.monotonic() + homing.timeout
        while True:
            position = drive.position()            # before the statusword: a jump to the offset is seen homed
            statusword = drive.read(ds.STATUSWORD)
            state = ds.state_of(statusword)
            if state != 'OPERATION ENABLED':
                error = f", error code 0x{drive.read(ds.ERROR_CODE):04X}" if drive.has(ds.ERROR_CODE) else ""
                raise DriveError(drive.id, state, f"left OPERATION ENABLED while homing{error}")
            if statusword & ds.SW_HOMING_ERROR:
                raise DriveError(drive.id, state, f"homing error (statusword 0x{statusword:04X}): method "
                                 f"{homing.method} could not be done")
            if statusword & ds.SW_HOMING_ATTAINED and statusword & ds.SW_TARGET_REACHED:
                break
            if abs(position - start) > homing.travel:
                raise DriveError(drive.id, state, f"homing moved {position - start} counts from where it started, "
                                 f"more than the joint's whole travel ({homing.travel} counts): halted")
            if time.monotonic() > deadline:
                raise DriveError(drive.id, state, f"homing did not end within {homing.timeout:g} s")
            time.sleep(POLL_PERIOD)
    finally:
        _quietly(drive.write, ds.CONTROLWORD, ds.CW_ENABLE_OPERATION)      # bit 4 low: halt
        _quietly(drive.disable)
    position = drive.position()
    logger.info("drive %d: homed at %d counts", drive.id, position)
    return position


def _quietly(step, *args) -> None:
    """A step of stopping that must not hide the error that made it necessary."""
    try:
        step(*args)
    except DriveError as exc:
        logger.error("%s", exc)
