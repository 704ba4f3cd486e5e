"""Validation of a setpoint stream, whole, before anything moves: what it checks is what is sent.

The positions are checked as computed and again as the drives will receive them,
encoded to counts and decoded back (`orthoglide.drivers.scaling`), so that a coarse or
overflowing scale, or a rounding that leaves the travel, is refused here and not met on
the bus. Rates are judged by `orthoglide.model.differences`, the estimator the planner
and the setpoint stage use too.

A pause (M0, M1 with optional stop, M6) stops the servo loop on a row of the stream,
which it then sends again until the operator resumes. That is part of what is
validated: at each pause row the stream is checked with the row sent twice and three
times. A row sent more often adds only differences of equal rows (zeros) to those of
three times (the highest difference spans four rows), so the two cases prove every
length of pause. A pause row that fails (the stream does not stand still there: `global`
moves the table through the tool's exact stops) is listed in `unpaused` with the reason,
and `run.checks` refuses the job: a program pause that would not pause is no pause.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orthoglide.config.machine import Machine
from orthoglide.drivers.scaling import ScalingError, to_counts, to_meters
from orthoglide.model import kinematics as kin
from orthoglide.model.differences import ORDERS, UNITS, differences
from orthoglide.model.path import PAUSE_KINDS
from orthoglide.stream.setpoints import SetpointError, Setpoints

LIMIT_SLACK = 1e-9            # relative slack on limits for floating-point noise


@dataclass(frozen=True)
class StreamReport:
    """What `validate` measured (peaks per axis as fractions of their limits) and the targets it checked."""

    velocity: np.ndarray         # (3,) peak |finite-difference velocity| / limit
    acceleration: np.ndarray
    jerk: np.ndarray
    path_deviation: float        # m, largest distance of the tool from the planned point, as encoded
    targets: np.ndarray          # (M, 3) int32: the drive counts that were checked, to be sent as they are


def encode(machine: Machine, position: np.ndarray) -> np.ndarray:
    """Joint positions (N, 3) m as drive targets (N, 3) int32, refusing any outside the travel.

    The last check before encoding: whatever produced `position`, no target outside the
    joint limits, and none that int32 counts cannot carry, ever becomes a frame.
    """
    position = np.asarray(position, dtype=float)
    outside = (position < machine.lower) | (position > machine.upper) | ~np.isfinite(position)
    if outside.any():
        cycle, axis = np.argwhere(outside)[0]
        joint = machine.joints[axis]
        raise SetpointError(f"refusing to send {joint.name} = {position[cycle, axis]:.9g} m (cycle {cycle}): "
                            f"outside {joint.min:g}..{joint.max:g} m")
    try:
        return to_counts(position, *_scaling(machine)).astype(np.int32)
    except ScalingError as exc:
        raise SetpointError(f"the drives' counts cannot carry the stream: {exc}") from None


def decode(machine: Machine, counts: np.ndarray) -> np.ndarray:
    """Drive counts (N, 3) as the joint positions (m) they command."""
    return to_meters(counts, *_scaling(machine))


def _scaling(machine: Machine) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    drives = machine.drives
    return (np.array([d.counts_per_meter for d in drives]), np.array([d.sign for d in drives]),
            np.array([d.offset for d in drives]))


class StreamValidator:
    """Validates a stream piece by piece, in order, as `validate` does whole: the pairs (and
    triples, quadruples) of rows across the seam between two pieces are checked like any
    other, and a piece passes exactly when the same rows would pass in the whole stream.

    Every position inside the joint limits; every finite difference (velocity, acceleration,
    jerk) inside its limit, the targets' with the allowance that rounding to whole counts
    adds and no more (|n-th difference of the rounding| <= 2^(n-1) counts); the tool
    (forward kinematics of the targets) within `path_tolerance` of the plan along the path.
    """

    TAIL = 3                         # rows carried across a seam: the jerk's differences
    PAUSE_COPIES = (1, 2)            # a pause sends its row again this often: every other length follows

    def __init__(self, machine: Machine, cycle_time: float, assembly: int, pauses=()):
        """pauses: the stream's rows at which the servo loop may stand still (`pause_rows`)."""
        self.machine, self.dt, self.assembly = machine, cycle_time, assembly
        self.pauses = sorted(int(p) for p in pauses)
        self._next_pause = 0
        self._recent = np.empty((0, 3))              # the last sent rows, for a pause near a seam
        self.unpaused: list[tuple[int, str]] = []   # pause rows the stream cannot stand still on, and why
        self.names = [j.name for j in machine.joints]
        # positions are inside the travel before their rates are judged: |p| is bounded by it
        self.magnitude = max(1.0, float(np.abs(np.r_[machine.lower, machine.upper]).max()))
        self.quantum = count_quantum(machine)
        self.tails = (np.empty((0, 3)), np.empty((0, 3)))
        self.use = np.zeros((3, 3))                # peak |difference| / limit: order x axis
        self.deviation = 0.0
        self.low = np.full(3, np.inf)               # the targets' extremes, decoded (m)
        self.high = np.full(3, -np.inf)
        self.cycles = 0                             # rows validated

    def add(self, position: np.ndarray, path_xy: np.ndarray) -> np.ndarray:
        """Validate the next rows; `path_xy` is the plan's tool point of the last len(path_xy)
        rows (those on the path). Returns their targets in counts; `SetpointError` at a fault."""
        first = self.cycles
        tail, sent_tail = self.tails
        use = self._check(np.concatenate([tail, position]), first - len(tail), np.zeros(3), "")
        targets = encode(self.machine, position)
        sent = decode(self.machine, targets)
        self._check(np.concatenate([sent_tail, sent]), first - len(tail), self.quantum, "encoded ")
        if len(path_xy):
            deviation = path_deviation(self.machine, sent[len(sent) - len(path_xy):], path_xy, self.assembly)
            tolerance = self.machine.motion.path_tolerance
            if not np.all(np.isfinite(deviation)) or deviation.max() > tolerance:
                row = int(np.argmax(np.where(np.isfinite(deviation), deviation, np.inf)))
                self._refuse("path deviation", first + len(sent) - len(path_xy) + row, None, deviation[row] * 1e6,
                             f"um exceeds path_tolerance {tolerance * 1e6:g} um")
            self.deviation = max(self.deviation, float(deviation.max()))
        self.use = np.maximum(self.use, use)
        self.low, self.high = np.minimum(self.low, sent.min(axis=0)), np.maximum(self.high, sent.max(axis=0))
        self.tails = (np.concatenate([tail, position])[-self.TAIL:], np.concatenate([sent_tail, sent])[-self.TAIL:])
        self._check_pauses(sent, first, final=False)
        self.cycles += len(position)
        return targets

    def close(self) -> None:
        """The stream is complete: check the pauses within reach of its end (the final hold repeats
        the last row after it, as the loop sends it)."""
        self._check_pauses(np.empty((0, 3)), self.cycles, final=True)

    def _check_pauses(self, sent: np.ndarray, first: int, final: bool) -> None:
        """Each pause whose rows p - 3 .. p + 3 have come, with row p sent twice and three times."""
        reach = self.TAIL
        rows = np.concatenate([self._recent, sent])
        start = first - len(self._recent)
        end = start + len(rows)
        while self._next_pause < len(self.pauses) and (final or self.pauses[self._next_pause] + reach < end):
            row = self.pauses[self._next_pause]
            self._next_pause += 1
            if not len(rows) or row >= end:
                continue                         # past the stream's end: nothing to stand still on
            # before row 0 the drives stand where it is; after the last row the final hold repeats it
            around = np.clip(np.arange(row - reach, row + reach + 1), max(start, 0), end - 1) - start
            uses = []
            try:
                for copies in self.PAUSE_COPIES:
                    held = rows[np.concatenate([around[:reach + 1], np.full(copies, around[reach]),
                                                around[reach + 1:]])]
                    uses.append(check_limits(held, self.quantum, self.machine, self.dt,
                                             lambda what, at, *rest: self._refuse(f"a pause there: {what}", row, *rest),
                                             "encoded ", self.magnitude))
            except SetpointError as exc:
                self.unpaused.append((row, str(exc)))
            else:
                self.use = np.max([self.use, *uses], axis=0)
        self._recent = rows[-2 * reach:]

    def _refuse(self, what: str, cycle: int, axis: int | None, value: float, limit: str) -> None:
        where = f"t = {cycle * self.dt:.4f} s (cycle {cycle})" + (f", {self.names[axis]}" if axis is not None else "")
        raise SetpointError(f"setpoint stream refused at {where}: {what} {value:.6g} {limit}")

    def _check(self, position: np.ndarray, first: int, quantum: np.ndarray, what: str) -> np.ndarray:
        """Limits of rows `first`.. (rates allowed `quantum` m of rounding per axis); the peak uses."""
        return check_limits(position, quantum, self.machine, self.dt,
                            lambda what, row, *rest: self._refuse(what, first + row, *rest), what, self.magnitude)


