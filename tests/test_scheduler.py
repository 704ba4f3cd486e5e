"""The cycle clock: absolute deadlines, the missed-cycle policy and the lateness record.

Time is simulated (`FakeTime`) so that every figure is exact; nothing here depends on how
busy the machine is. Speed is measured by `orthoglide bench scheduler`, not asserted.
"""

import dataclasses
import json
import logging
import glob
import os
import random
import time

import pytest

from orthoglide.servo import clock as scheduler
from orthoglide.servo.clock import CycleClock, CycleStats, realtime_setup

MS = 1_000_000   # ns
US = 1_000       # ns


class FakeTime:
    """A monotonic clock in ns whose sleep overshoots by ``oversleep()`` ns."""

    def __init__(self, oversleep=lambda: 0, tick_ns=500):
        self.now = 10 * MS
        self.oversleep = oversleep
        self.tick_ns = tick_ns          # each clock read advances time, so busy waits end
        self.sleeps = []

    def clock_ns(self):
        self.now += self.tick_ns
        return self.now

    def sleep(self, seconds):
        self.sleeps.append(seconds)
        self.now += round(seconds * 1e9) + self.oversleep()

    def work(self, ns):
        self.now += ns


def fake_clock(t, capacity=100_000, **kw):
    return CycleClock(0.001, capacity, clock_ns=t.clock_ns, sleep=t.sleep, **kw)


def test_deadlines_stay_on_the_absolute_grid_over_many_cycles():
    rng = random.Random(1)
    t = FakeTime(oversleep=lambda: rng.randrange(0, 190 * US))   # always inside the 200 us tail
    clock = fake_clock(t, busy_tail_s=200e-6)
    epoch = clock.start()
    for i in range(20_000):
        assert clock.wait_next() == i
        assert clock.deadline_ns(i) == epoch + i * MS
        assert 0 <= t.now - clock.deadline_ns(i) < 2 * t.tick_ns     # released at its deadline
        t.work(rng.randrange(0, 700 * US))
    stats = clock.stats()
    assert (stats.cycles, stats.late, stats.missed) == (20_000, 0, 0)
    assert t.now < epoch + 20_000 * MS          # 20 000 cycles took 20 000 periods: no drift


def test_clock_sleeps_to_deadline_minus_tail_then_busy_waits():
    t = FakeTime()
    clock = fake_clock(t, busy_tail_s=200e-6)
    clock.start()
    before = t.now
    clock.wait_next()
    # the sleep ended 200 us before the deadline (less the clock-read tick), the rest was spun
    assert t.sleeps[0] * 1e9 == pytest.approx(clock.deadline_ns(0) - 200 * US - before - t.tick_ns)


def test_the_spin_is_the_busy_tail_less_what_the_sleep_overslept_into_it():
    t = FakeTime(oversleep=lambda: 50 * US)
    clock = fake_clock(t, busy_tail_s=200e-6)
    clock.start()
    for _ in range(100):
        clock.wait_next()
        t.work(300 * US)
    assert clock.stats().spin_us == pytest.approx(150, abs=1)


def test_slow_cycle_skips_the_missed_deadlines_and_keeps_the_grid():
    t = FakeTime()
    clock = fake_clock(t)
    epoch = clock.start()
    indices = []
    for _ in range(10):
        i = clock.wait_next()
        indices.append(i)
        if i == 5:
            t.work(2_500 * US)                 # cycle 5 overruns into cycle 7
    # deadline 6 passed 1.5 periods before the release: missed; 7 is released at once
    assert indices == [0, 1, 2, 3, 4, 5, 7, 8, 9, 10]
    lateness = clock.lateness_ns
    assert lateness[6] == pytest.approx(1_500 * US, abs=2 * t.tick_ns)
    assert clock.deadline_ns(8) == epoch + 8 * MS
    stats = clock.stats()
    assert (stats.cycles, stats.late, stats.missed) == (10, 1, 1)
    assert stats.max_us == pytest.approx(1_500, abs=1)


