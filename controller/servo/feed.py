"""The setpoint ring: what the producer hands the servo loop, row by row, ahead of it.

Each row is one cycle of the validated stream: the drives' targets in counts (what is
sent, and all that is sent) and the stream's position, velocity and acceleration in
joint units (what a controlled stop starts from). The producer, in the main process,
keeps the ring filled ahead of the loop; the loop takes row k in release k and marks it
consumed. A row that is not there when its cycle comes is a fault, never a wait: the
loop cannot be made late by the producer.
"""

from __future__ import annotations

import numpy as np

from orthoglide.servo.shared import Ring

AXES = 3


def setpoint_dtype(axes: int = AXES) -> np.dtype:
    return np.dtype([("targets", "<i4", axes), ("position", "<f8", axes), ("velocity", "<f8", axes),
                     ("acceleration", "<f8", axes)])


SETPOINT = setpoint_dtype()


class SetpointFeed:
    """The loop's side of the setpoint ring: `total` rows in all, taken in order."""

    def __init__(self, ring: Ring, total: int):
        self.ring, self.total = ring, int(total)
        self.records, self.capacity = ring.records, ring.capacity
        # the rows' fields as (capacity, axes) views, row k at k % capacity: what the loop reads each cycle
        self.targets, self.velocity = ring.records["targets"], ring.records["velocity"]

    def has(self, k: int) -> bool:
        """Row k is in the ring (the producer has written it)."""
        return k < self.ring.head

    def row(self, k: int) -> np.ndarray:
        """Row k, in place (valid until the loop marks it consumed and the producer refills its slot)."""
        return self.records[k % self.capacity]

    def consumed(self, k: int) -> None:
        """Rows up to k are sent: their slots may be refilled."""
        self.ring.consume(k + 1 - self.ring.tail)
