"""The setpoint producer: the validated chunks again, from the first pass's schedule, and a chunk
that differs from the validated one never reaches the ring."""

import dataclasses

import numpy as np

from orthoglide.run.checks import check_job
from orthoglide.run.producer import Producer
from orthoglide.servo.feed import SETPOINT
from orthoglide.servo.shared import Ring
from orthoglide.stream import chunks as ch


def _produce(job, check, capacity):
    """Run a producer into a ring of `capacity` rows, consuming as it goes; (rows taken, stop reasons)."""
    ring = Ring(SETPOINT, capacity)
    stops, taken = [], []
    try:
        producer = Producer.of_job(ring, job, job.machine.home, check, lambda *rows: None, stops.append)
        producer.fill_first()
        out = np.zeros(capacity, SETPOINT)
        position = 0
        while position < producer.total and not stops:
            count, _ = ring.read(position, out)
            taken.append(out[:count].copy())
            position += count
            ring.consume(count)
            producer.fill_first()                    # the thread's step, in this thread
    except Exception as exc:                          # noqa: BLE001 - the producer's refusal, as its thread reports it
        stops.append(str(exc))
    finally:
        ring.close()
    return np.concatenate(taken) if taken else np.zeros(0, SETPOINT), stops


def test_the_producer_sends_the_validated_stream_from_the_first_pass_schedule(job):
    report = check_job(job, job.machine.home)
    rows, stops = _produce(job, report.check, 4096)
    assert stops == []
    pieces = list(ch.chunks(report.check.schedule, job.machine.home))
    targets = np.concatenate([c.targets for c in pieces])
    assert np.array_equal(rows["targets"][:len(targets)], targets)
    assert np.all(rows["targets"][len(targets):] == targets[-1])         # then the final hold


def test_a_chunk_that_differs_from_the_validated_one_is_never_sent(job):
    report = check_job(job, job.machine.home)
    check = report.check
    assert len(check.digests) >= 1
    wrong = dataclasses.replace(check, digests=(bytes(16),) + check.digests[1:])
    rows, stops = _produce(job, wrong, 4096)
    assert len(rows) == 0                                                  # not a row of it
    assert len(stops) == 1 and "chunk 0" in stops[0] and "differs from the validated one" in stops[0]
