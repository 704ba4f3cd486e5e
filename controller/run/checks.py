"""The pre-flight check: everything about a job that can be known without touching a bus.

It runs the same stages as `run` (plan, setpoints, validation, bus load) and gathers
what each measured, so that a person sees the whole picture and every problem at once.
`run` refuses a job for exactly the problems listed here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from orthoglide.drivers.busload import BusLoadError, check_load, csp_payload_sizes, load

from orthoglide.model import kinematics as kin
from orthoglide.stream import setpoints as sp
from orthoglide.config.job import Job
from orthoglide.plan.planner import PlanError, dynamic_problems, plan_job


@dataclass
class PreflightReport:
    """Labelled figures in the order they were measured, and the problems found."""

    facts: list[tuple[str, str]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    stream: sp.Setpoints | None = None

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, label: str, value: str) -> None:
        self.facts.append((label, value))


def bus_load(job: Job) -> float:
    """The worst-case load of the cyclic frames; raises `BusLoadError` above the ceiling."""
    bus, cycle = job.machine.bus, job.machine.motion.cycle_time
    return check_load(csp_payload_sizes(len(job.machine.drives)), bus.bitrate, cycle, bus.load_ceiling)


def check_job(job: Job, start_pose: np.ndarray | None) -> PreflightReport:
    machine = job.machine
    report = PreflightReport()
    kinds = {}
    for segment in job.path.segments:
        name = type(segment).__name__.lower()
        kinds[name] = kinds.get(name, 0) + 1
    report.add("segments", f"{len(job.path.segments)} ({', '.join(f'{n} {k}' for k, n in kinds.items())}), "
                           f"{len(job.path.corners())} corners (exact stops)")
    report.add("path length", f"{job.path.length:.4f} m")
    report.add("strategy", job.strategy)
    try:
        plan = plan_job(job)
    except PlanError as exc:
        report.problems.append(str(exc))
        plan = None
    if plan is not None:
        report.add("path duration", f"{plan.t[-1]:.3f} s at the job's feeds")
        worst = plan.worst
        report.add("kappa", f"max {plan.kappa[worst]:.4f} at t = {plan.t[worst]:.3f} s "
                            f"({plan.xy[worst, 0]:.4f}, {plan.xy[worst, 1]:.4f}) m, mean {plan.kappa.mean():.4f}")
        for axis, joint in enumerate(machine.joints):
            low = plan.rho[:, axis].min() - joint.min
            high = joint.max - plan.rho[:, axis].max()
            report.add(f"{joint.name} travel", f"{plan.rho[:, axis].min():.4f} .. {plan.rho[:, axis].max():.4f} m, "
                                               f"margins {low * 1e3:.1f} / {high * 1e3:.1f} mm")
        parallel, serial = kin.singularity_distances(machine.geometry, plan.xy, plan.rho)
        report.add("singularity margins", f"parallel {parallel.min():.3f}, serial {serial.min():.3f} "
                                          f"(refused below {machine.motion.singularity_margin:g})")
        for problem in dynamic_problems(plan, machine):
            report.add("note", f"the plan itself: {problem} (the setpoint stage slows the job down)")
        try:
            stream = sp.generate(job, start_pose, plan)
            stream_report = sp.validate(stream, machine)
        except (sp.SetpointError, PlanError) as exc:
            report.problems.append(str(exc))
        else:
            report.stream = stream
            report.add("setpoints", f"{len(stream.position)} cycles of {machine.motion.cycle_time * 1e3:g} ms, "
                                    f"approach {stream.path_start * machine.motion.cycle_time:.3f} s, "
                                    f"stretch {stream.stretch * 100:.3f} %")
            for name, values in (("velocity", stream_report.velocity), ("acceleration", stream_report.acceleration),
                                 ("jerk", stream_report.jerk)):
                report.add(f"peak {name}", ", ".join(f"{j.name} {100 * v:.1f} %" for j, v in zip(machine.joints, values)))
            report.add("path deviation", f"{stream_report.path_deviation * 1e6:.3f} um "
                                         f"(tolerance {machine.motion.path_tolerance * 1e6:g} um)")
    sizes = csp_payload_sizes(len(machine.drives))
    fraction = load(sizes, machine.bus.bitrate, machine.motion.cycle_time)
    report.add("bus load", f"{fraction * 100:.1f} % worst case at {machine.bus.bitrate / 1000:g} kbit/s "
                           f"(ceiling {machine.bus.load_ceiling * 100:g} %)")
    try:
        bus_load(job)
    except BusLoadError as exc:
        report.problems.append(str(exc))
    return report
