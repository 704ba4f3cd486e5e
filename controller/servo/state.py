"""What the servo loop publishes: one record per released cycle, for everyone who watches it.

The loop writes a row and then advances `done`; readers (the run log's writer, the
progress line, later a status client) read rows below `done` only, so the loop never
waits for them and they never see half a row.
"""

from __future__ import annotations

import struct
from multiprocessing import shared_memory

import numpy as np

from orthoglide.servo.shared import words

COLUMNS = ("grid_cycle", "lateness_us", "sent1", "sent2", "sent3", "status1", "status2", "status3",
           "actual1", "actual2", "actual3", "following_error1", "following_error2", "following_error3",
           "tau", "rate", "state")
GRID, LATENESS, SENT, STATUSWORD, ACTUAL, FOLLOWING_ERROR = 0, 1, slice(2, 5), slice(5, 8), slice(8, 11), slice(11, 14)
TAU, RATE, STATE = 14, 15, 16       # path time (stream rows), its rate, the operator's state (`operate.State`)


class CycleRecords:
    """The loop's records in a ring: release i in row i % capacity; [0, done) are complete.

    The rows live in a shared-memory block (created here, attached by name in the servo
    process), so that the loop in its own process publishes them to the run log's writer
    and the progress line without a copy or a lock. Two words lead the block: `done`
    (stored by the loop after the row) and `taken` (stored by the run log's writer after
    it wrote rows out). The loop never runs `capacity` rows ahead of `taken`: a writer
    that falls that far behind is a failure of the run log, and stops the job.
    """

    def __init__(self, capacity: int, name: str | None = None):
        create = name is None
        size = 16 + 8 * capacity * len(COLUMNS)
        self.memory = shared_memory.SharedMemory(name=name, create=create, size=size if create else 0)
        self._owner = create
        self._counters = words(self.memory.buf, 2)
        self.rows = np.ndarray((capacity, len(COLUMNS)), np.float64, self.memory.buf, 16)
        self._row = struct.Struct(f"<{len(COLUMNS)}d")
        if create:
            self._counters[0] = self._counters[1] = 0

    @property
    def name(self) -> str:
        return self.memory.name

    @property
    def capacity(self) -> int:
        return len(self.rows)

    @property
    def done(self) -> int:
        return self._counters[0]

    @done.setter
    def done(self, value: int) -> None:
        self._counters[0] = value

    @property
    def taken(self) -> int:
        """Rows the run log has written out (0 when nobody writes them out: the ring must hold the run)."""
        return self._counters[1]

    @taken.setter
    def taken(self, value: int) -> None:
        self._counters[1] = value

    def put(self, i: int, *values: float) -> None:
        """Release i's row from its `COLUMNS` values, in one call, then publish it (`done` = i + 1)."""
        self._row.pack_into(self.memory.buf, 16 + (i % len(self.rows)) * self._row.size, *values)
        self._counters[0] = i + 1

    def read(self, start: int, stop: int) -> np.ndarray:
        """A copy of rows [start, stop), which must be within the last `capacity` done."""
        count, capacity = stop - start, self.capacity
        if count <= 0:
            return self.rows[:0].copy()
        first = start % capacity
        if first + count <= capacity:
            return self.rows[first:first + count].copy()
        return np.concatenate([self.rows[first:], self.rows[:count - (capacity - first)]])

    def close(self) -> None:
        """Detach (the creator also frees the block); no view of the rows may be used after."""
        self.rows = self._counters = None
        self.memory.close()
        if self._owner:
            self.memory.unlink()


class Watch:
    """A reader's running figures of the records, updated from where it last read (cheap to poll)."""

    def __init__(self, records: CycleRecords, late_threshold_us: float):
        self.records = records
        self.late_threshold_us = late_threshold_us
        self.cycles = 0
        self.late = 0
        self.missed = 0
        self.worst = np.zeros(FOLLOWING_ERROR.stop - FOLLOWING_ERROR.start)

    def update(self) -> "Watch":
        done = self.records.done
        if done > self.cycles:
            rows = self.records.read(max(self.cycles, done - self.records.capacity), done)
            self.late += int(np.count_nonzero(rows[:, LATENESS] > self.late_threshold_us))
            self.missed = int(rows[-1, GRID]) - (done - 1)       # grid cycles skipped so far
            np.maximum(self.worst, rows[:, FOLLOWING_ERROR].max(axis=0), out=self.worst)
            self.cycles = done
        return self
