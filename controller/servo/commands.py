"""The command slot: how the rest of the controller asks the servo loop for something.

One `Slot` (a seqlock over shared memory) written only by the main process (signal
handlers, the run log when it fails, later the control channel) and read by the loop
once per cycle: when its sequence number has not moved, that is one integer compare.
A command is a code, the signal that asked (or 0) and a reason in words for the run
log. The loop acts on the latest command it has not seen: one written before the loop
read the one before replaces it (within one cycle, the later word is the operator's).
"""

from __future__ import annotations

import enum

import numpy as np

from orthoglide.servo.shared import Slot

REASON_BYTES = 200
COMMAND = np.dtype([("code", "<u4"), ("signal", "<i4"), ("reason", f"S{REASON_BYTES}")])


class Command(enum.IntEnum):
    NONE = 0
    STOP = 1            # the controlled stop, then disable
    ABORT = 2           # stop at once, as on a fault


class CommandSlot:
    """Both ends of the command slot: `send` (main process), `poll` (the loop)."""

    def __init__(self, slot: Slot):
        self.slot = slot
        self._seen = slot.sequence
        self._record = np.zeros((), COMMAND)

    def send(self, code: Command, reason: str, signum: int | None = None) -> None:
        record = self.slot.begin()
        record["code"] = int(code)
        record["signal"] = signum or 0
        record["reason"] = reason.encode("utf-8", "replace")[:REASON_BYTES]
        self.slot.end()

    def poll(self) -> tuple[Command, str, int | None] | None:
        """The command written since the last poll, or None (the cheap case: nothing new)."""
        if self.slot.sequence == self._seen:
            return None
        sequence = self.slot.read(self._record)
        if sequence < 0:
            return None                         # a write under way: take it next cycle
        self._seen = sequence
        record = self._record
        return (Command(int(record["code"])), bytes(record["reason"]).decode("utf-8", "replace"),
                int(record["signal"]) or None)
