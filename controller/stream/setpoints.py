"""Setpoints: jerk-limited three-axis positions at the bus cycle, from a plan, with Ruckig.

The plan gives poses at every cycle, but nothing in it bounds the joints' jerk. This
stage follows the plan's poses at waypoints (every `waypoint_interval`) with one Ruckig
trajectory per waypoint interval: each starts from the exact end state of the last,
ends at the waypoint's position, velocity and acceleration (finite differences of the
plan, so consistent), and has the interval as its minimum duration with all three axes
time-synchronised. Between waypoints the deviation from the plan grows as about
jerk x T^3 / 160: Ruckig's synchronised profiles use the full jerk limit, so at
500 m/s^3 it is about 5 um at T = 10 ms and 0.6 um at T = 5 ms (the default).

Ruckig stretches a segment whose limits cannot be met in time. That is never let
through: the whole job is re-planned slower (every axis together, same poses along the
path) until no segment stretches, up to `MAX_TIME_SCALE`, beyond which it is refused.
Before the path, a synchronised rest-to-rest move brings the machine from its current
pose to the first planned pose. `validate` checks the whole stream before anything moves.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from ruckig import ControlInterface, InputParameter, Ruckig, RuckigError, Synchronization, Trajectory

from orthoglide.model import kinematics as kin
from orthoglide.config.job import Job
from orthoglide.config.machine import Machine
from orthoglide.plan.planner import Plan, PlanError, plan_job

log = logging.getLogger(__name__)

MAX_TIME_SCALE = 8.0          # the slowest re-timing tried before a job is refused
LIMIT_SLACK = 1e-9            # relative slack on limits for floating-point noise


class SetpointError(Exception):
    """The job cannot be turned into a valid setpoint stream."""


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


class _Follower:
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
        for k, t in enumerate(times):
            p, v, a = trajectory.at_time(t)
            out_p[k], out_v[k], out_a[k] = p, v, a


def _waypoint_states(plan: Plan, every: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Waypoint indices and their (p, v, a): v and a by second-order finite differences."""
    velocity = np.gradient(plan.rho, plan.t, axis=0, edge_order=2)
    acceleration = np.gradient(velocity, plan.t, axis=0, edge_order=2)
    velocity[0] = velocity[-1] = 0.0       # the path starts and ends at rest
    acceleration[0] = acceleration[-1] = 0.0
    last = len(plan.t) - 1
    index = np.unique(np.append(np.arange(0, last, every), last))
    return index, plan.rho[index], velocity[index], acceleration[index]


def _follow(plan: Plan, machine: Machine, follower: _Follower) -> tuple[np.ndarray, ...] | None:
    """(p, v, a) at every plan cycle following its waypoints; None if Ruckig stretched a segment."""
    cycle = machine.motion.cycle_time
    every = int(round(machine.motion.waypoint_interval / cycle))
    index, wp, wv, wa = _waypoint_states(plan, every)
    count = len(plan.t)
    p = np.empty((count, 3))
    v = np.empty((count, 3))
    a = np.empty((count, 3))
    p[0], v[0], a[0] = wp[0], wv[0], wa[0]
    state = (wp[0].tolist(), wv[0].tolist(), wa[0].tolist())
    for i in range(len(index) - 1):
        first, last = index[i], index[i + 1]
        duration = (last - first) * cycle
        target = (wp[i + 1].tolist(), wv[i + 1].tolist(), wa[i + 1].tolist())
        try:
            trajectory = follower.move(state, target, duration)
        except RuckigError as exc:
            log.info("segment at t = %.4f s: %s", plan.t[first], exc)
            return None
        if trajectory.duration > duration * (1 + 1e-9) + 1e-12:
            log.info("segment at t = %.4f s stretched from %.4f to %.4f s", plan.t[first], duration,
                     trajectory.duration)
            return None
        follower.sample(trajectory, cycle * np.arange(1, last - first + 1),
                        p[first + 1:last + 1], v[first + 1:last + 1], a[first + 1:last + 1])
        # the next segment starts from where this one really ended (Ruckig may land a few
        # nanometres off its target; starting from the target would put a step in the stream)
        state = tuple(trajectory.at_time(duration))
    return p, v, a


