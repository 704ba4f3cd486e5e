"""The pre-run checks: everything about a job that can be known without touching a bus.

One list, which `orthoglide check` prints and `orthoglide run` obeys (before any bus is
opened, and again from the drives' actual positions before any drive is enabled), so
that the two can never disagree: `run` refuses a job for exactly the problems listed
here. It runs the stages in order (plan, setpoints, validation of the encoded targets,
the drives' configuration, bus load) and gathers what each measured, so that a person
sees the whole picture and every problem at once.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from orthoglide.config.job import Job
from orthoglide.config.limits import MAX_CYCLES
from orthoglide.config.machine import Machine
from orthoglide.drivers.busload import BusLoadError, check_load, csp_frames, load
from orthoglide.drivers.drive import csp_configuration
from orthoglide.drivers.feedback import HEARTBEAT_TIMEOUT_PERIODS
from orthoglide.model import kinematics as kin
from orthoglide.model.path import ToolEvent
from orthoglide.plan.planner import Plan, PlanError, dynamic_problems, plan_job
from orthoglide.stream import setpoints as sp
from orthoglide.stream.validate import StreamReport, decode, validate

log = logging.getLogger(__name__)


@dataclass
class PreflightReport:
    """Labelled figures in the order they were measured, the problems found, and what passed."""

    facts: list[tuple[str, str]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    plan: Plan | None = None
    stream: sp.Setpoints | None = None
    validation: StreamReport | None = None      # with the targets, in counts, exactly as they will be sent

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, label: str, value: str) -> None:
        self.facts.append((label, value))


def slowed_stream(job: Job, start_pose: np.ndarray | None, plan: Plan) -> sp.Setpoints:
    """The setpoint stream of the job, planned again slower (every axis together) until it keeps time.

    The setpoint stage never re-plans; this is where the job's owner does, up to
    `MAX_TIME_SCALE` times slower than the job's own feeds, beyond which it is refused.
    """
    planned_duration = float(plan.t[-1])
    scale, needed = 1.0, sp.needed_time_scale(plan, job.machine)
    while True:
        if needed > 1.0 + 1e-12:
            scale *= needed * 1.02
            if scale > sp.MAX_TIME_SCALE:
                raise sp.SetpointError(f"the job needs to run more than {sp.MAX_TIME_SCALE:g} times slower than "
                                       f"planned to fit the joints' limits; lower the feed or the path's duration")
            if planned_duration * scale / job.machine.motion.cycle_time > MAX_CYCLES:
                raise sp.SetpointError(f"slowed {scale:.3g} times to fit the joints' limits, the job would take "
                                       f"more than MAX_CYCLES ({MAX_CYCLES}) cycles; lower the feed or split the job")
            log.info("slowing the job down: time scale %.4f", scale)
            plan = plan_job(job, plan.strategy, time_scale=scale)
        try:
            return sp.generate(plan, job.machine, start_pose, time_scale=scale, planned_duration=planned_duration)
        except sp.Stretched as exc:
            log.info("%s", exc)
            needed = exc.needed


def cyclic_frames(machine: Machine) -> tuple:
    """Every frame the machine's configuration puts on the bus per cycle, heartbeats included:
    the same count as `DriveGroup.frames_per_cycle`, which `run` checks again on the bus."""
    bus, first = machine.bus, machine.drives[0]
    return csp_frames(len(machine.drives), machine.motion.cycle_time, drive_heartbeat_period=bus.heartbeat_period,
                      controller_heartbeat_period=(bus.controller_heartbeat_period
                                                   if bus.controller_node_id is not None else None),
                      rpdo_bytes=first.rpdo_bytes, tpdo_bytes=first.tpdo_bytes)


def bus_load_fact(machine: Machine, frames) -> str:
    """The bus load line `check` prints and `run`'s summary keeps."""
    fraction = load(frames, machine.bus.bitrate, machine.motion.cycle_time)
    return (f"{fraction * 100:.1f} % worst case at {machine.bus.bitrate / 1000:g} kbit/s "
            f"(ceiling {machine.bus.load_ceiling * 100:g} %), heartbeats included")


def bus_load(machine: Machine, frames=None) -> float:
    """The worst-case load of the cyclic frames (default: `cyclic_frames`); `BusLoadError` above the ceiling."""
    bus, cycle = machine.bus, machine.motion.cycle_time
    return check_load(cyclic_frames(machine) if frames is None else frames, bus.bitrate, cycle, bus.load_ceiling)