def test_skipped_reports_how_many_deadlines_the_last_release_jumped():
    t = FakeTime()
    clock = fake_clock(t)
    clock.start()
    clock.wait_next()
    t.work(3_200 * US)                         # deadlines 1, 2 and 3 pass; 3 is 0.2 ms old
    assert clock.wait_next() == 3
    assert clock.skipped == 2
    assert clock.wait_next() == 4 and clock.skipped == 0


def test_a_late_release_within_one_period_keeps_its_index():
    t = FakeTime()
    clock = fake_clock(t)
    clock.start()
    clock.wait_next()
    t.work(1_400 * US)                         # 0.4 ms past deadline 1: late, not missed
    assert clock.wait_next() == 1
    stats = clock.stats()
    assert (stats.late, stats.missed) == (1, 0)


def test_lateness_statistics_from_a_known_sequence():
    clock = CycleClock(0.001, 1001)
    clock.start(epoch_ns=0)
    for i in range(1001):
        clock.mark(i * MS + i * 900)           # release i is i * 0.9 us late: 0 .. 900 us
    stats = clock.stats()
    assert stats.cycles == 1001
    assert stats.p50_us == pytest.approx(450.0)
    assert stats.p90_us == pytest.approx(810.0)
    assert stats.p99_us == pytest.approx(891.0)
    assert stats.p99_9_us == pytest.approx(899.1)
    assert stats.max_us == pytest.approx(900.0)
    assert stats.late == sum(1 for i in range(1001) if i * 900 > 100 * US)   # > 10 % of 1 ms
    assert stats.missed == 0


def test_missed_counts_every_deadline_skipped():
    clock = CycleClock(0.001, 10)
    clock.start(epoch_ns=0)
    assert clock.mark(0) == 0
    assert clock.mark(1 * MS + 3_000 * US) == 4          # 3 ms late for cycle 1: 1, 2, 3 missed
    assert clock.mark(5 * MS) == 5
    assert clock.stats().missed == 3


def test_ring_keeps_the_last_samples_and_counts_every_release():
    clock = CycleClock(0.001, 4)
    clock.start(epoch_ns=0)
    for i, late_us in enumerate([900, 1, 2, 3, 4, 5]):
        clock.mark(i * MS + late_us * US)
    assert list(clock.lateness_ns) == [2 * US, 3 * US, 4 * US, 5 * US]
    stats = clock.stats()
    assert stats.cycles == 6 and stats.late == 1
    assert stats.max_us == pytest.approx(900.0)          # over every release, not the ring
    assert stats.p50_us == pytest.approx(3.5)


