"""The servo cycle: stream validated drive targets to the drives, one cycle at a time.

Each cycle (on the `CycleClock`'s absolute grid) sends the drives' targets and SYNC,
then checks what the drives said about the cycles before: faults (EMCY, lost
heartbeat, unexpected NMT state), feedback missing for `feedback_timeout` cycles, every
drive's CiA 402 state from its TPDO's statusword (`status_problem`: OPERATION ENABLED,
no following error bit, no bit the machine file marks fatal), and each axis's
following error against the target it was following. It publishes one
record per cycle (`CycleRecords`) and nothing else: no planning, no printing, no file.
The per-cycle path only indexes arrays prepared before the job.

What the loop is given, and by whom: the setpoint feed (`feed.SetpointFeed`), whose
rows the producer validated whole and keeps ahead of it; the drives, as an object with
`cyclic`, `send_targets`, `receive`, `reset_feedback`, `read_feedback`, `poll_faults`,
`quick_stop` and `node_ids` (`orthoglide.drivers.drive.DriveGroup`); the place to
publish its records; a `StopRequest`, and the command slot it polls each cycle; and
`stop_from(row)`, which gives the controlled stop's targets (counts) from the state in
a setpoint row.

Stopping: a stop request (Ctrl-C, SIGTERM, the run log failing) replaces the rest of the
stream by the stop's targets from the row last sent; a second signal during it is a
fault. A row the producer has not delivered when its cycle comes is a fault too. A fault
stops at once: no more frames, every drive quick-stopped by SDO; the caller disables
them. Anything raised inside the loop (the bus refusing a frame for longer than
`DriveGroup.send_cycle` retries, a bug) is a fault too, named in the result.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import can
import numpy as np

from orthoglide.drivers import cia402
from orthoglide.servo.clock import BUSY_TAIL_S, CycleClock, CycleStats
from orthoglide.servo.feed import SetpointFeed
from orthoglide.servo.operate import PAUSE, STATUS, Code, Operator, State
from orthoglide.servo.shared import Slot, packer
from orthoglide.servo.state import CycleRecords

log = logging.getLogger(__name__)


class Outcome(enum.StrEnum):
    """How a run ended; the value is what the run log's summary says."""

    COMPLETED = "completed"     # the stream ran to its end
    STOPPED = "stopped"         # on request, by the controlled stop
    FAULT = "fault"             # a drive or the loop failed; every drive was stopped
    REFUSED = "refused"         # nothing was enabled: the job or the drives were refused


@dataclass(frozen=True)
class LoopResult:
    outcome: Outcome
    reason: str
    cycles: int               # cycles run: each sent the targets and one SYNC
    stop_cycle: int | None    # the cycle at which a stop or fault was acted on
    worst_following_error: np.ndarray   # (3,) m
    timing: CycleStats
    paused_at: np.ndarray | None = None  # the cycle at which each of the job's pauses was taken (-1: not reached)


class StopRequest:
    """A flag the signal handlers set and the loop polls."""

    def __init__(self):
        self.reason: str | None = None
        self.signal: int | None = None      # the signal that asked, if one did
        self.abort: str | None = None       # a second signal: stop at once, as on a fault

    def __call__(self, reason: str, signum: int | None = None) -> None:
        if self.reason is None:
            self.reason, self.signal = reason, signum
        elif signum is not None and self.abort is None:
            self.abort = f"{reason} again during the controlled stop ({self.reason})"

    def once(self, reason: str, signum: int | None = None) -> None:
        """Ask for the controlled stop, never for the abort, however often (and however
        interleaved: a signal handler can interrupt its own earlier call) this comes."""
        if self.reason is None:
            self.reason, self.signal = reason, signum


@dataclass(frozen=True)
class AxisChecks:
    """What the loop checks each axis against, per axis in the drives' order."""

    names: tuple[str, ...]              # joint names, for messages
    counts_per_meter: np.ndarray        # (axes,)
    following_error: np.ndarray         # (axes,) m: largest |actual - commanded|
    feedback_timeout: int               # cycles without a TPDO before the job stops
    fatal_status_mask: np.ndarray | None = None   # (axes,) statusword bits that stop the job


