"""Setpoints: jerk-limited three-axis positions at the bus cycle, from a plan, with Ruckig.

The plan gives poses at every cycle, but nothing in it bounds the joints' jerk. This
stage follows the plan's poses at waypoints (every `waypoint_interval`) with one Ruckig
trajectory per waypoint interval: each starts from the exact end state of the last,
ends at the waypoint's position, velocity and acceleration (finite differences of the
plan, so consistent), and has the interval as its minimum duration with all three axes
time-synchronised. Between waypoints the deviation from the plan grows as about
jerk x T^3 / 160: Ruckig's synchronised profiles use the full jerk limit, so at
500 m/s^3 it is about 5 um at T = 10 ms and 0.6 um at T = 5 ms (the default).

The stage takes a plan and the machine's limits, never the job: it does not plan.
Ruckig stretches a segment whose limits cannot be met in time; that is never let
through: `follow` raises `Stretched`, and whoever owns the job plans it again slower
(`needed_time_scale` says how much slower the plan's own rates need it). Before the
path, a synchronised rest-to-rest move brings the machine from its current pose to the
first planned pose. `orthoglide.stream.validate` checks the whole stream before
anything moves.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from itertools import chain

import numpy as np
from ruckig import InputParameter, Ruckig, RuckigError, Synchronization, Trajectory

from orthoglide.config.machine import Machine
from orthoglide.model.differences import peaks
from orthoglide.plan.planner import Plan

log = logging.getLogger(__name__)



class SetpointError(Exception):
    """The plan cannot be turned into a valid setpoint stream."""


class Stretched(SetpointError):
    """Ruckig would stretch a segment: the plan must run slower (at least `needed` times)."""

    def __init__(self, message: str, needed: float):
        super().__init__(message)
        self.needed = needed


@dataclass(frozen=True)
class Setpoints:
    """Joint positions at every cycle; index 0 is t = 0, the path starts at `path_start`."""

    cycle_time: float
    position: np.ndarray        # (M, 3) m
    velocity: np.ndarray        # (M, 3) m/s, Ruckig's own, for the stop ramp
    acceleration: np.ndarray    # (M, 3) m/s^2
    path_start: int             # first cycle of the path (after the approach move)
    plan: Plan                  # the plan followed, at the timing actually used
    time_scale: float           # 1.0: the job's own timing; > 1: slowed down this much
    planned_duration: float     # s, the path's duration at the job's own timing

    @property
    def t(self) -> np.ndarray:
        return self.cycle_time * np.arange(len(self.position))

    @property
    def path_duration(self) -> float:
        return self.cycle_time * (len(self.position) - 1 - self.path_start)

    @property
    def stretch(self) -> float:
        """Relative lengthening of the path's duration against the plan at the job's timing."""
        return self.path_duration / self.planned_duration - 1.0


class Follower:
    """One reusable Ruckig calculator for three synchronised axes at the machine's limits."""

    def __init__(self, machine: Machine):
        self.ruckig = Ruckig(3)
        self.input = InputParameter(3)
        self.input.max_velocity = machine.max_velocity.tolist()
        self.input.max_acceleration = machine.max_acceleration.tolist()
        self.input.max_jerk = machine.max_jerk.tolist()
        self.input.synchronization = Synchronization.Time
        self.trajectory = Trajectory(3)

    def move(self, start: tuple, target: tuple, minimum_duration: float | None) -> Trajectory:
        """The trajectory from (p, v, a) to (p, v, a) in at least `minimum_duration`."""
        inp = self.input
        inp.current_position, inp.current_velocity, inp.current_acceleration = start
        inp.target_position, inp.target_velocity, inp.target_acceleration = target
        inp.minimum_duration = minimum_duration
        self.ruckig.calculate(inp, self.trajectory)
        return self.trajectory

    def sample(self, trajectory: Trajectory, times: np.ndarray, out_p, out_v, out_a) -> None:
        states = np.array([trajectory.at_time(t) for t in times.tolist()])      # (n, 3: p v a, 3)
        out_p[:], out_v[:], out_a[:] = states[:, 0], states[:, 1], states[:, 2]