def test_stats_is_a_frozen_dataclass_with_the_documented_fields():
    fields = [f.name for f in dataclasses.fields(CycleStats)]
    assert fields == ["cycles", "late", "missed", "p50_us", "p90_us", "p99_us", "p99_9_us",
                      "max_us", "spin_us"]
    clock = CycleClock(0.001, 2)
    clock.start(epoch_ns=0)
    clock.mark(0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        clock.stats().late = 1


def test_wait_before_start_is_refused():
    with pytest.raises(RuntimeError):
        CycleClock(0.001, 1).wait_next()


@pytest.mark.parametrize("kwargs", [dict(period_s=0.0), dict(capacity=0),
                                    dict(busy_tail_s=0.002), dict(late_threshold_s=0.001)])
def test_bad_clock_settings_are_refused(kwargs):
    args = dict(period_s=0.001, capacity=10) | kwargs
    with pytest.raises(ValueError):
        CycleClock(**args)


def test_realtime_setup_warns_for_each_refusal_and_reports_it(monkeypatch, caplog):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(scheduler.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(scheduler, "_mlockall", lambda flags: 12)      # ENOMEM
    with caplog.at_level(logging.WARNING, logger="orthoglide.servo.clock"):
        status = realtime_setup(50)
    assert (status.fifo, status.priority, status.memory_locked) == (False, 0, False)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2
    assert "SCHED_FIFO priority 50 refused" in warnings[0]
    assert "mlockall refused" in warnings[1]


def test_bench_returns_both_loops_as_one_json_object():
    from orthoglide.servo.clock_bench import bench, format_table
    result = bench(0.001, 20, use_realtime=False)
    decoded = json.loads(json.dumps(result))
    assert decoded["period_s"] == 0.001 and decoded["cycles"] == 20
    for loop in ("project", "naive", "absolute_sleep"):
        assert set(decoded[loop]) == {"cycles", "late", "missed", "p50_us", "p90_us", "p99_us",
                                      "p99_9_us", "max_us", "spin_us"}
        assert decoded[loop]["cycles"] == 20
    assert "sleep(period)" in format_table(result)


def test_a_core_kept_awake_has_its_resume_latency_written_and_given_back(tmp_path):
    file = tmp_path / "pm_qos_resume_latency_us"
    file.write_text("0\n")
    with scheduler.core_kept_awake(1, file) as awake:
        assert awake and file.read_text() == scheduler.NO_IDLE_LATENCY
    assert file.read_text() == "0"
    with pytest.raises(RuntimeError):
        with scheduler.core_kept_awake(1, file):
            raise RuntimeError("the loop failed")
    assert file.read_text() == "0"


def test_a_core_that_cannot_be_kept_awake_is_one_warning_and_no_error(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="orthoglide.servo.clock"):
        with scheduler.core_kept_awake(1, tmp_path / "no" / "such" / "file") as awake:
            assert not awake
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "core 1 cannot be kept out of its idle states" in warnings[0]


def idle_usage(core: int) -> dict[str, int]:
    """How often `core` entered each of its idle states, by name (cpuidle's counters)."""
    states = sorted(glob.glob(f"/sys/devices/system/cpu/cpu{core}/cpuidle/state*"))
    return {open(f"{s}/name").read().strip(): int(open(f"{s}/usage").read()) for s in states}


def test_a_core_kept_awake_enters_no_idle_state_but_polling_while_its_thread_sleeps():
    core = scheduler.servo_core()
    file = scheduler.RESUME_LATENCY.format(core=core) if core is not None else ""
    if core is None or not os.access(file, os.W_OK) or len(idle_usage(core)) < 2:
        pytest.skip("needs two cores, a writable PM QoS resume latency and CPU idle states")
    before = open(file).read().strip()
    previous = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {core})
    try:
        halts = {name for name in idle_usage(core) if name != "POLL"}
        start = idle_usage(core)
        with scheduler.core_kept_awake(core) as awake:
            assert awake
            for _ in range(50):
                time.sleep(0.002)
            during = idle_usage(core)
        for _ in range(50):
            time.sleep(0.002)
        after = idle_usage(core)
    finally:
        os.sched_setaffinity(0, previous)
    assert all(during[name] == start[name] for name in halts), (start, during)
    assert during["POLL"] > start["POLL"]
    assert open(file).read().strip() == before
    if before != scheduler.NO_IDLE_LATENCY:          # given back, the core halts again when idle
        assert sum(after[name] - during[name] for name in halts) > 0, (during, after)


def test_the_bench_runs_the_project_loop_as_the_servo_process_runs_and_gives_its_core_back():
    from orthoglide.servo.clock_bench import bench
    affinity = os.sched_getaffinity(0)
    result = bench(0.001, 20)
    assert os.sched_getaffinity(0) == affinity
    rt = result["realtime"]
    assert rt["core"] == scheduler.servo_core() and not rt["core_kept_awake"]
    assert result["busy_tail_s"] == scheduler.BUSY_TAIL_S
    awake = bench(0.001, 20, keep_core_awake=True)
    assert os.sched_getaffinity(0) == affinity
    can = rt["core"] is not None and os.access(scheduler.RESUME_LATENCY.format(core=rt["core"]), os.W_OK)
    assert awake["realtime"]["core_kept_awake"] == can
    assert awake["busy_tail_s"] == (scheduler.AWAKE_BUSY_TAIL_S if can else scheduler.BUSY_TAIL_S)
    assert bench(0.001, 20, busy_tail=30e-6)["busy_tail_s"] == 30e-6
