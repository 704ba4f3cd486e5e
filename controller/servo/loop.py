"""The servo cycle: stream a validated setpoint stream to the drives, one cycle at a time.

Each cycle (on the `CycleClock`'s absolute grid) sends the three pre-encoded RPDOs and
then SYNC, and checks what the drives said about the cycles before: faults (EMCY, lost
heartbeat, a FAULT statusword), feedback missing for `feedback_timeout_cycles`, and
each axis's following error against the target it was following. The per-cycle path
only indexes arrays prepared before the job.

Stopping: a stop request (Ctrl-C, SIGTERM) replaces the rest of the stream by the
controlled stop ramp from the state last commanded, then the drives are disabled. A
fault stops at once: no more RPDOs, every drive quick-stopped by SDO, then disabled.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from orthoglide.drivers import cia402
from orthoglide.drivers.drive import DriveError, DriveGroup
from orthoglide.drivers.scaling import to_counts

from orthoglide.config.machine import Machine
from orthoglide.servo.runlog import RunLog
from orthoglide.servo.clock import CycleClock, CycleStats
from orthoglide.stream.setpoints import Setpoints, controlled_stop

log = logging.getLogger(__name__)

HOLD_CYCLES = 20              # cycles the final position is held before the drives are disabled


@dataclass(frozen=True)
class LoopResult:
    outcome: str              # 'completed', 'stopped' (on request) or 'fault'
    reason: str
    cycles: int               # cycles run: each sent the RPDOs and one SYNC
    stop_cycle: int | None    # the cycle at which a stop or fault was acted on
    worst_following_error: np.ndarray   # (3,) m
    timing: CycleStats


class StopRequest:
    """A flag the signal handlers set and the loop polls."""

    def __init__(self):
        self.reason: str | None = None

    def __call__(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason


def joint_counts(machine: Machine, position: np.ndarray) -> np.ndarray:
    """Joint positions (N, 3) m as drive targets (N, 3) int32, refusing any outside the travel.

    The last check before encoding: whatever produced `position`, no target outside
    the joint limits ever becomes a frame.
    """
    position = np.asarray(position, dtype=float)
    outside = (position < machine.lower) | (position > machine.upper) | ~np.isfinite(position)
    if outside.any():
        cycle, axis = np.argwhere(outside)[0]
        raise ValueError(f"refusing to send {machine.joints[axis].name} = {position[cycle, axis]:.9g} m "
                         f"(cycle {cycle}): outside {machine.joints[axis].min:g}..{machine.joints[axis].max:g} m")
    columns = [to_counts(position[:, axis], d.counts_per_meter, d.sign, d.offset)
               for axis, d in enumerate(machine.drives)]
    return np.column_stack(columns).astype(np.int32)


class ServoLoop:
    """Streams one job; `run` returns a `LoopResult`. The caller disables the drives."""

    def __init__(self, group: DriveGroup, machine: Machine, stream: Setpoints, runlog: RunLog,
                 stop: StopRequest, progress=None, progress_period: float = 0.25):
        self.group, self.machine, self.stream, self.runlog = group, machine, stream, runlog
        self.stop, self.progress = stop, progress
        targets = joint_counts(machine, stream.position)
        self.targets = np.concatenate([targets, np.repeat(targets[-1:], HOLD_CYCLES, axis=0)])
        self.counts_per_meter = np.array([d.counts_per_meter for d in machine.drives])
        self.limits = np.array([d.following_error for d in machine.drives])
        self.timeout = machine.bus.feedback_timeout_cycles
        self.progress_every = max(1, int(progress_period / machine.motion.cycle_time))

    def run(self) -> LoopResult:
        group, bus, machine = self.group, self.group.bus, self.machine
        feedback, faults, sync = group.feedback, group.faults, group.sync
        received = np.zeros_like(feedback.received_cycle)      # one consistent copy per cycle
        actual = np.zeros_like(feedback.position_actual_value)
        status = np.zeros_like(feedback.statusword)
        records = self.runlog.records
        capacity = len(records)
        targets, streams = self.targets, group.streams(self.targets)
        total = len(targets)
        clock = CycleClock(machine.motion.cycle_time, capacity=capacity)
        sent = np.zeros((capacity, 3), np.int64)              # what went out, by release
        flat_sent = sent.ravel()
        followed = np.zeros(3, np.int64)
        expected = np.zeros(3, np.int64)
        error = np.zeros(3)
        worst = np.zeros(3)
        axes = np.arange(3)
        base = 0                 # release of row 0 of the active targets
        k = -1                   # row of the active targets sent last
        outcome, reason, stop_cycle = "completed", "the job ran to its end", None
        feedback.reset()
        clock.start()
        while True:
            grid = clock.wait_next()
            # Releases, not grid cycles, index the stream: after a stall of this loop the
            # next setpoint follows the last one sent, so every pair of consecutive targets
            # on the bus is one the validation checked (a stall delays the job, it never
            # makes a target jump). The grid itself never drifts; stalls count as missed.
            i = clock.cycles - 1
            if i >= capacity:
                outcome, reason, stop_cycle = "fault", "the run outlasted its log capacity", i
                break
            if self.stop.reason is not None and stop_cycle is None:
                stop_cycle = i
                targets = self._stop_targets(k if base == 0 else len(self.stream.position) - 1)
                streams, total, base = group.streams(targets), len(targets), i
                outcome, reason = "stopped", self.stop.reason
            k = i - base
            if k >= total:
                break
            for stream in streams:
                bus.send(stream.frame(k))
            bus.send(sync)
            sent[i] = targets[k]
            # -- what the drives said about the cycles before ------------------------------
            feedback.snapshot(received, status, actual)
            fault = None
            if faults.poll(time.monotonic()):            # EMCY, heartbeat lost or NMT state
                fault = str(faults.first)
            elif i > self.timeout and i - received.min() > self.timeout:
                node = group.node_ids[int(np.argmin(received))]
                fault = f"drive {node}: no feedback for {i - int(received.min())} cycles"
            elif np.any(status & cia402.SW_FAULT):
                axis = int(np.argmax(status & cia402.SW_FAULT))
                fault = f"drive {group.node_ids[axis]}: statusword 0x{int(status[axis]):04X} says FAULT"
            elif received.min() >= 1:
                # a TPDO of cycle r reports the position sampled at SYNC r: the drive was
                # then following the target of cycle r - 1
                np.subtract(received, 1, out=followed)
                followed *= 3
                followed += axes
                np.take(flat_sent, followed, out=expected)
                np.subtract(actual, expected, out=error)
                np.abs(error, out=error)
                error /= self.counts_per_meter
                np.maximum(worst, error, out=worst)
                if np.any(error > self.limits):
                    axis = int(np.argmax(error / self.limits))
                    fault = (f"drive {group.node_ids[axis]} ({machine.joints[axis].name}): following error "
                             f"{error[axis] * 1e3:.3f} mm exceeds {self.limits[axis] * 1e3:g} mm")
            row = records[i]
            row[0] = grid
            row[1] = (time.monotonic_ns() - clock.deadline_ns(grid)) / 1000.0
            row[2:5] = sent[i]
            row[5:8] = status
            row[8:11] = actual
            row[11:14] = error
            self.runlog.done = i + 1
            if fault is not None:
                outcome, reason, stop_cycle = "fault", fault, i
                break
            if self.progress is not None and i % self.progress_every == 0:
                self.progress(i, base + total, worst, clock.late, clock.missed)
        if outcome == "fault":
            log.error("stopping all drives: %s", reason)
            try:
                group.quick_stop()
            except DriveError as exc:                   # the faulty drive may not answer
                log.error("quick stop: %s", exc)
        return LoopResult(outcome, reason, self.runlog.done, stop_cycle, worst.copy(), clock.stats())

    def _stop_targets(self, last: int) -> np.ndarray:
        """The controlled stop from the state of stream row `last`, then a hold (counts)."""
        last = min(max(last, 0), len(self.stream.position) - 1)
        ramp = controlled_stop(self.machine, self.stream.position[last], self.stream.velocity[last],
                               self.stream.acceleration[last])
        log.info("controlled stop from stream row %d: %d cycles of ramp", last, len(ramp))
        counts = joint_counts(self.machine, ramp)
        return np.concatenate([counts, np.repeat(counts[-1:], HOLD_CYCLES, axis=0)])