def rates(rho: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration of rows of a plan by second-order finite differences (numpy's
    `gradient` on non-uniform samples, edge order 2, written out so that a row's value is the
    same whatever window of rows it is computed in: exact in the rows two or more from an
    end of the window that is not an end of the path)."""
    def gradient(f: np.ndarray) -> np.ndarray:
        dx = np.diff(t)[:, None]
        out = np.empty_like(f)
        dx1, dx2 = dx[:-1], dx[1:]
        a = -(dx2) / (dx1 * (dx1 + dx2))
        b = (dx2 - dx1) / (dx1 * dx2)
        c = dx1 / (dx2 * (dx1 + dx2))
        out[1:-1] = a * f[:-2] + b * f[1:-1] + c * f[2:]
        dx1, dx2 = dx[0], dx[1]
        out[0] = (-(2. * dx1 + dx2) / (dx1 * (dx1 + dx2)) * f[0] + (dx1 + dx2) / (dx1 * dx2) * f[1]
                  - dx1 / (dx2 * (dx1 + dx2)) * f[2])
        dx1, dx2 = dx[-2], dx[-1]
        out[-1] = (dx2 / (dx1 * (dx1 + dx2)) * f[-3] - (dx2 + dx1) / (dx1 * dx2) * f[-2]
                   + (2. * dx2 + dx1) / (dx2 * (dx1 + dx2)) * f[-1])
        return out

    velocity = gradient(rho)
    return velocity, gradient(velocity)


class Tracker:
    """Follows a plan's waypoints (every `waypoint_interval`) window by window, with Ruckig's
    state carried from each segment to the next, so that the rows of the stream come out the
    same whether the plan is followed whole or in pieces."""

    def __init__(self, machine: Machine, count: int):
        self.machine = machine
        self.follower = Follower(machine)
        self.cycle = machine.motion.cycle_time
        self.every = int(round(machine.motion.waypoint_interval / self.cycle))
        self.count = count                       # the plan's samples
        self.state: tuple | None = None          # (p, v, a) at the last row given
        self.segment_times: dict[int, list[float]] = {}

    def waypoint(self, i: int) -> int:
        """The first waypoint at or after sample i: every `every`-th sample, and the last."""
        return min(-(-i // self.every) * self.every, self.count - 1)

    def rows(self, plan: Plan, first: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a) at samples first .. stop - 1, stop - 1 a waypoint and `first` the sample after
        the last row given (0 at the start); `plan` holds samples first - 2 .. stop + 1 (as far
        as the path goes). `Stretched` if a segment cannot keep time (its `needed` is an
        estimate from that segment alone: the caller knows the whole plan)."""
        if stop - 1 != self.waypoint(stop - 1):
            raise ValueError(f"sample {stop - 1} is not a waypoint")
        velocity, acceleration = rates(plan.rho, plan.t)
        if plan.first == 0:                                    # the path starts and ends at rest
            velocity[0] = acceleration[0] = 0.0
        if plan.first + len(plan.t) == self.count:
            velocity[-1] = acceleration[-1] = 0.0
        if first == 0:
            row = -plan.first
            self.state = (plan.rho[row].tolist(), velocity[row].tolist(), acceleration[row].tolist())
            flat = list(chain.from_iterable(self.state))
        else:
            flat = []
        start = first - 1 if first > 0 else 0
        ends = []
        while (ends[-1] if ends else start) < stop - 1:
            ends.append(self.waypoint((ends[-1] if ends else start) + 1))
        rows = np.array(ends) - plan.first
        targets = np.stack([plan.rho[rows], velocity[rows], acceleration[rows]], axis=1).tolist()
        lows, highs = [j.min for j in self.machine.joints], [j.max for j in self.machine.joints]
        move, limit, keep = self.follower.move, 1 + 1e-9, flat.extend
        for end, target in zip(ends, targets):
            duration = (end - start) * self.cycle
            try:
                trajectory = move(self.state, target, duration)
            except RuckigError as exc:
                raise Stretched(f"segment at t = {plan.t[start - plan.first]:.4f} s: {exc}", 1.01) from None
            if trajectory.duration > duration * limit + 1e-12:
                raise Stretched(f"segment at t = {plan.t[start - plan.first]:.4f} s stretched from {duration:.4f} to "
                                f"{trajectory.duration:.4f} s", stretch_scale(trajectory.duration / duration))
            for extrema, low, high in zip(trajectory.position_extrema, lows, highs):
                if extrema.min < low or extrema.max > high:
                    _keep_in_travel(trajectory, self.machine, float(plan.t[start - plan.first]))
            states = list(map(trajectory.at_time, self._times(end - start)))
            keep(chain.from_iterable(chain.from_iterable(states)))
            # the next segment starts from where this one really ended (Ruckig may land a few
            # nanometres off its target; starting from the target would put a step in the stream)
            self.state = states[-1]
            start = end
        # rows of (p, v, a) x 3 axes, as three (rows, 3) arrays
        p, v, a = np.fromiter(flat, float, len(flat)).reshape(-1, 3, 3).transpose(1, 0, 2).copy()
        return p, v, a

    def _times(self, cycles: int) -> list[float]:
        """The sampling times of a segment of `cycles` cycles, from one cycle to its end."""
        times = self.segment_times.get(cycles)
        if times is None:
            # the last is the segment's duration to the bit, (end - start) * cycle as `rows` has it
            times = self.segment_times[cycles] = [k * self.cycle for k in range(1, cycles + 1)]
        return times


def stretch_scale(ratio: float) -> float:
    """The time scale to try next for a segment Ruckig needs `ratio` times longer for.

    Slowing the plan k times leaves a segment's cycles as they are and shrinks what they
    must do: its displacement by about k, its end velocities by k, its accelerations by
    k^2. The time the segment needs then falls as about k^-p with p between 1 and 2 (about
    1.85 measured on a move from rest), so sqrt(ratio) rarely slows a job more than it
    needs, and takes one or two tries where steps of a few percent took dozens."""
    return max(1.01, ratio ** 0.5)


def follow(plan: Plan, machine: Machine) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p, v, a) at every cycle of a whole plan; `Stretched` if a segment cannot keep time."""
    try:
        return Tracker(machine, len(plan.t)).rows(plan, 0, len(plan.t))
    except Stretched as exc:
        raise Stretched(str(exc), max(needed_time_scale(plan, machine), exc.needed)) from None


def _keep_in_travel(trajectory: Trajectory, machine: Machine, start: float) -> None:
    """Refuse a segment whose continuous trajectory (Ruckig's exact extrema) leaves the hard travel.

    The plan keeps within the soft limits; this makes sure that what the segments do
    between the plan's poses stays within the travel, not only at the sampled cycles.
    """
    for axis, (joint, extrema) in enumerate(zip(machine.joints, trajectory.position_extrema)):
        if extrema.min < joint.min or extrema.max > joint.max:
            beyond = extrema.max if extrema.max > joint.max else extrema.min
            raise SetpointError(f"between the poses at t = {start:.4f} and {start + trajectory.duration:.4f} s, "
                                f"{joint.name} would reach {beyond:.9g} m, outside its travel "
                                f"{joint.min:g}..{joint.max:g} m; raise joints.{joint.name}.soft_margin "
                                f"(now {joint.soft_margin:g} m)")


def needed_time_scale(plan: Plan, machine: Machine) -> float:
    """The time scale at which the plan's own velocity, acceleration and jerk fit the limits (>= 1).

    Running a plan k times slower divides its n-th rates by k^n, hence the n-th roots.
    """
    use = peaks(plan.rho, machine.motion.cycle_time) / machine.limits
    return max(1.0, *(float(np.max(use[order])) ** (1.0 / (order + 1)) for order in range(3)))


def approach(machine: Machine, start: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, ...]:
    """A synchronised rest-to-rest joint move from `start` to `target`, at every cycle."""
    follower = Follower(machine)
    zeros = [0.0, 0.0, 0.0]
    trajectory = follower.move((list(map(float, start)), zeros, zeros), (list(map(float, target)), zeros, zeros), None)
    _keep_in_travel(trajectory, machine, 0.0)
    cycles = int(np.ceil(trajectory.duration / machine.motion.cycle_time - 1e-9))
    times = np.minimum(machine.motion.cycle_time * np.arange(cycles + 1), trajectory.duration)
    p, v, a = (np.empty((cycles + 1, 3)) for _ in range(3))
    follower.sample(trajectory, times, p, v, a)
    p[-1], v[-1], a[-1] = target, 0.0, 0.0
    return p, v, a


def generate(plan: Plan, machine: Machine, start_pose: np.ndarray | None, *, time_scale: float = 1.0,
             planned_duration: float | None = None) -> Setpoints:
    """The setpoint stream of a plan: the approach from `start_pose` (None: none), then the path.

    `time_scale` and `planned_duration` say how the plan was timed against the job's own
    feeds, for the stream's figures; `Stretched` when a segment cannot keep time.
    """
    p, v, a = follow(plan, machine)
    if start_pose is not None and np.max(np.abs(np.asarray(start_pose) - plan.rho[0])) > 1e-12:
        ap, av, aa = approach(machine, np.asarray(start_pose, dtype=float), plan.rho[0])
        p, v, a = (np.concatenate([x[:-1], y]) for x, y in ((ap, p), (av, v), (aa, a)))
        path_start = len(ap) - 1
    else:
        path_start = 0
    planned = float(plan.t[-1]) if planned_duration is None else planned_duration
    return Setpoints(machine.motion.cycle_time, p, v, a, path_start, plan, time_scale, planned)


def write_csv(setpoints: Setpoints, path) -> None:
    """Write t,rho1,rho2,rho3,v1,v2,v3 at every cycle (seconds, metres, m/s)."""
    data = np.column_stack([setpoints.t, setpoints.position, setpoints.velocity])
    with open(path, "w", newline="") as f:
        f.write("t,rho1,rho2,rho3,v1,v2,v3\n")
        np.savetxt(f, data, delimiter=",", fmt="%.15g")