#: What the statusword of a drive running CSP must show under `RUNNING_MASK` (plus the
#: machine file's fatal bits): OPERATION ENABLED (not QUICK STOP ACTIVE, not FAULT, not
#: disabled) and no following error (bit 13).
RUNNING_MASK = cia402.SW_STATES['OPERATION ENABLED'][0] | cia402.SW_CSP_FOLLOWING_ERROR
RUNNING = cia402.SW_STATES['OPERATION ENABLED'][1]
HOLD_CYCLES = 20          # cycles at rest on the path after a stop before the loop ends (the drives settle)
ESTOP_CYCLES = 100        # cycles the quick-stop controlword is still sent after the drives' ramps
_BIT_NAMES = {7: "warning", 8: "manufacturer-specific", 10: "target reached", 11: "internal limit active",
              14: "manufacturer-specific", 15: "manufacturer-specific"}


def status_problem(statusword: int, fatal_mask: int = 0) -> str | None:
    """What is wrong with a running drive's statusword, in words; None if nothing is."""
    statusword = int(statusword)
    state = cia402.state_of(statusword)
    if state != 'OPERATION ENABLED':
        return f"statusword 0x{statusword:04X} says {state}, not OPERATION ENABLED"
    if statusword & cia402.SW_CSP_FOLLOWING_ERROR:
        return f"statusword 0x{statusword:04X} says following error (bit 13)"
    bits = [b for b in range(16) if (statusword & fatal_mask) >> b & 1]
    if bits:
        return (f"statusword 0x{statusword:04X} has " + ", ".join(f"bit {b} ({_BIT_NAMES.get(b, 'bit')})" for b in bits)
                + " set, which the machine file marks fatal")
    return None


