"""The job's stream in chunks of path time: plan, setpoints, encoding and validation over a window.

A long job is never held whole. `chunks` runs the pipeline over consecutive pieces of
the path (10 s by default) and yields, per piece, the targets in counts (what goes on the
bus), the stream's velocity and acceleration (the controlled stop starts from them), the
plan's poses and a BLAKE2b digest of the targets. Each stage gets the overlap it needs:
the plan is sampled a few rows beyond each end (the waypoints' finite differences), the
per-point optimum from an anchor of its search to one, Ruckig's state is carried from
piece to piece, and the validation carries the last rows across each seam. The pieces'
boundaries sit on waypoints and on the optimum's anchors, so the concatenation of the
pieces is, bit for bit, the stream of the whole job (a test), and a second run gives the
same digests: what the first pass validated is what the producer sends.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from orthoglide.model.differences import peaks
from orthoglide.plan import redundancy
from orthoglide.plan.planner import Plan, Schedule, plan_rows
from orthoglide.stream.setpoints import Setpoints, Tracker, approach
from orthoglide.stream.validate import StreamValidator, pause_rows

CHUNK_SECONDS = 10.0          # s of path per chunk
BEFORE, AFTER = 3, 2          # plan rows sampled beyond a chunk: the jerk's differences, the waypoints' rates


@dataclass(frozen=True)
class Window:
    """Samples first .. stop - 1 of the plan, with `plan` holding from `first - before` to
    `stop + AFTER` (as far as the path goes) for the stages that look across the ends."""

    first: int
    stop: int
    plan: Plan

    @property
    def before(self) -> int:
        return self.first - self.plan.first

    def rows(self) -> Plan:
        """The plan's rows first .. stop - 1 alone."""
        piece = slice(self.before, self.before + self.stop - self.first)
        p = self.plan
        return Plan(p.strategy, p.t[piece], p.xy[piece], p.rho[piece], p.kappa[piece], p.assembly, p.on_limit[piece],
                    p.notes, None if p.manipulability is None else p.manipulability[piece], p.objective, p.events,
                    p.blended, self.first)


@dataclass(frozen=True)
class Chunk:
    """Rows first .. first + len(targets) - 1 of the stream, validated."""

    index: int
    first: int                    # the stream's cycle of row 0
    targets: np.ndarray           # (n, 3) int32 counts, exactly as they go on the bus
    position: np.ndarray          # (n, 3) m as computed
    velocity: np.ndarray          # (n, 3) m/s, Ruckig's own
    acceleration: np.ndarray      # (n, 3) m/s^2
    path_start: int               # the stream's first cycle of the path (after the approach)
    window: Window                # the plan's samples these rows follow
    digest: bytes

    @property
    def stop(self) -> int:
        return self.first + len(self.targets)


def digest(targets: np.ndarray) -> bytes:
    """BLAKE2b of the targets as sent: little-endian int32, row by row."""
    return hashlib.blake2b(np.ascontiguousarray(targets, dtype="<i4").tobytes(), digest_size=16).digest()


def chunk_samples(schedule: Schedule, seconds: float = CHUNK_SECONDS) -> int:
    """Samples per chunk: about `seconds`, a multiple of the waypoint interval and of the
    per-point optimum's anchors, so that no stage's piece straddles a boundary."""
    machine = schedule.job.machine
    every = int(round(machine.motion.waypoint_interval / machine.motion.cycle_time))
    unit = every * redundancy.ANCHOR_EVERY // math.gcd(every, redundancy.ANCHOR_EVERY)
    return unit * max(1, int(round(seconds / schedule.step / unit)))


