"""What the servo loop publishes: one record per released cycle, for everyone who watches it.

The loop writes a row and then advances `done`; readers (the run log's writer, the
progress line, later a status client) read rows below `done` only, so the loop never
waits for them and they never see half a row.
"""

from __future__ import annotations

import numpy as np

COLUMNS = ("grid_cycle", "lateness_us", "sent1", "sent2", "sent3", "status1", "status2", "status3",
           "actual1", "actual2", "actual3", "following_error1", "following_error2", "following_error3")
GRID, LATENESS, SENT, STATUS, ACTUAL, FOLLOWING_ERROR = 0, 1, slice(2, 5), slice(5, 8), slice(8, 11), slice(11, 14)


class CycleRecords:
    """Rows [0, done) are complete; the capacity bounds the run (the loop stops before overflowing it)."""

    def __init__(self, capacity: int):
        self.rows = np.zeros((capacity, len(COLUMNS)))
        self.done = 0

    @property
    def capacity(self) -> int:
        return len(self.rows)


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
            rows = self.records.rows[self.cycles:done]
            self.late += int(np.count_nonzero(rows[:, LATENESS] > self.late_threshold_us))
            self.missed = int(rows[-1, GRID]) - (done - 1)       # grid cycles skipped so far
            np.maximum(self.worst, rows[:, FOLLOWING_ERROR].max(axis=0), out=self.worst)
            self.cycles = done
        return self