def check_limits(position: np.ndarray, quantum: np.ndarray, machine: Machine, dt: float, refuse, what: str = "",
                 magnitude: float | None = None) -> np.ndarray:
    """Travel and rate limits of `position` (N, 3) m, rates allowed `quantum` m of rounding per axis
    (and the floating point rounding of positions up to `magnitude` m, default the travel's);
    `refuse(what, row, axis, value, limit)` raises at the first fault. The peak uses (3, 3)."""
    if magnitude is None:
        magnitude = max(1.0, float(np.abs(np.r_[machine.lower, machine.upper]).max()))
    if not np.all(np.isfinite(position)):
        refuse(f"{what}position", int(np.argmax(~np.all(np.isfinite(position), axis=1))), None,
               float("nan"), "is not a number")
    for axis, joint in enumerate(machine.joints):
        outside = (position[:, axis] < joint.min) | (position[:, axis] > joint.max)
        if outside.any():
            row = int(np.argmax(outside))
            refuse(f"{what}position", row, axis, position[row, axis], f"m is outside {joint.min:g}..{joint.max:g} m")
    use = np.zeros((3, 3))
    for order, (name, unit) in enumerate(zip(ORDERS, UNITS), start=1):
        limits = machine.limits[order - 1]
        diff = np.abs(differences(position, dt, order))
        rounding = 2 ** order * 4 * np.finfo(float).eps * magnitude / dt ** order
        allowed = limits * (1 + LIMIT_SLACK) + rounding + 2 ** (order - 1) * quantum / dt ** order
        over = diff > allowed
        if over.any():
            row, axis = np.unravel_index(int(np.argmax(over)), over.shape)
            refuse(f"{what}{name}", int(row) + order, int(axis), diff[row, axis], f"{unit} exceeds {limits[axis]:g} {unit}")
        if len(diff):
            use[order - 1] = diff.max(axis=0) / limits
    return use


