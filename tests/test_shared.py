"""The servo's shared memory across real processes: no torn record is ever returned, nothing is lost unsaid.

A writer process fills a ring or a slot as fast as it can with records whose fields all
derive from one counter; the reader in this process checks every record it is given for
consistency, and counts what it was told it lost.
"""

from __future__ import annotations

import multiprocessing
import struct

import numpy as np
import pytest

from orthoglide.servo.shared import Ring, Slot, packer

RECORD = np.dtype([("index", "<u8"), ("check", "<u8"), ("targets", "<i4", 3), ("value", "<f8")])
PACKED = struct.Struct("<QQ3id")                    # RECORD, byte for byte
CONTEXT = multiprocessing.get_context("spawn")      # as the servo process will be started


def fill(record, i):
    record["index"] = i
    record["check"] = i * 7 + 3
    record["targets"] = (i, -i, 2 * i)
    record["value"] = i / 4.0


def consistent(records) -> bool:
    i = records["index"]
    return bool(np.all(records["check"] == i * 7 + 3) and np.all(records["targets"][:, 0] == i)
                and np.all(records["targets"][:, 1] == -i.astype(np.int64)) and np.all(records["value"] == i / 4.0))


def produce(name, capacity, count):
    """A producer that never overwrites what the consumer has not taken."""
    ring = Ring.attach(name, RECORD, capacity)
    batch = np.zeros(7, RECORD)
    written = 0
    while written < count:
        n = min(len(batch), count - written, ring.room())
        if n <= 0:
            continue
        for k in range(n):
            fill(batch[k], written + k)
        ring.write(batch[:n])
        written += n
    ring.close()


def publish(name, capacity, count):
    """A publisher that never waits for its readers (the state ring)."""
    ring = Ring.attach(name, RECORD, capacity)
    for i in range(count):
        ring.pack_one(PACKED, i, i * 7 + 3, i, -i, 2 * i, i / 4.0)          # what `fill` writes
    ring.close()


def write_slot(name, count):
    slot = Slot.attach(name, RECORD)
    for i in range(1, count + 1):
        fill(slot.begin(), i)
        slot.end()
    slot.close()


def pack_slot(name, count):
    """`write_slot`'s records, each packed in one call."""
    slot = Slot.attach(name, RECORD)
    packed = packer(RECORD)
    for i in range(1, count + 1):
        slot.pack(packed, i, i * 7 + 3, i, -i, 2 * i, i / 4.0)
    slot.close()


def die_mid_write(name):
    slot = Slot.attach(name, RECORD)
    fill(slot.begin(), 5)                # and never end()
    slot.close()


def test_a_consumer_gets_every_record_in_order_from_a_producer_in_another_process():
    ring = Ring(RECORD, 64)
    count = 20_000
    writer = CONTEXT.Process(target=produce, args=(ring.name, 64, count))
    writer.start()
    out = np.zeros(16, RECORD)
    position, seen = 0, []
    while position < count:
        copied, lost = ring.read(position, out)
        assert lost == 0                              # the producer waits for room: nothing is overwritten
        assert consistent(out[:copied])
        seen.append(out["index"][:copied].copy())
        position += copied
        ring.consume(copied)
    writer.join(10)
    assert writer.exitcode == 0
    np.testing.assert_array_equal(np.concatenate(seen), np.arange(count))
    ring.close()


def test_a_reader_that_falls_behind_is_told_what_it_lost_and_never_given_a_torn_record():
    ring = Ring(RECORD, 32)
    count = 200_000
    writer = CONTEXT.Process(target=publish, args=(ring.name, 32, count))
    writer.start()
    out = np.zeros(8, RECORD)
    position, taken, lost_total, last = 0, 0, 0, -1
    while position < count:
        copied, lost = ring.read(position, out)
        assert consistent(out[:copied])
        if copied:
            indices = out["index"][:copied]
            assert indices[0] == position + lost and np.all(np.diff(indices) == 1) and indices[0] > last
            last = int(indices[-1])
        position += lost + copied
        taken += copied
        lost_total += lost
        if not writer.is_alive() and ring.head == position:
            break
    writer.join(10)
    assert writer.exitcode == 0
    assert taken + lost_total == count                 # every record was either read or reported lost
    assert taken > 0


@pytest.mark.parametrize("write", [write_slot, pack_slot])
def test_a_slot_is_read_whole_while_another_process_rewrites_it(write):
    slot = Slot(RECORD)
    writer = CONTEXT.Process(target=write, args=(slot.name, 300_000))
    writer.start()
    out = np.zeros((), RECORD)
    reads, last = 0, 0
    while writer.is_alive() or reads == 0:
        sequence = slot.read(out)
        if sequence <= 0:
            continue
        assert sequence % 2 == 0
        assert consistent(out.reshape(1))
        assert out["index"] >= last                    # never older than what was read before
        last = int(out["index"])
        reads += 1
    writer.join(10)
    assert slot.read(out) == 2 * 300_000 and out["index"] == 300_000
    assert reads > 100
    slot.close()


def test_a_writer_that_died_mid_write_is_reported_not_read():
    slot = Slot(RECORD)
    writer = CONTEXT.Process(target=die_mid_write, args=(slot.name,))
    writer.start()
    writer.join(10)
    out = np.zeros((), RECORD)
    assert slot.sequence % 2 == 1
    assert slot.read(out, attempts=100) == -1
    slot.close()


def test_a_ring_refuses_a_batch_larger_than_itself():
    ring = Ring(RECORD, 4)
    with pytest.raises(ValueError, match="do not fit"):
        ring.write(np.zeros(5, RECORD))
    ring.close()


def test_a_packer_writes_a_record_as_numpy_lays_it_out_and_refuses_what_it_cannot_pack():
    record = np.zeros((), RECORD)
    fill(record, 12345)
    packed = packer(RECORD)
    assert packed.format == PACKED.format
    assert packed.pack(12345, 12345 * 7 + 3, 12345, -12345, 2 * 12345, 12345 / 4.0) == record.tobytes()
    with pytest.raises(ValueError, match="no struct code"):
        packer(np.dtype([("a", "<u8"), ("reason", "S8")]))
    with pytest.raises(ValueError, match="not packed"):
        packer(np.dtype([("a", "u1"), ("b", "<f8")], align=True))
