"""Shared memory between the servo process and everyone else, with nothing the servo could wait on.

The servo loop shares three kinds of structure with the rest of the controller (see
docs/servo-design.md), each a numpy view of a `multiprocessing.shared_memory` block
with exactly one writer and no lock:

* `Ring`: records of one structured dtype in a circular buffer. The writer first
  advances `reserved` over the slots it is about to fill, copies the records in, then
  advances `head`; a reader keeps its own position, copies what lies below `head`, and
  checks afterwards against `reserved` that the writer has not started on those slots
  meanwhile (such a copy may be torn, and is reported as lost, never returned). With `tail`
  (advanced by the one consumer) the writer also knows how much room there is: the
  setpoint ring's producer never overwrites what the servo has not taken.
* `Slot`: a single record written by one side and read by the other, guarded by a
  sequence number that is odd while the record is being written (a seqlock): the
  reader retries a copy that straddled a write, so it never sees half of one. The
  command slot and the status block are slots.

Ordering: the writer stores the record first and the counter last; CPython executes
the stores in order and x86 keeps them in order for every other core. A counter is an
aligned 8-byte word, read and written whole.
"""

from __future__ import annotations

import math
import struct
import time
from multiprocessing import shared_memory

import numpy as np

_COUNTERS = np.dtype([("head", "<u8"), ("reserved", "<u8"), ("tail", "<u8")])
HEAD, RESERVED, TAIL = 0, 1, 2
_SEQUENCE = np.dtype("<u8")
_SPINS = 10                   # tries of a slot's copy before each further one yields the processor


def words(buffer, count: int, offset: int = 0) -> memoryview:
    """`count` 8-byte counters at the start of `buffer` (little-endian, as on every host this
    runs on) as a memoryview of Python ints: a read or a store is one aligned 8-byte access
    and costs no numpy call. Made through a numpy view, which holds no export of the block,
    so that the block can be closed while it exists (it must not be used after)."""
    return memoryview(np.ndarray((count,), "<u8", buffer, offset)).cast("B").cast("Q")


_STRUCT_CODES = {("u", 1): "B", ("i", 1): "b", ("u", 2): "H", ("i", 2): "h", ("u", 4): "I", ("i", 4): "i",
                 ("u", 8): "Q", ("i", 8): "q", ("f", 4): "f", ("f", 8): "d"}


def packer(dtype: np.dtype) -> struct.Struct:
    """A `struct` that packs a record of `dtype` (numeric fields, arrays of them flat, no padding) byte
    for byte: a record written in one call from Python values, where a numpy store per field costs a call."""
    dtype = np.dtype(dtype)
    codes = []
    for name in dtype.names:
        field = dtype.fields[name][0]
        scalar = field.base
        code = _STRUCT_CODES.get((scalar.kind, scalar.itemsize))
        if code is None or scalar.byteorder == ">":
            raise ValueError(f"field {name} ({field}) has no struct code")
        codes.append(f"{math.prod(field.shape)}{code}" if field.shape else code)
    packed = struct.Struct("<" + "".join(codes))
    if packed.size != dtype.itemsize:
        raise ValueError(f"{dtype} is not packed: {dtype.itemsize} bytes, its fields {packed.size}")
    return packed


class _Block:
    """A named shared-memory block: created by its owner, attached by name by the others."""

    def __init__(self, size: int, name: str | None, create: bool):
        self.memory = shared_memory.SharedMemory(name=name, create=create, size=size if create else 0)
        self.owner = create

    @property
    def name(self) -> str:
        return self.memory.name

    def close(self) -> None:
        """Detach; the owner also frees the block."""
        self.memory.close()
        if self.owner:
            self.memory.unlink()