def windows(schedule: Schedule, seconds: float = CHUNK_SECONDS) -> Iterator[Window]:
    """The plan in windows: samples (B_k, B_k+1] for boundaries B_k every `chunk_samples`
    (the first from sample 0), each planned with its overlap; `PlanError` at the first bad pose."""
    size, count = chunk_samples(schedule, seconds), schedule.count
    assembly = None
    first = 0
    while first < count:
        stop = min(count, (first // size + 1) * size + 1)
        plan = plan_rows(schedule, max(0, first - BEFORE), min(count, stop + AFTER), assembly)
        assembly = plan.assembly
        yield Window(first, stop, plan)
        first = stop


class StreamBuilder:
    """Turns the plan's windows, in order, into validated chunks of the stream."""

    def __init__(self, schedule: Schedule, start_pose: np.ndarray | None):
        self.machine = schedule.job.machine
        self.generator = self.machine.reserved()      # made within these limits, validated within the machine's
        self.start_pose = None if start_pose is None else np.asarray(start_pose, dtype=float)
        self.tracker = Tracker(self.generator, schedule.count)
        self.events, self.count = schedule.events, schedule.count
        self.validator: StreamValidator | None = None
        self.path_start = 0
        self.index = 0

    def follow(self, window: Window) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The path's rows of the window: `Stretched` or `SetpointError` (a segment leaving the travel)."""
        return self.tracker.rows(window.plan, window.first, window.stop)

    def finish(self, window: Window, p: np.ndarray, v: np.ndarray, a: np.ndarray) -> Chunk:
        """The chunk of those rows (the approach before the first), validated; `SetpointError`."""
        rows = window.rows()
        if window.first == 0:
            start = self.start_pose
            if start is not None and np.max(np.abs(start - rows.rho[0])) > 1e-12:
                ap, av, aa = approach(self.generator, start, rows.rho[0])
                p, v, a = (np.concatenate([x[:-1], y]) for x, y in ((ap, p), (av, v), (aa, a)))
                self.path_start = len(ap) - 1
            self.validator = StreamValidator(self.machine, self.machine.motion.cycle_time, window.plan.assembly,
                                             pause_rows(self.path_start, self.events))
        first = self.validator.cycles
        targets = self.validator.add(p, rows.xy)
        if window.stop == self.count:
            self.validator.close()
        chunk = Chunk(self.index, first, targets, p, v, a, self.path_start, window, digest(targets))
        self.index += 1
        return chunk

    def chunk(self, window: Window) -> Chunk:
        return self.finish(window, *self.follow(window))


def chunks(schedule: Schedule, start_pose: np.ndarray | None, seconds: float = CHUNK_SECONDS) -> Iterator[Chunk]:
    """The job's validated stream, chunk by chunk: the approach from `start_pose` (None: none),
    then the path of `schedule` (planned at the time scale the first pass found). Raises
    `PlanError`, `Stretched` or `SetpointError` at the chunk where the whole job would."""
    builder = StreamBuilder(schedule, start_pose)
    for window in windows(schedule, seconds):
        yield builder.chunk(window)


def plan_peaks(window: Window, cycle_time: float) -> np.ndarray:
    """Peak |difference| per order and axis of the window's rows, the pairs from the row before included."""
    return peaks(window.plan.rho[:window.before + window.stop - window.first], cycle_time)


def assemble(pieces: list[Chunk], cycle_time: float, time_scale: float,
             planned_duration: float) -> tuple[Setpoints, np.ndarray]:
    """The whole stream and its targets from all of a job's chunks (for whoever still needs it whole)."""
    rows = [c.window.rows() for c in pieces]
    first = rows[0]
    plan = Plan(first.strategy, *(np.concatenate([getattr(r, name) for r in rows]) for name in ("t", "xy", "rho", "kappa")),
                first.assembly, np.concatenate([r.on_limit for r in rows]), first.notes,
                np.concatenate([r.manipulability for r in rows]), first.objective, first.events, first.blended)
    position, velocity, acceleration, targets = (np.concatenate([getattr(c, name) for c in pieces])
                                                 for name in ("position", "velocity", "acceleration", "targets"))
    stream = Setpoints(cycle_time, position, velocity, acceleration, pieces[0].path_start, plan, time_scale, planned_duration)
    return stream, targets