def _needed_scale(plan: Plan, machine: Machine) -> float:
    """The time scale at which the plan's own velocity, acceleration and jerk fit the limits."""
    dt = machine.motion.cycle_time
    ratios = [1.0]
    for order, limit in ((1, machine.max_velocity), (2, machine.max_acceleration), (3, machine.max_jerk)):
        if len(plan.t) > order:
            peak = np.max(np.abs(np.diff(plan.rho, n=order, axis=0)), axis=0) / dt ** order
            ratios.append(float(np.max(peak / limit)) ** (1.0 / order))
    return max(ratios)


def approach(machine: Machine, start: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, ...]:
    """A synchronised rest-to-rest joint move from `start` to `target`, at every cycle."""
    follower = _Follower(machine)
    zeros = [0.0, 0.0, 0.0]
    trajectory = follower.move((list(map(float, start)), zeros, zeros), (list(map(float, target)), zeros, zeros), None)
    cycles = int(np.ceil(trajectory.duration / machine.motion.cycle_time - 1e-9))
    times = np.minimum(machine.motion.cycle_time * np.arange(cycles + 1), trajectory.duration)
    p, v, a = (np.empty((cycles + 1, 3)) for _ in range(3))
    follower.sample(trajectory, times, p, v, a)
    p[-1], v[-1], a[-1] = target, 0.0, 0.0
    return p, v, a


def generate(job: Job, start_pose: np.ndarray | None = None, plan: Plan | None = None) -> Setpoints:
    """The whole setpoint stream of a job: approach from `start_pose`, then the path.

    Raises `SetpointError` when no timing up to `MAX_TIME_SCALE` fits the limits.
    """
    machine = job.machine
    plan = plan or plan_job(job)
    planned_duration = float(plan.t[-1])
    follower = _Follower(machine)
    scale = 1.0
    needed = _needed_scale(plan, machine)
    while True:
        if needed > 1.0 + 1e-12:
            scale *= needed * 1.02
            if scale > MAX_TIME_SCALE:
                raise SetpointError(f"the job needs to run more than {MAX_TIME_SCALE:g} times slower than "
                                    f"planned to fit the joints' limits; lower the feed or the path's duration")
            log.info("slowing the job down: time scale %.4f", scale)
            try:
                plan = plan_job(job, plan.strategy, time_scale=scale)
            except PlanError as exc:
                raise SetpointError(str(exc)) from None
        followed = _follow(plan, machine, follower)
        if followed is not None:
            break
        needed = max(_needed_scale(plan, machine), 1.01)
    p, v, a = followed
    if start_pose is not None and np.max(np.abs(np.asarray(start_pose) - plan.rho[0])) > 1e-12:
        ap, av, aa = approach(machine, np.asarray(start_pose, dtype=float), plan.rho[0])
        p, v, a = (np.concatenate([x[:-1], y]) for x, y in ((ap, p), (av, v), (aa, a)))
        path_start = len(ap) - 1
    else:
        path_start = 0
    return Setpoints(machine.motion.cycle_time, p, v, a, path_start, plan, scale, planned_duration)


@dataclass(frozen=True)
class StreamReport:
    """What `validate` measured: the peaks per axis as fractions of their limits."""

    velocity: np.ndarray         # (3,) peak |finite-difference velocity| / limit
    acceleration: np.ndarray
    jerk: np.ndarray
    path_deviation: float        # m, largest distance of the tool from the planned point