class Ring(_Block):
    """`capacity` records of `dtype` in shared memory; one writer, any number of readers."""

    def __init__(self, dtype: np.dtype, capacity: int, name: str | None = None, create: bool = True):
        self.dtype = np.dtype(dtype)
        self.capacity = int(capacity)
        if self.capacity < 1:
            raise ValueError(f"a ring needs a capacity of at least 1 record, got {capacity}")
        super().__init__(_COUNTERS.itemsize + self.capacity * self.dtype.itemsize, name, create)
        buffer = self.memory.buf
        self._counters = words(buffer, 3)
        self.records = np.ndarray((self.capacity,), self.dtype, buffer, _COUNTERS.itemsize)
        if create:
            self._counters[HEAD] = self._counters[RESERVED] = self._counters[TAIL] = 0

    @classmethod
    def attach(cls, name: str, dtype: np.dtype, capacity: int) -> "Ring":
        return cls(dtype, capacity, name, create=False)

    @property
    def head(self) -> int:
        """Records written so far."""
        return self._counters[HEAD]

    @property
    def tail(self) -> int:
        """Records the consumer has taken (0 for a ring nobody consumes)."""
        return self._counters[TAIL]

    # -- the writer --------------------------------------------------------------------
    def room(self) -> int:
        """Records the writer may add without overwriting what the consumer has not taken."""
        return self.capacity - (self.head - self.tail)

    def write(self, records: np.ndarray) -> None:
        """Copy `records` in at the head, then publish them (advance `head`).

        The caller decides whether lapping the readers is allowed: a producer checks
        `room()` first; a publisher that readers must keep up with (the state ring) does not.
        """
        count = len(records)
        if count > self.capacity:
            raise ValueError(f"{count} records do not fit a ring of {self.capacity}")
        head = self.reserve(count)
        start = head % self.capacity
        first = min(count, self.capacity - start)
        self.records[start:start + first] = records[:first]
        self.records[:count - first] = records[first:]
        self.publish(head + count)

    def pack_one(self, packer: struct.Struct, *values) -> None:
        """One record packed by `packer` (the dtype's layout, byte for byte) into the head's
        slot, then published: a record per call with no numpy call on the record's fields."""
        head = self.reserve(1)
        packer.pack_into(self.memory.buf, _COUNTERS.itemsize + (head % self.capacity) * self.dtype.itemsize, *values)
        self.publish(head + 1)

    def reserve(self, count: int) -> int:
        """The writer is about to fill the `count` slots from the head (records head .. head + count - 1,
        at their index modulo `capacity`): readers will not return them until `publish`. The head."""
        head = self._counters[HEAD]
        self._counters[RESERVED] = head + count
        return head

    def publish(self, head: int) -> None:
        """The records below `head` are written (after `reserve`, filled in place in `records`)."""
        self._counters[HEAD] = head

    # -- readers -------------------------------------------------------------------------
    def read(self, position: int, out: np.ndarray) -> tuple[int, int]:
        """Copy records from `position` into `out`: (records copied, records lost before them).

        Records the writer has already overwritten are lost: the copy starts after them
        (and says how many), and a copy the writer lapped while it was made is not
        returned as read. The reader's next position is position + lost + copied.
        """
        head = self.head
        lost = max(0, self._counters[RESERVED] - self.capacity - position)
        position += lost
        count = min(len(out), head - position)
        if count <= 0:
            return 0, lost
        start = position % self.capacity
        first = min(count, self.capacity - start)
        out[:first] = self.records[start:start + first]
        out[first:count] = self.records[:count - first]
        lapped = self._counters[RESERVED] - self.capacity - position   # slots rewritten meanwhile
        if lapped > 0:
            return 0, lost + min(lapped, count)
        return count, lost

    # -- the consumer ----------------------------------------------------------------------
    def consume(self, count: int) -> None:
        """The consumer has taken `count` more records: the writer may reuse their slots."""
        self._counters[TAIL] += count


class Slot(_Block):
    """One record of `dtype` written by one side, read whole by the others (a seqlock)."""

    def __init__(self, dtype: np.dtype, name: str | None = None, create: bool = True):
        self.dtype = np.dtype(dtype)
        super().__init__(_SEQUENCE.itemsize + self.dtype.itemsize, name, create)
        buffer = self.memory.buf
        self._sequence = words(buffer, 1)
        self.record = np.ndarray((), self.dtype, buffer, _SEQUENCE.itemsize)
        if create:
            self._sequence[0] = 0
            self.record[()] = np.zeros((), self.dtype)

    @classmethod
    def attach(cls, name: str, dtype: np.dtype) -> "Slot":
        return cls(dtype, name, create=False)

    @property
    def sequence(self) -> int:
        """Even: that many writes done, the record whole; odd: a write under way."""
        return self._sequence[0]

    def begin(self) -> np.ndarray:
        """Start a write: the record to fill in place, then `end()`."""
        self._sequence[0] += 1
        return self.record

    def end(self) -> None:
        self._sequence[0] += 1

    def write(self, record) -> None:
        self.begin()[()] = record
        self.end()

    def pack(self, packed: struct.Struct, *values) -> None:
        """Write the record from its fields' values, packed by `packed` (`packer(dtype)`) in one call."""
        self._sequence[0] += 1
        packed.pack_into(self.memory.buf, _SEQUENCE.itemsize, *values)
        self._sequence[0] += 1

    def read(self, out: np.ndarray, attempts: int = 1000) -> int:
        """Copy the record whole into `out` (a 0-d array of the dtype); its sequence number.

        Retries a copy that a write overlapped, yielding the processor after `_SPINS` tries
        (a writer that is a thread of this process finishes its write only when it gets the
        GIL back); after `attempts` it gives up with -1 (the writer is writing faster than
        a copy takes, or died mid-write).
        """
        for attempt in range(attempts):
            if attempt >= _SPINS:
                time.sleep(0)                   # a writer in this process needs the GIL to finish
            before = self.sequence
            if before & 1:
                continue
            out[()] = self.record
            if self.sequence == before:
                return before
        return -1