def count_quantum(machine: Machine) -> np.ndarray:
    """(3,) m: one count of each drive, the rounding the encoded targets' rates are allowed."""
    return 1.0 / np.array([d.counts_per_meter for d in machine.drives])


def path_deviation(machine: Machine, sent: np.ndarray, planned_xy: np.ndarray, assembly) -> np.ndarray:
    """Distance (m) of the tool, by forward kinematics of the sent joint positions, from the planned points."""
    return np.linalg.norm(kin.forward(machine.geometry, sent, assembly) - planned_xy, axis=1)


def validate(setpoints: Setpoints, machine: Machine) -> StreamReport:
    """Check the whole stream before anything moves (`StreamValidator`, in one piece); raise
    `SetpointError` at the first fault. Returns the figures and the targets."""
    validator = StreamValidator(machine, setpoints.cycle_time, setpoints.plan.assembly,
                                pause_rows(setpoints.path_start, setpoints.plan.events))
    targets = validator.add(setpoints.position, setpoints.plan.xy)
    validator.close()
    return StreamReport(*validator.use, validator.deviation, targets)


def pause_rows(path_start: int, events) -> list[int]:
    """The stream's rows of the plan's pauses (M0, M1, M6; `events` as (sample, ToolEvent)), whether
    or not the run stops at an M1: the stream is validated for both."""
    return [path_start + sample for sample, event in events if event.kind in PAUSE_KINDS]
