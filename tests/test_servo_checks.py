"""Each of the servo loop's own checks, proven alone with the other safeguards out of the way.

The loop runs as in a job (ServoLoop with a DriveGroup on python-can's virtual bus and
simulated drives), streaming a ramp; a fault is injected into ONE drive while the others
stay healthy, in a way that only the check under test can see: the drive's EMCY lost for
the statusword check, the drive's own following-error window set far wider than the
loop's for the following-error check. Each test names the check that must fire and the
drive it must name, so that a check weakened to fire only when every drive is bad
(np.any -> np.all) or when every axis is off fails here.
"""

from __future__ import annotations

import threading
import time
import uuid

import can
import numpy as np
import pytest

from orthoglide.drivers.drive import DriveGroup
from orthoglide.drivers.sim_drive import SimulatedDrives
from orthoglide.servo.loop import AxisChecks, Outcome, ServoLoop, StopRequest
from orthoglide.servo.operate import STATUS, State
from orthoglide.servo.shared import Slot
from orthoglide.servo.state import ACTUAL, FOLLOWING_ERROR, GRID, RATE, SENT, STATE, STATUSWORD, TAU, CycleRecords
from servofeed import idle_operator, stop_here, whole_feed

NODES = (1, 2, 3)
START = (1_000, 200_000, 300_000)
COUNTS_PER_METER = 1e6                       # 1 um per count
LOOP_LIMIT = 0.5e-3                          # m: the loop's following-error limit, 500 counts
DRIVE_WINDOW = 1_000_000                     # counts: the drives' own window (1 m), out of the way
CYCLES = 3000
SLOPE = 20                                   # counts per cycle: 20 mm/s


@pytest.fixture
def rig():
    channel = f"checks-{uuid.uuid4().hex}"
    sims = SimulatedDrives("virtual", channel, NODES, positions=START).start()
    bus = can.Bus(interface="virtual", channel=channel)
    group = DriveGroup(bus, NODES, cycle_time=0.001, heartbeat_period=0.05,
                       following_error_windows=[DRIVE_WINDOW] * 3, timeout=0.5, boot_timeout=0.5).open()
    counts = group.bring_up()
    yield sims, group, counts
    for node in NODES:
        sims.recover(node)                   # the injected causes go, so that every drive comes down
    try:
        group.bring_down()
    finally:
        group.close()
        bus.shutdown()
        sims.stop()


def run_loop(group, counts, action=None, at=300, timeout=100):
    """Stream a ramp on every axis; `action()` once `at` cycles are published."""
    targets = (np.asarray(counts, np.int64)[None, :] + SLOPE * np.arange(CYCLES)[:, None]).astype(np.int32)
    records = CycleRecords(CYCLES + 100)
    checks = AxisChecks(("table", "slider_a", "slider_b"), np.full(3, COUNTS_PER_METER), np.full(3, LOOP_LIMIT), timeout)
    loop = ServoLoop(group, whole_feed(targets), 0.001, checks, records, StopRequest(), stop_here, idle_operator())

    def watch():
        while records.done < at:
            time.sleep(0.001)
        action()

    watcher = threading.Thread(target=watch, daemon=True) if action else None
    if watcher:
        watcher.start()
    result = loop.run()
    if watcher:
        watcher.join(5)
    return result, records


def test_a_healthy_ramp_runs_to_its_end(rig):
    sims, group, counts = rig
    result, records = run_loop(group, counts)
    assert result.outcome is Outcome.COMPLETED and result.cycles == CYCLES
    assert np.all(result.worst_following_error < LOOP_LIMIT)


def test_a_fault_statusword_of_one_drive_stops_the_loop_without_its_emcy(rig):
    sims, group, counts = rig
    sims.inject(2, 'lost_emcy')

    def fault():
        sims.inject(2, 'drive_fault')
    result, records = run_loop(group, counts, fault)
    assert result.outcome is Outcome.FAULT
    assert result.reason.startswith("drive 2 (slider_a): statusword 0x") and "says FAULT" in result.reason, result.reason
    assert not group.faults.log                          # no EMCY: the statusword alone told it
    assert result.stop_cycle < 300 + 50                  # within a few cycles of the fault


