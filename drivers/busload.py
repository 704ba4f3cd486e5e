"""Worst-case CAN bus load of the cyclic frame set, and the refusal when it is too high.

The CSP loop puts a fixed set of frames on the bus every cycle; if they do not fit in the
cycle with margin, TPDOs arrive after the next SYNC and the loop reads stale feedback. This
module owns the arithmetic, so that `check`, `run`, the drive layer and the tests count
bits the same way, and the check that refuses a job before it starts.

Frame length is the classical CAN 2.0A worst case (11-bit identifier, data frame of n bytes,
maximum bit stuffing, 3-bit interframe space included)::

    47 + 8 n + floor((33 + 8 n) / 4) bits

Every frame the configuration puts on the bus is counted, as (payload bytes, frames per
cycle): SYNC, each drive's RPDO1 and TPDO1 once per cycle, and the heartbeats (each drive's
and the controller's) prorated by their period. Bring-up disables every other PDO a drive
has, so nothing else is cyclic. EMCY and SDO traffic (sporadic), error frames and
retransmissions are not counted: that is what the margin under the ceiling is for.
"""

from __future__ import annotations

import math
from typing import Iterable, Union

#: One frame once per cycle (its payload bytes), or (payload bytes, frames per cycle).
Frames = Iterable[Union[int, tuple[int, float]]]

DEFAULT_CEILING = 0.70
MAX_CLASSICAL_BITRATE = 1_000_000        # bit/s, the highest classical CAN bitrate

from .frames import RPDO1_LAYOUT, TPDO1_LAYOUT

SYNC_BYTES = 0                            # CiA 301 SYNC without counter
RPDO1_BYTES = RPDO1_LAYOUT.nbytes         # controlword (0x6040) + target position (0x607A)
TPDO1_BYTES = TPDO1_LAYOUT.nbytes         # statusword (0x6041) + position actual (0x6064)
HEARTBEAT_BYTES = 1                       # the NMT state


class BusLoadError(ValueError):
    """The cyclic frame set takes more of the bus than the ceiling allows."""


def frame_bits(n_bytes: int) -> int:
    """Worst-case bits on the wire of one 11-bit-identifier data frame of ``n_bytes``."""
    if isinstance(n_bytes, bool) or not isinstance(n_bytes, int) or not 0 <= n_bytes <= 8:
        raise ValueError(f"a classical CAN frame carries 0..8 data bytes, got {n_bytes!r}")
    return 47 + 8 * n_bytes + (33 + 8 * n_bytes) // 4


def cycle_bits(frames: Frames) -> float:
    """Worst-case bits of one cycle of these frames (see `Frames`)."""
    return sum(frame_bits(f) if isinstance(f, int) else frame_bits(f[0]) * f[1] for f in frames)


def _capacity(bitrate: float, cycle_time: float) -> float:
    if not bitrate > 0:
        raise ValueError(f"bitrate must be > 0 bit/s, got {bitrate!r}")
    if not cycle_time > 0:
        raise ValueError(f"cycle time must be > 0 s, got {cycle_time!r}")
    return bitrate * cycle_time


def load(frames: Frames, bitrate: float, cycle_time: float) -> float:
    """Worst-case fraction of the bus the frames take every ``cycle_time`` s at ``bitrate``."""
    return cycle_bits(frames) / _capacity(bitrate, cycle_time)


def check_load(frames: Frames, bitrate: float, cycle_time: float,
               ceiling: float = DEFAULT_CEILING) -> float:
    """Return the worst-case load, or raise `BusLoadError` if it is above ``ceiling``.

    The message gives the bits per cycle, the load, the ceiling and what would fit: the
    shortest cycle time at this bitrate, the lowest bitrate at this cycle time (noting when
    that is beyond classical CAN), and how many bits must go.
    """
    if not 0 < ceiling <= 1:
        raise ValueError(f"ceiling must be within (0, 1], got {ceiling!r}")
    sizes = tuple(frames)
    bits = cycle_bits(sizes)
    capacity = _capacity(bitrate, cycle_time)
    fraction = bits / capacity
    if bits <= ceiling * capacity * (1 + 1e-12):    # at the ceiling exactly is allowed
        return fraction
    budget = math.floor(ceiling * capacity * (1 + 1e-12))
    bits = math.ceil(bits - 1e-9)
    min_cycle_us = math.ceil(bits / (bitrate * ceiling) * 1e6 - 1e-6)
    min_bitrate = math.ceil(bits / (cycle_time * ceiling) - 1e-6)
    beyond = (f", beyond the {MAX_CLASSICAL_BITRATE // 1000} kbit/s of classical CAN"
              if min_bitrate > MAX_CLASSICAL_BITRATE else "")
    raise BusLoadError(
        f"worst-case bus load {fraction * 100:.1f} % is above the {ceiling * 100:g} % ceiling: "
        f"{len(sizes)} frames take {bits} bits per {cycle_time * 1e3:g} ms cycle at {bitrate / 1000:g} kbit/s, "
        f"the ceiling allows {budget}. It fits with a cycle time of at least "
        f"{min_cycle_us / 1000:g} ms, or a bitrate of at least {min_bitrate} bit/s"
        f"{beyond}, or {bits - budget} fewer bits per cycle."
    )


def csp_payload_sizes(n_drives: int, rpdo_bytes: int = RPDO1_BYTES,
                      tpdo_bytes: int = TPDO1_BYTES) -> tuple[int, ...]:
    """Payload sizes of the frames sent every cycle: SYNC, then an RPDO1 and a TPDO1 per drive."""
    if n_drives < 0:
        raise ValueError(f"number of drives must be >= 0, got {n_drives}")
    return (SYNC_BYTES,) + (rpdo_bytes,) * n_drives + (tpdo_bytes,) * n_drives


def csp_frames(n_drives: int, cycle_time: float, *, drive_heartbeat_period: float,
               controller_heartbeat_period: float | None, rpdo_bytes: int = RPDO1_BYTES,
               tpdo_bytes: int = TPDO1_BYTES) -> tuple[int | tuple[int, float], ...]:
    """Every frame a CSP configuration puts on the bus, per cycle, heartbeats included."""
    heartbeats = [(HEARTBEAT_BYTES, cycle_time / drive_heartbeat_period)] * n_drives
    if controller_heartbeat_period is not None:
        heartbeats.append((HEARTBEAT_BYTES, cycle_time / controller_heartbeat_period))
    return csp_payload_sizes(n_drives, rpdo_bytes, tpdo_bytes) + tuple(heartbeats)


__all__ = ["BusLoadError", "DEFAULT_CEILING", "frame_bits", "cycle_bits", "load", "check_load",
           "csp_payload_sizes", "csp_frames"]