def validate(setpoints: Setpoints, machine: Machine) -> StreamReport:
    """Check the whole stream before anything moves; raise `SetpointError` at the first fault.

    Every setpoint inside the joint limits; every finite difference (first, second and
    third, for velocity, acceleration and jerk) inside its limit; the tool (forward
    kinematics of the setpoints) within `path_tolerance` of the plan along the path.
    """
    p, dt, names = setpoints.position, setpoints.cycle_time, [j.name for j in machine.joints]
    t = setpoints.t

    def refuse(what: str, cycle: int, axis: int | None, value: float, limit: str) -> None:
        where = f"t = {t[cycle]:.4f} s (cycle {cycle})" + (f", {names[axis]}" if axis is not None else "")
        raise SetpointError(f"setpoint stream refused at {where}: {what} {value:.6g} {limit}")

    if not np.all(np.isfinite(p)):
        cycle = int(np.argmax(~np.all(np.isfinite(p), axis=1)))
        refuse("position", cycle, None, float("nan"), "is not a number")
    for axis, joint in enumerate(machine.joints):
        outside = (p[:, axis] < joint.min) | (p[:, axis] > joint.max)
        if outside.any():
            cycle = int(np.argmax(outside))
            refuse("position", cycle, axis, p[cycle, axis], f"m is outside {joint.min:g}..{joint.max:g} m")
    peaks = []
    for order, (what, limits, unit) in enumerate((("velocity", machine.max_velocity, "m/s"),
                                                 ("acceleration", machine.max_acceleration, "m/s^2"),
                                                 ("jerk", machine.max_jerk, "m/s^3")), start=1):
        diff = np.abs(np.diff(p, n=order, axis=0)) / dt ** order
        rounding = 2 ** order * 4 * np.finfo(float).eps * max(1.0, float(np.abs(p).max())) / dt ** order
        over = diff > limits * (1 + LIMIT_SLACK) + rounding
        if over.any():
            cycle, axis = np.unravel_index(int(np.argmax(over)), over.shape)
            refuse(what, int(cycle) + order, int(axis), diff[cycle, axis], f"{unit} exceeds {limits[axis]:g} {unit}")
        peaks.append(diff.max(axis=0) / limits if len(diff) else np.zeros(3))
    plan = setpoints.plan
    on_path = p[setpoints.path_start:]
    tool = kin.forward(machine.geometry, on_path, plan.assembly)
    deviation = np.linalg.norm(tool - plan.xy, axis=1)
    if not np.all(np.isfinite(deviation)) or deviation.max() > machine.motion.path_tolerance:
        cycle = int(np.argmax(np.where(np.isfinite(deviation), deviation, np.inf)))
        refuse("path deviation", setpoints.path_start + cycle, None, deviation[cycle] * 1e6,
               f"um exceeds path_tolerance {machine.motion.path_tolerance * 1e6:g} um")
    return StreamReport(peaks[0], peaks[1], peaks[2], float(deviation.max()))


def write_csv(setpoints: Setpoints, path) -> None:
    """Write t,rho1,rho2,rho3,v1,v2,v3 at every cycle (seconds, metres, m/s)."""
    data = np.column_stack([setpoints.t, setpoints.position, setpoints.velocity])
    with open(path, "w", newline="") as f:
        f.write("t,rho1,rho2,rho3,v1,v2,v3\n")
        np.savetxt(f, data, delimiter=",", fmt="%.15g")


def controlled_stop(machine: Machine, position, velocity, acceleration) -> np.ndarray:
    """Positions at every cycle of a synchronised stop to zero velocity and acceleration.

    Ruckig's velocity interface brings all three axes to rest at the same instant
    within their acceleration and jerk limits; the first row is the first cycle after
    the given state. Ruckig ignores position limits, so the ramp is clamped to the
    joints' travel (as a drive's software limit would): no setpoint outside it is sent.
    """
    follower = _Follower(machine)
    inp = follower.input
    inp.control_interface = ControlInterface.Velocity
    inp.synchronization = Synchronization.Time
    zeros = [0.0, 0.0, 0.0]
    trajectory = follower.move((list(map(float, position)), list(map(float, velocity)),
                                list(map(float, acceleration))), (zeros, zeros, zeros), None)
    cycles = max(1, int(np.ceil(trajectory.duration / machine.motion.cycle_time - 1e-9)))
    times = np.minimum(machine.motion.cycle_time * np.arange(1, cycles + 1), trajectory.duration)
    p, v, a = (np.empty((cycles, 3)) for _ in range(3))
    follower.sample(trajectory, times, p, v, a)
    clamped = np.clip(p, machine.lower, machine.upper)
    if np.any(clamped != p):
        log.warning("the stop ramp reaches a joint limit and is held there")
    return clamped
