"""The planner: from a job to poses (t, C on the table, rho, kappa) along the whole path.

It samples the time law at the machine's cycle time, lets the job's strategy choose
the table position at every sample, closes the sliders by inverse kinematics (so the
tool is on the path whatever the strategy) and checks every pose: reachable, inside
the joint limits, clear of both kinds of singularity. A path that cannot be done is
refused with the path point and time that fail.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field, replace
from pathlib import Path as FilePath

import numpy as np

from orthoglide.model import kinematics as kin
from orthoglide.model.differences import ORDERS, UNITS, differences
from orthoglide.plan import redundancy
from orthoglide.config.job import Job
from orthoglide.config.limits import MAX_SLOW_DOWN
from orthoglide.config.machine import Machine
from orthoglide.model.path import ToolEvent
from orthoglide.plan.blend import BlendedPath, blend_path
from orthoglide.plan import joint_caps
from orthoglide.plan.forked import map_in_halves
from orthoglide.plan.timelaw import TimeLaw, build_time_law, segment_caps

CSV_HEADER = ("t", "x", "y", "rho1", "rho2", "rho3", "kappa")
LIMIT_TOLERANCE = 1e-6      # m: a joint this close to a soft limit is "on" it
GLOBAL_MARGIN_GUARDS = (1.0, 1.25, 1.5, 2.0)


class PlanError(Exception):
    """The job's path cannot be done with this strategy on this machine."""


@dataclass(frozen=True)
class Plan:
    """Poses at the samples of the time law; arrays share their first axis."""

    strategy: str
    t: np.ndarray           # (N,) s
    xy: np.ndarray          # (N, 2) m, C in the table frame
    rho: np.ndarray         # (N, 3) m
    kappa: np.ndarray       # (N,)
    assembly: int           # sign of det A_m along the plan (for forward kinematics)
    on_limit: np.ndarray    # (N,) bool: a joint sits on a limit
    notes: tuple[str, ...] = field(default=())   # what the strategy had to give up, if anything
    manipulability: np.ndarray | None = None      # (N,) w = sqrt(det(J J^T)) (sliders' part for `fixed`)
    objective: str = "kappa"                      # what `optimal` and `global` minimised
    events: tuple[tuple[int, ToolEvent], ...] = ()  # (sample, event): the tool events, at rest, in order
    blended: BlendedPath | None = None            # the path followed: blends, merges, stops, deviation
    first: int = 0                                # the job's sample index of row 0 (a window of the plan)

    @property
    def worst(self) -> int:
        return int(np.argmax(self.kappa))

    def limits_touched(self, machine: Machine) -> list[str]:
        touched = []
        for axis, joint in enumerate(machine.joints):
            if np.any(self.rho[:, axis] <= joint.soft_min + LIMIT_TOLERANCE):
                touched.append(f"{joint.name} min")
            if np.any(self.rho[:, axis] >= joint.soft_max - LIMIT_TOLERANCE):
                touched.append(f"{joint.name} max")
        return touched


def sample_times(duration: float, step: float) -> np.ndarray:
    """0, step, 2 step, ... up to the first sample at or after `duration` (clamped there)."""
    return _times(duration, step, 0, sample_count(duration, step))


def sample_count(duration: float, step: float) -> int:
    return int(np.ceil(duration / step - 1e-9)) + 1


def _times(duration: float, step: float, first: int, stop: int) -> np.ndarray:
    """Samples first .. stop - 1 of `sample_times`, the same numbers whatever the window."""
    return np.minimum(step * np.arange(first, stop), duration)