class ServoLoop:
    """Streams one job; `run` returns a `LoopResult`. The caller disables the drives."""

    def __init__(self, drives, feed: SetpointFeed, cycle_time: float, checks: AxisChecks,
                 records: CycleRecords, stop: StopRequest,
                 stop_from: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
                 operator: Operator, status: Slot | None = None, counts_per_row: np.ndarray | None = None,
                 quick_stop_time: float = 0.0, pauses: np.ndarray | None = None,
                 outputs: Sequence[tuple[int, tuple[can.Message, ...]]] = (), busy_tail_s: float = BUSY_TAIL_S):
        """stop_from(targets, velocity, acceleration): the joint-space stop's targets (counts) from a
        state; counts_per_row: (axes,) counts per row of the stream per m/s (cycle x counts/m x sign),
        what the interpolation between rows needs; quick_stop_time: s, the drives' longest quick stop
        ramp (`Machine.quick_stop_time`), for which an E-stop's controlword is sent before the end;
        pauses: the program's pauses (`operate.PAUSE`, in order of their rows), where path time
        stops until the operator resumes; outputs: (row, writes) of the tool events that switch an
        output, in order, each sent in the cycle whose target reaches its row (the tool at rest);
        busy_tail_s: the cycle clock's busy tail (`CycleClock`)."""
        self.drives, self.feed, self.cycle_time, self.checks = drives, feed, cycle_time, checks
        self.records, self.stop, self.stop_from = records, stop, stop_from
        self.operator, self.status = operator, status
        self.estop_cycles = math.ceil(quick_stop_time / cycle_time) + ESTOP_CYCLES
        self.counts_per_row = (np.asarray(counts_per_row, float) if counts_per_row is not None
                               else cycle_time * checks.counts_per_meter)
        self._worst = np.zeros(len(drives.node_ids))     # (axes,) m, so far
        pauses = np.zeros(0, PAUSE) if pauses is None else pauses
        # the rows with a sentinel past every row, so that the next pause is always one index away
        self.pause_rows = np.append(pauses["row"], math.inf)
        self.pause_kinds, self.pause_tools = pauses["pause"].copy(), pauses["tool"].copy()
        self.paused_at = np.full(len(pauses), -1, np.int64)
        self.output_rows = np.append(np.array([row for row, _ in outputs], float), math.inf)   # with a sentinel
        self.output_writes = [writes for _, writes in outputs]
        self.busy_tail_s = busy_tail_s
        self._clock: CycleClock | None = None

    def run(self) -> LoopResult:
        """Stream the job; whatever is raised inside is a fault, after which every drive is quick-stopped."""
        drives = self.drives
        try:
            with drives.cyclic():
                outcome, reason, stop_cycle, worst = self._run()
        except BaseException as exc:        # the bus, a bug, a KeyboardInterrupt: stop every drive
            if isinstance(exc, can.CanError):
                reason = f"the CAN bus refused a frame: {exc}"
                log.error("%s", reason)
            else:
                reason = f"{type(exc).__name__} in the servo loop: {exc}"
                log.exception("%s", reason)
            outcome, stop_cycle, worst = Outcome.FAULT, self.records.done, self._worst
        if outcome is Outcome.FAULT:
            log.error("stopping all drives: %s", reason)
            try:
                drives.quick_stop()
            except Exception as exc:                   # the faulty drive may not answer
                log.error("quick stop: %s", exc)
        stats = self._clock.stats() if self._clock is not None else CycleClock(self.cycle_time, capacity=1).stats()
        return LoopResult(outcome, reason, self.records.done, stop_cycle, worst.copy(), stats, self.paused_at.copy())

    def _run(self) -> tuple[Outcome, str, int | None, np.ndarray]:
        drives, checks = self.drives, self.checks
        axes_count = len(drives.node_ids)
        received = np.zeros(axes_count, np.int64)          # one consistent copy of the feedback per cycle
        actual = np.zeros(axes_count, np.int32)
        status = np.zeros(axes_count, np.uint16)
        fatal = (np.zeros(axes_count, np.uint16) if checks.fatal_status_mask is None
                 else np.asarray(checks.fatal_status_mask, np.uint16))
        running_mask = fatal | RUNNING_MASK
        masked = np.zeros(axes_count, np.uint16)
        wrong = np.zeros(axes_count, bool)
        # compared as bytes: one comparison of a few bytes, where a numpy reduction costs a microsecond
        all_running = np.full(axes_count, RUNNING, np.uint16).tobytes()
        exceeded = np.zeros(axes_count, bool)
        none_exceeded = exceeded.tobytes()
        records = self.records
        capacity = records.capacity
        feed = self.feed
        total, feed_capacity, targets_of, velocity_of = feed.total, feed.capacity, feed.targets, feed.velocity
        stopping = None          # the controlled stop's targets, once asked for
        clock = self._clock = CycleClock(self.cycle_time, capacity=capacity, busy_tail_s=self.busy_tail_s)
        history = 1 << max(8, (4 * checks.feedback_timeout).bit_length())   # releases kept for the following error
        # what went out, by axis and release: release r's targets in column (r + 1) % history, so
        # that the target the r-th TPDO followed (release r - 1's) is at axis * history + r % history
        sent = np.zeros((axes_count, history), np.int64)
        flat_sent = sent.ravel()
        offsets = np.arange(axes_count) * history
        followed = np.zeros(axes_count, np.int64)
        expected = np.zeros(axes_count, np.int64)
        error = np.zeros(axes_count)
        worst = self._worst = np.zeros(axes_count)
        limits, counts_per_meter, timeout = checks.following_error, checks.counts_per_meter, checks.feedback_timeout
        operator = self.operator
        status_slot = self.status
        status_packer = packer(STATUS)
        per_row = self.counts_per_row
        p0 = np.zeros(axes_count)                          # the interpolation's arrays, made before the job
        p1 = np.zeros(axes_count)
        m0 = np.zeros(axes_count)
        m1 = np.zeros(axes_count)
        c2 = np.zeros(axes_count)
        c3 = np.zeros(axes_count)
        value = np.zeros(axes_count)
        target = np.zeros(axes_count, np.int64)
        end = float(total - 1)
        pause_rows, pause_kinds, pause_tools, paused_at = self.pause_rows, self.pause_kinds, self.pause_tools, self.paused_at
        pause = 0                          # the next pause, its row, and how far path time may go before it
        pause_at = float(pause_rows[0])
        limit = min(pause_at, end)
        output_rows, output_writes = self.output_rows, self.output_writes
        output = 0                         # the next tool event that switches an output, and its row
        output_at = float(output_rows[0])
        tau, rate = 0.0, 1.0     # path time (rows of the stream) and its rate this cycle
        base = 0                 # release of row 0 of the joint-space stop
        estop_at = None          # release at which the E-stop went out
        at_rest = 0              # cycles sent at rest after a stop on the path
        outcome, reason, stop_cycle = Outcome.COMPLETED, "the job ran to its end", None
        drives.reset_feedback()
        clock.start()
        while True:
            grid = clock.wait_next()
            # Releases, not grid cycles, index the stream: after a stall of this loop the
            # next target follows the last one sent, so every pair of consecutive targets
            # on the bus is one the validation checked (a stall delays the job, it never
            # makes a target jump). The grid itself never drifts; stalls count as missed.
            i = clock.cycles - 1
            if i - records.taken >= capacity:
                return Outcome.FAULT, (f"the run log fell {capacity} cycles behind" if records.taken
                                       else "the run outlasted its log capacity"), i, worst
            if operator.poll():
                if operator.aborted is not None:
                    return Outcome.FAULT, operator.aborted, i, worst
                if operator.state is State.ESTOP and estop_at is None:
                    estop_at, stop_cycle = i, i
                    outcome, reason = Outcome.STOPPED, operator.reason
                elif operator.state is State.STOPPING and stop_cycle is None:
                    stop_cycle = i
                    outcome, reason = Outcome.STOPPED, operator.reason
            if self.stop.abort is not None:
                return Outcome.FAULT, self.stop.abort, i, worst
            if self.stop.reason is not None and stop_cycle is None:       # the servo process's own signal
                operator.act(Code.STOP, 0.0, self.stop.reason, self.stop.signal)
                stop_cycle = i
                outcome, reason = Outcome.STOPPED, self.stop.reason
            controlword = cia402.CW_ENABLE_OPERATION
            at = tau                                                     # the path time of this cycle's target
            if stopping is not None:                                     # the joint-space stop
                k = i - base
                if k >= len(stopping):
                    break
                target[:] = stopping[k]
            elif estop_at is not None:                                   # every drive's quick stop, this cycle
                if i - estop_at >= self.estop_cycles:
                    break
                controlword = cia402.CW_QUICK_STOP
            else:
                rate = operator.step()
                k = int(tau)
                if k >= end:
                    if not feed.has(total - 1):
                        return Outcome.FAULT, self._behind(total - 1), i, worst
                    target[:] = feed.row(total - 1)["targets"]
                    if tau > end:
                        break
                    tau = end + 1.0                                      # the last row is sent once
                    at = end
                elif not feed.has(k + 1):
                    # the producer fell behind: stop in joint space from what was sent last
                    stopping = self.stop_from(target, rate * feed.row(k)["velocity"],
                                              rate * rate * feed.row(k)["acceleration"])
                    base = i
                    stop_cycle, outcome, reason = i, Outcome.FAULT, self._behind(k + 1)
                    log.error("%s", reason)
                    target[:] = stopping[0]
                else:
                    u = tau - k
                    slot = k % feed_capacity
                    if u == 0.0:                                         # a whole row: the validated target
                        target[:] = targets_of[slot]
                    else:                                                # cubic Hermite in counts between rows
                        following = (k + 1) % feed_capacity
                        np.copyto(p0, targets_of[slot])
                        np.copyto(p1, targets_of[following])
                        np.multiply(velocity_of[slot], per_row, out=m0)
                        np.multiply(velocity_of[following], per_row, out=m1)
                        np.subtract(p1, p0, out=c2)
                        np.multiply(c2, -2.0, out=c3)
                        c3 += m0
                        c3 += m1
                        c2 *= 3.0
                        c2 -= m0
                        c2 -= m0
                        c2 -= m1
                        np.multiply(c3, u, out=value)
                        value += c2
                        value *= u
                        value += m0
                        value *= u
                        value += p0
                        np.rint(value, out=value)
                        np.copyto(target, value, casting="unsafe")
                    if k:
                        feed.consumed(k - 1)                             # rows k and k + 1 stay
                    if operator.state is State.STOPPED:
                        at_rest += 1
                        if at_rest > HOLD_CYCLES:
                            break
                    tau = min(tau + rate, limit) if rate else tau
                    if at == pause_at:                                   # on a pause's row: wait there
                        operator.paused(int(pause_kinds[pause]), float(pause_tools[pause]))
                        paused_at[pause] = i
                        pause += 1
                        pause_at = float(pause_rows[pause])
                        limit = min(pause_at, end)
            drives.send_targets(target, controlword, grid)
            while at >= output_at:                                       # the tool at rest on an event's row
                drives.send_outputs(output_writes[output])
                output += 1
                output_at = float(output_rows[output])
            sent[:, (i + 1) & (history - 1)] = target
            # -- what the drives said about the cycles before ------------------------------
            drives.receive()
            drives.read_feedback(received, status, actual)
            fault = drives.poll_faults(time.monotonic())       # EMCY, heartbeat lost or NMT state
            if fault is None and estop_at is None:      # after an E-stop the drives leave OPERATION ENABLED
                oldest = min(received.tolist())
                if i > timeout and i - oldest > timeout:
                    node = drives.node_ids[int(np.argmin(received))]
                    fault = f"drive {node}: no feedback for {i - oldest} cycles"
                elif oldest >= 0:
                    np.bitwise_and(status, running_mask, out=masked)
                    if masked.tobytes() != all_running:
                        np.not_equal(masked, RUNNING, out=wrong)
                        axis = int(np.argmax(wrong))
                        fault = (f"drive {drives.node_ids[axis]} ({checks.names[axis]}): "
                                 f"{status_problem(status[axis], int(fatal[axis]))}")
                    elif oldest >= 1:
                        # a TPDO of cycle r reports the position sampled at SYNC r: the drive was
                        # then following the target of cycle r - 1
                        np.bitwise_and(received, history - 1, out=followed)
                        followed += offsets
                        flat_sent.take(followed, out=expected)
                        np.subtract(actual, expected, out=error)
                        np.abs(error, out=error)
                        error /= counts_per_meter
                        np.maximum(worst, error, out=worst)
                        np.greater(error, limits, out=exceeded)
                        if exceeded.tobytes() != none_exceeded:
                            axis = int(np.argmax(error / limits))
                            fault = (f"drive {drives.node_ids[axis]} ({checks.names[axis]}): following error "
                                     f"{error[axis] * 1e3:.3f} mm exceeds {limits[axis] * 1e3:g} mm")
            records.put(i, grid, clock.last_lateness_ns / 1000.0, *target.tolist(), *status.tolist(),
                        *actual.tolist(), *error.tolist(), at, rate, operator.state)
            if status_slot is not None:
                status_slot.pack(status_packer, i, operator.echo, i, operator.state, tau, rate, operator.override,
                                 operator.pause, operator.tool)
            if fault is not None:
                return Outcome.FAULT, fault, i, worst
        return outcome, reason, stop_cycle, worst

    def _behind(self, row: int) -> str:
        return f"the setpoint producer fell behind: row {row} was not there in time"