def test_a_following_error_of_one_axis_stops_the_loop_before_the_drive_notices(rig):
    sims, group, counts = rig

    def stall():
        sims.inject(3, 'following_error')                # slider_b's servo stops moving
    result, records = run_loop(group, counts, stall)
    assert result.outcome is Outcome.FAULT
    assert result.reason.startswith("drive 3 (slider_b): following error"), result.reason
    # the loop's limit is 500 counts at 20 counts per cycle: about 25 cycles after the stall
    assert 300 + 20 <= result.stop_cycle < 300 + 60
    assert not group.faults.log                          # the drive's own (1 m) window never tripped


def test_missing_feedback_of_one_drive_stops_the_loop_after_the_timeout(rig):
    sims, group, counts = rig

    def silence():
        sims.inject(1, 'silent')
    result, records = run_loop(group, counts, silence, timeout=50)
    assert result.outcome is Outcome.FAULT
    # the fault comes in the first cycle past the timeout after drive 1's last TPDO, which
    # answered a SYNC around the silencing (the drive's thread may be a few SYNCs behind)
    assert result.reason == "drive 1: no feedback for 51 cycles", result.reason
    assert 300 - 5 <= result.stop_cycle - 51 < 300 + 30


def test_a_run_that_would_outlast_its_records_stops_as_a_fault_before_overflowing_them(rig):
    sims, group, counts = rig
    targets = (np.asarray(counts, np.int64)[None, :] + SLOPE * np.arange(500)[:, None]).astype(np.int32)
    records = CycleRecords(200)
    checks = AxisChecks(("table", "slider_a", "slider_b"), np.full(3, COUNTS_PER_METER), np.full(3, LOOP_LIMIT), 100)
    result = ServoLoop(group, whole_feed(targets), 0.001, checks, records, StopRequest(), stop_here, idle_operator()).run()
    assert result.outcome is Outcome.FAULT and result.reason == "the run outlasted its log capacity"
    assert result.stop_cycle == 200 and records.done == 200


def test_each_cycle_is_published_whole_in_its_record_and_the_status_slot(rig):
    sims, group, counts = rig
    targets = (np.asarray(counts, np.int64)[None, :] + SLOPE * np.arange(400)[:, None]).astype(np.int32)
    records, status = CycleRecords(500), Slot(STATUS)
    checks = AxisChecks(("table", "slider_a", "slider_b"), np.full(3, COUNTS_PER_METER), np.full(3, LOOP_LIMIT), 100)
    operator = idle_operator()
    result = ServoLoop(group, whole_feed(targets), 0.001, checks, records, StopRequest(), stop_here, operator,
                       status).run()
    assert result.outcome is Outcome.COMPLETED and records.done == 400
    rows = records.read(0, 400)
    assert rows[:, SENT].tolist() == targets.tolist()                  # release i sent row i
    assert np.all(np.diff(rows[:, GRID]) >= 1) and rows[:, TAU].tolist() == list(range(400))
    assert np.all(rows[:, RATE] == 1.0) and np.all(rows[:, STATE] == State.RUNNING)
    late = rows[-1]
    assert late[STATUSWORD].tolist() == [0x1237] * 3                   # OPERATION ENABLED, following
    # the last TPDOs answered SYNCs of the last few cycles: their positions within a few cycles' slope
    assert np.all(np.abs(late[ACTUAL] - targets[-1]) <= 5 * SLOPE)
    assert np.all(late[FOLLOWING_ERROR] >= 0) and np.all(late[FOLLOWING_ERROR] <= result.worst_following_error)
    record = np.zeros((), STATUS)
    assert status.read(record) == 2 * 400
    assert (int(record["heartbeat"]), int(record["cycle"]), int(record["state"]), float(record["tau"]),
            float(record["rate"]), float(record["override"])) == (399, 399, State.RUNNING, 400.0, 1.0, 1.0)
    status.close()
    records.close()


@pytest.mark.parametrize("statusword,fatal,words", [
    (0x1237, 0, None),                                                       # running, following
    (0x0233, 0, "says SWITCHED ON, not OPERATION ENABLED"),
    (0x3237, 0, "says following error (bit 13)"),
    (0x12B7, 0x0080, "has bit 7 (warning) set, which the machine file marks fatal"),
    (0x9AB7, 0x8880, "has bit 7 (warning), bit 11 (internal limit active), bit 15 (manufacturer-specific) set"),
    (0x12B7, 0x0800, None),                                                  # a warning not marked fatal
])
def test_a_statusword_problem_is_named_in_words(statusword, fatal, words):
    from orthoglide.servo.loop import status_problem
    said = status_problem(statusword, fatal)
    assert said is None if words is None else (said.startswith(f"statusword 0x{statusword:04X} ") and words in said)