@dataclass(frozen=True)
class Schedule:
    """What a plan needs that is sized by the path, not by the job's cycles: the path,
    its time law and the strategy's choice of the table position, so that the poses of any
    window of samples can be planned alone (`plan_rows`) and agree, bit for bit, with the
    same samples of the whole plan."""

    job: Job
    strategy: str
    blended: BlendedPath
    law: TimeLaw
    step: float
    count: int                       # samples
    start: float                     # the table's position at the first sample
    notes: tuple[str, ...]
    events: tuple[tuple[int, ToolEvent], ...]
    spline: redundancy.BSpline | None = None            # global
    least_norm: tuple | None = None                     # least_norm: (nodes, rho1, slopes) in arc length

    @property
    def duration(self) -> float:
        return self.law.duration

    def xy(self, t: np.ndarray) -> np.ndarray:
        return self.blended.path.point(self.law.sample(t)[0])

    def table(self, first: int, stop: int) -> np.ndarray:
        """rho1 at samples first .. stop - 1."""
        t = _times(self.duration, self.step, first, stop)
        if self.strategy == "fixed":
            rho1 = np.full(len(t), self.start)
        elif self.strategy == "least_norm":
            rho1 = redundancy.hermite(*self.least_norm, self.law.sample(t)[0])
        elif self.strategy == "global":
            rho1 = self.spline(t)
        else:                            # optimal: from an anchor of the per-point search to one
            every = redundancy.ANCHOR_EVERY
            low, high = first - first % every, min(self.count - 1, -(-(stop - 1) // every) * every)
            rho1 = redundancy.path_optimum(self.job.machine, self.xy(_times(self.duration, self.step, low, high + 1)),
                                           self.job.objective)[first - low:stop - low]
            if first == 0:               # the same start as the others, to the last bit
                rho1[0] = self.start
        return rho1


def schedule_job(job: Job, strategy: str | None = None, *, step: float | None = None,
                 time_scale: float = 1.0) -> Schedule:
    """The job's path, time law and table schedule; raises `PlanError`.

    The time law keeps the joints' own limits along the path where the strategy's joints
    are known before the timing (`fixed`, `optimal`: `joint_caps`); for `global`, whose
    table schedule depends on the timing, from its first schedule, then planned once
    again on the law so bounded. `time_scale` > 1 runs the whole job that many times
    slower, s'(t) = s(t / scale): every axis slows down together and the poses along the
    path stay the same.
    """
    machine = job.machine
    strategy = strategy or job.strategy
    if strategy not in ("fixed", "optimal", "least_norm", "global"):
        raise PlanError(f"unknown strategy '{strategy}'")
    blended, law = timed_path(job)
    step = step or machine.motion.cycle_time
    if strategy == "optimal" and job.initial_table_position is not None:
        raise PlanError(f"optimal chooses the table position at every path point, the first included: "
                        f"initial_table_position ({job.initial_table_position:g} m) cannot be kept (the approach "
                        f"move takes the machine to the first pose); give it with fixed, least_norm or global")
    start = _start_table_position(job, blended.path.point(law.sample(np.zeros(1))[0]))
    if strategy in ("fixed", "optimal"):
        law = _bounded_law(job, blended, law, _rho_at(job, strategy, start)) or law
    schedule = _schedule(job, strategy, blended, law, step, start)
    if strategy == "global":
        spline = schedule.spline
        bounded = _bounded_law(job, blended, law,        # the table where the first plan has it at each s
                               lambda points, s: kin.inverse(machine.geometry, points, spline(law.time_at(s))))
        if bounded is not None:
            schedule = _schedule(job, strategy, blended, bounded, step, start)
    return schedule if time_scale == 1.0 else slowed(schedule, time_scale)


def slowed(schedule: Schedule, scale: float) -> Schedule:
    """The schedule run `scale` times slower, s'(t) = s(t / scale), with nothing planned again:
    the poses along the path stay the same and every axis slows down together (`global`'s
    table is the same B-spline on knots `scale` times apart; planned again at the slower
    timing, it would use the table's limits again, and the sliders' rates with it)."""
    spline = schedule.spline
    if spline is not None:
        spline = replace(spline, interval=spline.interval * scale)
    slower = _schedule(schedule.job, schedule.strategy, schedule.blended, schedule.law.scaled(scale), schedule.step,
                       schedule.start, spline=spline)
    return replace(slower, notes=schedule.notes)


def _schedule(job: Job, strategy: str, blended: BlendedPath, law: TimeLaw, step: float, start: float,
              spline: redundancy.BSpline | None = None) -> Schedule:
    machine = job.machine
    count = sample_count(law.duration, step)
    notes: list[str] = []
    events = tuple((_first_sample_at(law.arrivals[joint] - 1e-12, law.duration, step, count), event)
                   for joint, event in blended.events)
    schedule = Schedule(job, strategy, blended, law, step, count, start, (), events)
    if strategy == "least_norm":
        length = float(law.sample(_times(law.duration, step, count - 1, count))[0][0])
        path = blended.path
        schedule = replace(schedule, least_norm=redundancy.least_norm_nodes(machine, path.point, path.tangent,
                                                                            length, start))
    elif strategy == "global":
        schedule = replace(schedule, spline=spline or _global(schedule, notes))
    return replace(schedule, notes=tuple(notes))


def _rho_at(job: Job, strategy: str, start: float):
    """The strategy's joints at points of the plane (K, N, 2) -> (K, N, 3), as `joint_caps` asks for them."""
    geometry = job.machine.geometry
    if strategy == "fixed":
        return lambda points, s: kin.inverse(geometry, points, np.full(points.shape[:-1], start))

    def optimal(points: np.ndarray, s: np.ndarray) -> np.ndarray:
        # the nodes (row 0: the stencil's centres) along the path, then each stencil point from
        # its centre's optimum, a millimetre or so away
        centre = redundancy.path_optimum(job.machine, points[0], job.objective)
        around = redundancy.optimum_near(job.machine, points[1:].reshape(-1, 2),
                                         np.tile(centre, len(points) - 1), job.objective)
        return kin.inverse(geometry, points, np.concatenate([centre, around]).reshape(points.shape[:-1]))
    return optimal


def _bounded_law(job: Job, blended: BlendedPath, unbounded: TimeLaw, rho_at) -> TimeLaw | None:
    """The time law within the joints' bounds along the path (`joint_caps`); None where they need
    nothing. Refused past `limits.MAX_SLOW_DOWN` times the `unbounded` law's duration."""
    path, limits = blended.path, job.path_limits
    caps = segment_caps(path, np.array([seg.feed for seg in path.segments]), limits)
    bounds = joint_caps.speed_bounds(path, rho_at, job.machine, limits, caps, blended.stops)
    if bounds is None:
        return None
    bounded = build_time_law(path, limits, stops=blended.stops, holds=blended.holds, bounds=bounds)
    if bounded.duration > MAX_SLOW_DOWN * unbounded.duration:
        raise PlanError(f"the joints' limits need the path to take {bounded.duration:.6g} s, more than "
                        f"{MAX_SLOW_DOWN:g} times its {unbounded.duration:.6g} s at the tool's limits; "
                        "lower the feed or move the path where the joints can follow it")
    return bounded


def _first_sample_at(time: float, duration: float, step: float, count: int) -> int:
    """The first sample at or after `time` (count if none): a search of `sample_times` without the array."""
    def at(i: int) -> float:
        return float(_times(duration, step, i, i + 1)[0])

    i = min(max(0, int(np.ceil(time / step))), count)
    while i > 0 and at(i - 1) >= time:
        i -= 1
    while i < count and at(i) < time:
        i += 1
    return i


def plan_rows(schedule: Schedule, first: int, stop: int, assembly: int | None = None) -> Plan:
    """The poses of samples first .. stop - 1, checked; `assembly` that of the first sample
    (None: this window's first). Raises `PlanError` naming the sample's index in the job."""
    machine = schedule.job.machine
    strategy = schedule.strategy
    t = _times(schedule.duration, schedule.step, first, stop)
    xy = schedule.xy(t)
    rho = kin.inverse(machine.geometry, xy, schedule.table(first, stop))
    _check_poses(machine, t, xy, rho, strategy, first)
    k = kin.kappa(machine.geometry, xy, rho, with_table=strategy != "fixed")
    w = kin.manipulability(machine.geometry, xy, rho, with_table=strategy != "fixed")
    modes = kin.assembly_mode(machine.geometry, xy, rho)
    assembly = int(modes[0]) if assembly is None else assembly
    if np.any(modes != assembly):
        i = int(np.argmax(modes != assembly))
        raise PlanError(f"path point {first + i} (t = {t[i]:.4f} s) crosses a parallel singularity")
    on_limit = np.any((rho <= machine.soft_lower + LIMIT_TOLERANCE) | (rho >= machine.soft_upper - LIMIT_TOLERANCE),
                      axis=1)
    return Plan(strategy, t, xy, rho, k, assembly, on_limit, schedule.notes, w, schedule.job.objective.name,
                schedule.events, schedule.blended, first)


def plan_job(job: Job, strategy: str | None = None, *, step: float | None = None,
             time_scale: float = 1.0) -> Plan:
    """Plan the whole of the job's path with its strategy (or `strategy`); raises `PlanError`.

    `time_scale` > 1 runs the whole job that many times slower (see `schedule_job`).
    """
    schedule = schedule_job(job, strategy, step=step, time_scale=time_scale)
    return plan_rows(schedule, 0, schedule.count)


def timed_path(job: Job) -> tuple[BlendedPath, TimeLaw]:
    """The path the tool follows (blended within the tolerances) and its time law at the job's feeds."""
    blended = blend_path(job.path, job.machine.motion.blend)
    return blended, build_time_law(blended.path, job.path_limits, stops=blended.stops, holds=blended.holds)


def _start_table_position(job: Job, first_xy: np.ndarray) -> float:
    if job.initial_table_position is not None:
        return job.initial_table_position
    start = redundancy.per_point_optimum(job.machine, first_xy, job.objective)[0]
    if not np.isfinite(start):
        raise PlanError(f"path point 0 (t = 0.0000 s) at ({first_xy[0, 0]:.6g}, {first_xy[0, 1]:.6g}) m "
                        "cannot be reached with any table position within the joint limits")
    return float(start)


WINDOW_SAMPLES = 65536      # samples checked at a time where a whole-path property is wanted


def _global(schedule: Schedule, notes: list[str]) -> redundancy.BSpline:
    job, machine, start = schedule.job, schedule.job.machine, schedule.start
    # The schedule is optimised at its knots only; an objective whose optimum hugs the
    # singularity margin (1/w) can dip below it between knots. Then plan again with the
    # margin widened at the knots (and at the start, unless the job fixes it), which is
    # what the poses are checked against after all.
    margin = machine.motion.singularity_margin
    for guard in GLOBAL_MARGIN_GUARDS:
        # the table within the stream's own limits (the rate reserve's share kept for the ramps)
        knots_machine = replace(machine.reserved(), motion=replace(machine.motion, singularity_margin=margin * guard))
        if guard > 1 and job.initial_table_position is None:
            start = float(redundancy.per_point_optimum(knots_machine, schedule.xy(np.zeros(1)), job.objective)[0])
        try:
            spline = redundancy.global_schedule(knots_machine, schedule.xy, schedule.duration, start, job.objective)
        except ValueError as exc:
            raise PlanError(str(exc)) from None
        if all(map_in_halves(lambda first: _clear_of_singularities(machine, schedule, spline, first,
                                                                   min(first + WINDOW_SAMPLES, schedule.count)),
                             range(0, schedule.count, WINDOW_SAMPLES))):
            if guard > 1:
                notes.append(f"global: singularity margin widened {guard:g}x at the knots to keep it between them")
            break
    return spline


def _clear_of_singularities(machine: Machine, schedule: Schedule, spline, first: int, stop: int) -> bool:
    t = _times(schedule.duration, schedule.step, first, stop)
    xy = schedule.xy(t)
    parallel, serial = kin.singularity_distances(machine.geometry, xy, kin.inverse(machine.geometry, xy, spline(t)))
    return bool(np.all(np.minimum(parallel, serial) >= machine.motion.singularity_margin))


def _check_poses(machine: Machine, t: np.ndarray, xy: np.ndarray, rho: np.ndarray, strategy: str,
                 first: int = 0) -> None:
    """Refuse the first pose that is unreachable, outside the soft limits or too close to a singularity."""
    def fail(i: int, what: str) -> None:
        raise PlanError(f"{strategy}: path point {first + i} (t = {t[i]:.4f} s) at ({xy[i, 0]:.6g}, {xy[i, 1]:.6g}) m: {what}")

    bad = ~np.all(np.isfinite(rho), axis=1)
    if bad.any():
        fail(int(np.argmax(bad)), "out of the links' reach")
    for axis, joint in enumerate(machine.joints):
        outside = (rho[:, axis] < joint.soft_min - 1e-12) | (rho[:, axis] > joint.soft_max + 1e-12)
        if outside.any():
            i = int(np.argmax(outside))
            fail(i, f"{joint.name} at {rho[i, axis]:.9g} m is outside its soft limits {joint.soft_min:.9g}.."
                    f"{joint.soft_max:.9g} m (travel {joint.min:g}..{joint.max:g} m)")
    parallel, serial = kin.singularity_distances(machine.geometry, xy, rho)
    margin = machine.motion.singularity_margin
    for name, measure in (("parallel", parallel), ("serial", serial)):
        close = measure < margin
        if close.any():
            i = int(np.argmax(close))
            fail(i, f"too close to a {name} singularity ({measure[i]:.3g} < singularity_margin {margin:g})")


def dynamic_problems(plan: Plan, machine: Machine) -> list[str]:
    """Axes whose velocity or acceleration (finite differences of the plan) exceed their limits."""
    problems = []
    dt = plan.t[1] - plan.t[0] if len(plan.t) > 1 else 1.0
    for order, (what, unit) in enumerate(zip(ORDERS[:2], UNITS[:2]), start=1):
        if len(plan.t) <= order:
            continue
        rates = np.abs(differences(plan.rho, dt, order))
        for axis, joint in enumerate(machine.joints):
            limit = machine.limits[order - 1, axis]
            i = int(np.argmax(rates[:, axis]))
            if rates[i, axis] > limit * (1 + 1e-9):
                problems.append(f"{joint.name} {what} {rates[i, axis]:.4g} {unit} at t = {plan.t[i + order]:.4f} s "
                                f"exceeds its limit {limit:g} {unit}")
    return problems


def write_csv(plan: Plan, path: str | FilePath) -> None:
    """Write the plan with the header t,x,y,rho1,rho2,rho3,kappa (seconds, metres)."""
    data = np.column_stack([plan.t, plan.xy, plan.rho, plan.kappa])
    with open(path, "w", newline="") as f:
        f.write(",".join(CSV_HEADER) + "\n")
        np.savetxt(f, data, delimiter=",", fmt="%.12g")


def read_csv(path: str | FilePath) -> np.ndarray:
    """Read a plan CSV back as an (N, 7) array in the header's order."""
    with open(path, newline="") as f:
        header = next(csv.reader(f))
    if tuple(header) != CSV_HEADER:
        raise ValueError(f"{path}: not a plan file (header {header})")
    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
