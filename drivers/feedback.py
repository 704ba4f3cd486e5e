"""What the cyclic loop reads back from the drives each cycle: feedback and faults.

This module owns the two places that the bus thread writes and the loop polls, so that
the loop's per-cycle reads are a few attribute and array reads with no locking:

  - `Feedback`: a python-can listener that decodes every TPDO1 by copying its 6 bytes
    into a record array whose dtype is the PDO's mapping (statusword, position actual
    value), stamped with the loop's cycle count; nothing is allocated per frame beyond
    what python-can does; `put` is the same decoding for a reader without `Message`s
    (the cyclic loop's on the local bus);
  - `Faults`: EMCYs, lost heartbeats (none for `HEARTBEAT_TIMEOUT_PERIODS` producer
    periods) and heartbeats telling another NMT state than OPERATIONAL, each kept as a
    `DriveFault`, with a counter and the first fault for the loop to poll.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Sequence

import can
import numpy as np
from canopen.emcy import EmcyError

from . import cia402 as ds
from . import frames
from .pdo import PdoLayout

logger = logging.getLogger(__name__)

HEARTBEAT_TIMEOUT_PERIODS = 3      # heartbeat consumer time, in producer periods


@dataclass(frozen=True)
class DriveFault:
    """One fault of one drive, as the bus told it."""

    node_id: int
    source: str         # 'emcy', 'heartbeat' (none for too long) or 'nmt' (unexpected state)
    code: int           # EMCY error code; a lost heartbeat is 0x8130, an NMT state 0x8100
    register: int       # error register (0x1001) from the EMCY, else 0
    time: float         # time.monotonic() when recorded

    def __str__(self) -> str:
        name = ds.EMCY_NAMES.get(self.code, "manufacturer or unlisted")
        return f"drive {self.node_id}: {self.source} 0x{self.code:04X} ({name})"


class Faults:
    """Faults of a group of drives: written by the bus thread, polled by the cyclic loop.

    `count` and `first` are plain attributes, cheap to read every cycle; `poll(now)`
    also looks for heartbeats overdue by `heartbeat_timeout` (only while armed).
    """

    def __init__(self, node_ids: Sequence[int], heartbeat_timeout: float):
        self.heartbeat_timeout = heartbeat_timeout
        self.count = 0
        self.first: DriveFault | None = None
        self.first_by_node: dict[int, DriveFault] = {}
        self.log: list[DriveFault] = []
        self._slot = {node_id: i for i, node_id in enumerate(node_ids)}
        self._node = list(node_ids)
        self._deadline = [math.inf] * len(self._node)
        self._armed = False
        self._lock = threading.Lock()

    def arm(self) -> None:
        """Forget what bring-up saw; from now on every heartbeat must come and say OPERATIONAL."""
        with self._lock:
            self.count, self.first = 0, None
            self.first_by_node.clear()
            self.log.clear()
            self._deadline = [time.monotonic() + self.heartbeat_timeout] * len(self._node)
            self._armed = True

    def disarm(self) -> None:
        with self._lock:
            self._armed = False
            self._deadline = [math.inf] * len(self._node)

    def poll(self, now: float) -> int:
        """The number of faults so far, after recording overdue heartbeats."""
        if now > min(self._deadline):
            with self._lock:
                for slot, deadline in enumerate(self._deadline):
                    if now > deadline:
                        self._deadline[slot] = math.inf          # once per loss
                        self._record(self._node[slot], 'heartbeat', ds.EMCY_HEARTBEAT, 0, now)
        return self.count

    def on_emcy(self, node_id: int, emcy: EmcyError) -> None:
        self.on_emcy_code(node_id, emcy.code, emcy.register)

    def on_emcy_code(self, node_id: int, code: int, register: int) -> None:
        if code & 0xFF00:                               # 0x00xx: error reset or no error
            with self._lock:
                self._record(node_id, 'emcy', code, register, time.monotonic())

    def on_heartbeat(self, node_id: int, nmt_state: int) -> None:
        now = time.monotonic()
        with self._lock:
            if not self._armed:
                return
            self._deadline[self._slot[node_id]] = now + self.heartbeat_timeout
            if nmt_state != ds.NMT_OPERATIONAL:
                self._record(node_id, 'nmt', ds.EMCY_COMMUNICATION, 0, now)
                logger.error("drive %d: heartbeat says %s", node_id,
                             ds.NMT_STATES.get(nmt_state, f"state {nmt_state}"))

    def _record(self, node_id: int, source: str, code: int, register: int, now: float) -> None:
        fault = DriveFault(node_id, source, code, register, now)
        logger.error("%s", fault)
        self.log.append(fault)
        self.first_by_node.setdefault(node_id, fault)
        if self.first is None:
            self.first = fault
        self.count += 1


class Feedback(can.Listener):
    """Every drive's TPDO1, decoded by the bus thread into preallocated arrays.

    `statusword`, `position_actual_value` (counts) and `received_cycle` are (drives,)
    arrays in the group's node order. A drive answers every SYNC with one TPDO1
    (transmission type 1), so the n-th TPDO1 of a drive answers the n-th SYNC:
    `received_cycle` counts them (-1 before the first, 0 for the answer to the first
    SYNC after `reset`). Counting, rather than stamping each frame with the cycle it
    arrived in, keeps feedback matched to its SYNC however late the bus thread runs.
    """

    def __init__(self, node_ids: Sequence[int], layout: PdoLayout = frames.TPDO1_LAYOUT):
        """layout: the TPDO1 every drive sends (statusword and position actual value among it)."""
        nbytes = layout.nbytes
        self.nbytes = nbytes
        self.records = np.zeros(len(node_ids), layout.dtype)
        self.statusword = self.records["statusword"]
        self.position_actual_value = self.records["position_actual_value"]
        self.received_cycle = np.full(len(node_ids), -1, np.int64)
        self.malformed = 0            # TPDO1s of the wrong length, dropped
        self.lock = threading.Lock()  # held by whoever decodes, and by `snapshot`
        self._bytes = memoryview(self.records.view(np.uint8))
        self._where = tuple(slice(nbytes * i, nbytes * (i + 1)) for i in range(len(node_ids)))
        self._slots = {frames.TPDO1 + node_id: i for i, node_id in enumerate(node_ids)}

    def on_message_received(self, msg: can.Message) -> None:
        index = self._slots.get(msg.arbitration_id)
        if index is not None:
            with self.lock:
                self.put(index, len(msg.data), msg.data)

    def put(self, index: int, dlc: int, data) -> None:
        """Drive `index`'s TPDO1 of `dlc` bytes (`data` may be longer: a can_frame's 8), under `lock`."""
        if dlc != self.nbytes:
            self.malformed += 1
            return
        self._bytes[self._where[index]] = data[:dlc]
        self.received_cycle[index] += 1

    def reset(self) -> None:
        """Count SYNCs from here: call before the first SYNC of a loop."""
        with self.lock:
            self.received_cycle[:] = -1

    def snapshot(self, received: np.ndarray, statusword: np.ndarray, position: np.ndarray) -> None:
        """Copy the three arrays at one instant into the caller's (no allocation).

        A frame decoded between reading the count and the position would pair a
        position with the wrong SYNC: the copy and the decoding share a lock.
        """
        with self.lock:
            np.copyto(received, self.received_cycle)
            np.copyto(statusword, self.statusword)
            np.copyto(position, self.position_actual_value)
