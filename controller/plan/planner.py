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
from orthoglide.config.machine import Machine
from orthoglide.model.path import ToolEvent
from orthoglide.plan.blend import BlendedPath, blend_path
from orthoglide.plan.timelaw import TimeLaw, build_time_law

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
    count = int(np.ceil(duration / step - 1e-9))
    return np.minimum(step * np.arange(count + 1), duration)


def plan_job(job: Job, strategy: str | None = None, *, step: float | None = None,
             time_scale: float = 1.0) -> Plan:
    """Plan the job's path with its strategy (or `strategy`); raises `PlanError`.

    `time_scale` > 1 runs the whole job that many times slower, s'(t) = s(t / scale):
    every axis slows down together and the poses along the path stay the same.
    """
    machine = job.machine
    strategy = strategy or job.strategy
    blended, law = timed_path(job)
    law = law.scaled(time_scale)
    path = blended.path
    t = sample_times(law.duration, step or machine.motion.cycle_time)
    s, _, _ = law.sample(t)
    xy = path.point(s)
    if strategy == "optimal" and job.initial_table_position is not None:
        raise PlanError(f"optimal chooses the table position at every path point, the first included: "
                        f"initial_table_position ({job.initial_table_position:g} m) cannot be kept (the approach "
                        f"move takes the machine to the first pose); give it with fixed, least_norm or global")
    start = _start_table_position(job, xy[:1])
    notes: list[str] = []
    if strategy == "fixed":
        rho1 = np.full(len(t), start)
    elif strategy == "optimal":
        rho1 = redundancy.path_optimum(machine, xy, job.objective)
    elif strategy == "least_norm":
        rho1 = redundancy.least_norm(machine, path.point, path.tangent, s, start)
    elif strategy == "global":
        rho1 = _global(job, path, law, t, start, notes)
    else:
        raise PlanError(f"unknown strategy '{strategy}'")
    if strategy == "optimal":                  # the same start as the others, to the last bit
        rho1[0] = start
    rho = kin.inverse(machine.geometry, xy, rho1)
    _check_poses(machine, t, xy, rho, strategy)
    k = kin.kappa(machine.geometry, xy, rho, with_table=strategy != "fixed")
    w = kin.manipulability(machine.geometry, xy, rho, with_table=strategy != "fixed")
    assembly = kin.assembly_mode(machine.geometry, xy, rho)
    if np.any(assembly != assembly[0]):
        i = int(np.argmax(assembly != assembly[0]))
        raise PlanError(f"path point {i} (t = {t[i]:.4f} s) crosses a parallel singularity")
    on_limit = np.any((rho <= machine.soft_lower + LIMIT_TOLERANCE) | (rho >= machine.soft_upper - LIMIT_TOLERANCE),
                      axis=1)
    events = tuple((int(np.searchsorted(t, law.arrivals[joint] - 1e-12)), event) for joint, event in blended.events)
    return Plan(strategy, t, xy, rho, k, int(assembly[0]), on_limit, tuple(notes), w, job.objective.name,
                events, blended)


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


def _global(job: Job, path, law, t: np.ndarray, start: float, notes: list[str]) -> np.ndarray:
    machine = job.machine

    def xy_at(times: np.ndarray) -> np.ndarray:
        return path.point(law.sample(times)[0])

    # The schedule is optimised at its knots only; an objective whose optimum hugs the
    # singularity margin (1/w) can dip below it between knots. Then plan again with the
    # margin widened at the knots (and at the start, unless the job fixes it), which is
    # what the poses are checked against after all.
    margin = machine.motion.singularity_margin
    for guard in GLOBAL_MARGIN_GUARDS:
        knots_machine = replace(machine, motion=replace(machine.motion, singularity_margin=margin * guard))
        if guard > 1 and job.initial_table_position is None:
            start = float(redundancy.per_point_optimum(knots_machine, xy_at(t[:1]), job.objective)[0])
        try:
            spline = redundancy.global_schedule(knots_machine, xy_at, law.duration, start, job.objective)
        except ValueError as exc:
            raise PlanError(str(exc)) from None
        rho1 = spline(t)
        xy = xy_at(t)
        parallel, serial = kin.singularity_distances(machine.geometry, xy, kin.inverse(machine.geometry, xy, rho1))
        if np.all(np.minimum(parallel, serial) >= margin):
            if guard > 1:
                notes.append(f"global: singularity margin widened {guard:g}x at the knots to keep it between them")
            break
    return rho1


def _check_poses(machine: Machine, t: np.ndarray, xy: np.ndarray, rho: np.ndarray, strategy: str) -> None:
    """Refuse the first pose that is unreachable, outside the soft limits or too close to a singularity."""
    def fail(i: int, what: str) -> None:
        raise PlanError(f"{strategy}: path point {i} (t = {t[i]:.4f} s) at ({xy[i, 0]:.6g}, {xy[i, 1]:.6g}) m: {what}")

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
