"""The setpoint producer: the validated job, regenerated chunk by chunk, ahead of the servo loop.

The first pass (`checks.check_job`) validated the whole stream and kept only a digest of
each chunk's targets. While the job runs, the producer runs the same pipeline again
(`stream.chunks`: same inputs, same code, same order of operations, so the same bits),
checks each chunk's digest against the validated one, and only then copies its rows
into the setpoint ring, as room frees up; the final hold follows the last chunk. A chunk
whose digest differs is never sent: the producer asks for the controlled stop at once,
while the ring still holds seconds of validated rows. Memory: one chunk and the ring,
whatever the job's length. Each chunk's rows also go to setpoints.csv as they are made.
"""

from __future__ import annotations

import logging
import threading
from typing import Callable, Iterator

import numpy as np

from orthoglide.config.job import Job
from orthoglide.run.checks import StreamCheck
from orthoglide.servo.shared import Ring
from orthoglide.stream import chunks as ch
from orthoglide.stream.setpoints import Setpoints
from orthoglide.stream.stop import HOLD_CYCLES

log = logging.getLogger(__name__)

PRODUCER_PERIOD = 0.02        # s between two looks at the ring's room


class ProducerError(Exception):
    """A chunk came out differently from the validated one: it is not sent."""


class Producer:
    """Fills `ring` from a stream's chunks; `fill_first` before the loop starts, then a thread."""

    def __init__(self, ring: Ring, pieces: Iterator[ch.Chunk], cycles: int, cycle_time: float,
                 write: Callable[[np.ndarray, np.ndarray, np.ndarray], None], stop: Callable[[str], None],
                 check: StreamCheck | None = None):
        """pieces: the stream's chunks in order, `cycles` rows in all; check: the first pass's
        digests, which every chunk must match (None: the pieces are the validated arrays
        themselves, as a move's); write(t, position, targets): where each chunk's rows are
        recorded (setpoints.csv); stop(reason): asks for the stop when a chunk is refused."""
        self.ring, self.check = ring, check
        self.total = cycles + HOLD_CYCLES
        self.written = 0
        self.failure: str | None = None
        self._write, self._stop = write, stop
        self._cycle = cycle_time
        self._chunks = pieces
        self._rows: np.ndarray | None = None      # the chunk being copied in, as ring records
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="producer", daemon=True)

    @classmethod
    def of_job(cls, ring: Ring, job: Job, start_pose: np.ndarray, check: StreamCheck, write, stop) -> Producer:
        """The job's chunks made again as the first pass made them, from its schedule, each
        checked against its digest."""
        pieces = ch.chunks(check.schedule, start_pose)
        return cls(ring, pieces, check.cycles, job.machine.motion.cycle_time, write, stop, check)

    @classmethod
    def of_stream(cls, ring: Ring, stream: Setpoints, targets: np.ndarray, write, stop) -> Producer:
        """A short stream validated whole (a move), as one chunk."""
        piece = ch.Chunk(0, 0, targets, stream.position, stream.velocity, stream.acceleration, stream.path_start,
                         None, ch.digest(targets))
        return cls(ring, iter([piece]), len(targets), stream.cycle_time, write, stop)

    def __enter__(self) -> Producer:
        self.fill_first()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        self._thread.join()

    def fill_first(self) -> None:
        """Fill the ring (or write the whole job, if shorter) before the loop starts."""
        while self.written < self.total and self.ring.room() > 0:
            self._step()

    def _run(self) -> None:
        try:
            while self.written < self.total and not self._done.is_set():
                if self.ring.room() == 0 or not self._step():
                    self._done.wait(PRODUCER_PERIOD)
        except ProducerError as exc:
            self._fail(str(exc))
        except Exception as exc:                 # a bug: the loop must not run dry unsaid
            log.exception("setpoint producer")
            self._fail(f"the setpoint producer failed: {type(exc).__name__}: {exc}")

    def _fail(self, reason: str) -> None:
        self.failure = reason
        log.error("%s", reason)
        self._stop(reason)

    def _step(self) -> bool:
        """Copy in what room allows of the current chunk, making the next when it is done; False if no room."""
        if self._rows is None or not len(self._rows):
            self._rows = self._next()
        room = min(self.ring.room(), len(self._rows))
        if room <= 0:
            return False
        self.ring.write(self._rows[:room])
        self._rows = self._rows[room:]
        self.written += room
        return True

    def _next(self) -> np.ndarray:
        """The next chunk's rows, its digest checked; after the last, the final hold."""
        chunk = next(self._chunks, None)
        if chunk is None:
            last = self._last
            rows = np.repeat(last[None], self.total - self.written, axis=0)
            rows["velocity"] = rows["acceleration"] = 0.0      # the stream ends at rest
            return rows
        check = self.check
        if check is not None and (chunk.index >= len(check.digests) or chunk.digest != check.digests[chunk.index]
                                  or chunk.first != check.chunk_firsts[chunk.index]):
            raise ProducerError(f"chunk {chunk.index} (cycles {chunk.first}..{chunk.stop - 1}) differs from the "
                                f"validated one: it is not sent")
        rows = np.zeros(len(chunk.targets), self.ring.dtype)
        rows["targets"] = chunk.targets
        rows["position"] = chunk.position
        rows["velocity"] = chunk.velocity
        rows["acceleration"] = chunk.acceleration
        self._last = rows[-1].copy()
        self._write((chunk.first + np.arange(len(rows))) * self._cycle, chunk.position, chunk.targets)
        return rows