def check_job(job: Job, start_pose: np.ndarray | None, plan: Plan | None = None) -> PreflightReport:
    """Every pre-run check of the job, with the approach from `start_pose`; `plan` if already made."""
    machine = job.machine
    report = PreflightReport()
    kinds = {}
    for segment in job.path.segments:
        name = type(segment).__name__.lower()
        kinds[name] = kinds.get(name, 0) + 1
    report.add("segments", f"{len(job.path.segments)} ({', '.join(f'{n} {k}' for k, n in kinds.items())}), "
                           f"{len(job.path.corners())} corners")
    report.add("path length", f"{job.path.length:.4f} m")
    report.add("strategy", job.strategy)
    try:
        plan = plan or plan_job(job)
    except PlanError as exc:
        report.problems.append(str(exc))
    else:
        report.plan = plan
        _plan_facts(report, job, plan)
        try:
            stream = slowed_stream(job, start_pose, plan)
            validation = validate(stream, machine)
        except (sp.SetpointError, PlanError) as exc:
            report.problems.append(str(exc))
        else:
            report.stream, report.validation = stream, validation
            _stream_facts(report, job, stream, validation)
    for drive in machine.drives:
        try:
            csp_configuration(drive.node_id, machine.motion.cycle_time, machine.bus.heartbeat_period,
                              int(round(drive.following_error * drive.counts_per_meter)))
        except ValueError as exc:
            report.problems.append(f"drive {drive.node_id} ({drive.name}) cannot be configured: {exc}")
    if machine.homing_order:
        report.add("homing", f"{', '.join(machine.homing_order)} must be referenced (orthoglide home): "
                             "run asks each drive before enabling any")
    frames = cyclic_frames(machine)
    report.add("bus load", bus_load_fact(machine, frames))
    bus = machine.bus
    report.add("watchdog", f"every drive stops {HEARTBEAT_TIMEOUT_PERIODS * bus.controller_heartbeat_period:g} s "
                           f"after the controller's last heartbeat (node {bus.controller_node_id}, every "
                           f"{bus.controller_heartbeat_period:g} s)" if bus.controller_node_id is not None else
               "none: bus.controller_node_id is not set, a drive holds its last target if the controller dies")
    try:
        bus_load(machine, frames)
    except BusLoadError as exc:
        report.problems.append(str(exc))
    return report


def tool_event_cycles(stream: sp.Setpoints) -> list[tuple[int, float, ToolEvent]]:
    """The plan's tool events at their cycles of the stream (the path follows the plan cycle by cycle)."""
    return [(stream.path_start + sample, (stream.path_start + sample) * stream.cycle_time, event)
            for sample, event in stream.plan.events]


def _plan_facts(report: PreflightReport, job: Job, plan: Plan) -> None:
    machine = job.machine
    blended = plan.blended
    if blended is not None:
        report.add("look-ahead", f"{blended.blends} corners blended, {blended.exact_stops} exact stops, "
                                 f"{blended.merged} lines merged; deviation from the programmed path "
                                 f"{blended.deviation * 1e6:.3f} um at most (blends {blended.blend_deviation * 1e6:.3f} um; "
                                 f"default tolerance {machine.motion.blend_tolerance * 1e6:g} um)")
    if plan.events:
        kinds: dict[str, int] = {}
        for _, event in plan.events:
            kinds[event.kind] = kinds.get(event.kind, 0) + 1
        report.add("tool events", f"{len(plan.events)} at rest ({', '.join(f'{n} {k}' for k, n in kinds.items())}), "
                                  "logged only: no output is wired")
    report.add("path duration", f"{plan.t[-1]:.3f} s at the job's feeds")
    worst = plan.worst
    report.add("kappa", f"max {plan.kappa[worst]:.4f} at t = {plan.t[worst]:.3f} s "
                        f"({plan.xy[worst, 0]:.4f}, {plan.xy[worst, 1]:.4f}) m, mean {plan.kappa.mean():.4f}")
    for axis, joint in enumerate(machine.joints):
        low, high = plan.rho[:, axis].min(), plan.rho[:, axis].max()
        report.add(f"{joint.name} travel", f"{low:.4f} .. {high:.4f} m planned, "
                                           f"{(low - joint.soft_min) * 1e3:.3f} / {(joint.soft_max - high) * 1e3:.3f} mm "
                                           f"inside the soft limits")
    parallel, serial = kin.singularity_distances(machine.geometry, plan.xy, plan.rho)
    report.add("singularity margins", f"parallel {parallel.min():.3f}, serial {serial.min():.3f} "
                                      f"(refused below {machine.motion.singularity_margin:g})")
    for problem in dynamic_problems(plan, machine):
        report.add("note", f"the plan itself: {problem} (the setpoint stage slows the job down)")


def _stream_facts(report: PreflightReport, job: Job, stream: sp.Setpoints, validation: StreamReport) -> None:
    machine = job.machine
    report.add("setpoints", f"{len(stream.position)} cycles of {machine.motion.cycle_time * 1e3:g} ms, "
                            f"approach {stream.path_start * machine.motion.cycle_time:.3f} s, "
                            f"stretch {stream.stretch * 100:.3f} %")
    for name, values in (("velocity", validation.velocity), ("acceleration", validation.acceleration),
                         ("jerk", validation.jerk)):
        report.add(f"peak {name}", ", ".join(f"{j.name} {100 * v:.1f} %" for j, v in zip(machine.joints, values)))
    sent = decode(machine, validation.targets)
    for axis, joint in enumerate(machine.joints):
        low, high = sent[:, axis].min(), sent[:, axis].max()
        past = max(joint.soft_min - low, high - joint.soft_max, 0.0)
        report.add(f"{joint.name} setpoints", f"{low:.4f} .. {high:.4f} m, {(low - joint.min) * 1e3:.4f} / "
                                              f"{(joint.max - high) * 1e3:.4f} mm inside the travel "
                                              f"(soft limits {joint.soft_margin * 1e3:g} mm inside it"
                                              + (f", passed by {past * 1e9:.0f} nm between poses)" if past else ")"))
    report.add("path deviation", f"{validation.path_deviation * 1e6:.3f} um as encoded "
                                 f"(tolerance {machine.motion.path_tolerance * 1e6:g} um)")
    report.add("encoding", ", ".join(f"{d.name} {1e9 / d.counts_per_meter:.3g} nm" for d in machine.drives)
               + " per count")
