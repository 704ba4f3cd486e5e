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
from orthoglide.config.limits import MAX_CYCLES, MAX_SLOW_DOWN, MAX_STREAM_CYCLES
from orthoglide.config.machine import Machine
from orthoglide.drivers.busload import BusLoadError, check_load, csp_frames, load
from orthoglide.drivers.drive import csp_configuration
from orthoglide.drivers.feedback import HEARTBEAT_TIMEOUT_PERIODS
from orthoglide.model import kinematics as kin
from orthoglide.model.path import ToolEvent
from orthoglide.model.differences import ORDERS, UNITS, differences
from orthoglide.plan.planner import PlanError, Schedule, plan_rows, schedule_job, slowed
from orthoglide.stream import chunks as ch
from orthoglide.stream import setpoints as sp
from orthoglide.stream.ahead import windows_ahead
from orthoglide.stream.rate import RateLimits, ramp_duration, rate_limits
from orthoglide.stream.validate import StreamReport

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StreamCheck:
    """What the first pass keeps of a validated stream: its shape, figures and digests, not its rows."""

    time_scale: float             # the plan's timing against the job's own feeds
    planned_duration: float       # s, the path at the job's own feeds
    cycles: int                   # rows of the stream
    path_start: int               # first cycle of the path
    first_targets: np.ndarray     # (3,) counts: the approach starts where the drives are
    first_pose: np.ndarray        # (3,) m: the plan's first pose
    chunk_firsts: tuple[int, ...]  # the stream's cycle of each chunk's row 0
    digests: tuple[bytes, ...]    # BLAKE2b of each chunk's targets
    use: np.ndarray               # (3, 3) peak |difference| / limit: order x axis, as encoded
    path_deviation: float         # m, as encoded
    low: np.ndarray               # (3,) m: the targets' extremes, decoded
    high: np.ndarray
    cycle_time: float
    schedule: Schedule            # what the stream was made from (sized by the path): the producer's too
    unpaused: tuple = ()          # (row, why): pauses the stream cannot stand still on (the job is refused)

    @property
    def events(self) -> tuple:
        """The plan's tool events (sample, event)."""
        return self.schedule.events

    @property
    def strategy(self) -> str:
        return self.schedule.strategy

    @property
    def path_duration(self) -> float:
        return (self.cycles - 1 - self.path_start) * self.cycle_time

    @property
    def stretch(self) -> float:
        return self.path_duration / self.planned_duration - 1.0


@dataclass
class PreflightReport:
    """Labelled figures in the order they were measured, the problems found, and what passed."""

    facts: list[tuple[str, str]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    check: StreamCheck | None = None             # the validated stream's figures and digests
    stream: sp.Setpoints | None = None           # the whole stream, only when asked to keep it
    validation: StreamReport | None = None      # with the targets, in counts, exactly as they will be sent (kept)
    rate: RateLimits | None = None              # what hold, resume and override may do on this stream

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, label: str, value: str) -> None:
        self.facts.append((label, value))


def slower(scale: float, needed: float, planned_duration: float, machine: Machine,
           most: tuple[str, int] = ("MAX_STREAM_CYCLES", MAX_STREAM_CYCLES)) -> float:
    """The next time scale to try when the plan's rates need `needed` times slower; refuses past the
    bounds, a stream of more than `most` cycles (named) among them."""
    scale *= needed * 1.02
    if scale > MAX_SLOW_DOWN:
        raise sp.SetpointError(f"the job needs to run more than {MAX_SLOW_DOWN:g} times slower than "
                               f"planned to fit the joints' limits; lower the feed or the path's duration")
    name, cycles = most
    if planned_duration * scale / machine.motion.cycle_time > cycles:
        raise sp.SetpointError(f"slowed {scale:.3g} times to fit the joints' limits, the job would take "
                               f"more than {name} ({cycles}) cycles; lower the feed or split the job")
    log.info("slowing the job down: time scale %.4f", scale)
    return scale


def slowed_stream(job: Job, start_pose: np.ndarray | None, schedule: Schedule) -> sp.Setpoints:
    """The whole setpoint stream of the job's schedule, slowed (every axis together) until it keeps time.

    The setpoint stage never re-plans; this is where the job's owner slows the schedule
    (`planner.slowed`: nothing planned again), up to `limits.MAX_SLOW_DOWN` times slower
    than the job's own feeds, beyond which it is refused. `checked_stream` does the same
    in chunks. The stream is generated within `Machine.reserved` limits: the rest is the
    rate ramps'.
    """
    machine = job.machine.reserved()
    plan = plan_rows(schedule, 0, schedule.count)
    planned_duration = float(plan.t[-1])
    scale, needed = 1.0, sp.needed_time_scale(plan, machine)
    while True:
        if needed > 1.0 + 1e-12:
            scale = slower(scale, needed, planned_duration, job.machine, ("MAX_CYCLES", MAX_CYCLES))
            slow = slowed(schedule, scale)
            plan = plan_rows(slow, 0, slow.count)
        try:
            return sp.generate(plan, machine, start_pose, time_scale=scale, planned_duration=planned_duration)
        except sp.Stretched as exc:
            log.info("%s", exc)
            needed = exc.needed


class PlanFigures:
    """The figures `check` gives of a plan, gathered window by window."""

    def __init__(self, machine: Machine):
        self.machine = machine
        self.kappa_max, self.kappa_at, self.kappa_sum, self.samples = -np.inf, (0.0, 0.0, 0.0), 0.0, 0
        self.low, self.high = np.full(3, np.inf), np.full(3, -np.inf)
        self.parallel = self.serial = np.inf
        self.rates = np.full((2, 3), -np.inf)        # peak |difference| per order and axis, and when
        self.rate_times = np.zeros((2, 3))
        self.end = 0.0
        self.schedule = None                         # the plan's, at the job's own timing
        self.done = False                            # every window seen

    def add(self, window: ch.Window) -> None:
        rows = window.rows()
        i = int(np.argmax(rows.kappa))
        if rows.kappa[i] > self.kappa_max:
            self.kappa_max, self.kappa_at = float(rows.kappa[i]), (float(rows.t[i]), *map(float, rows.xy[i]))
        self.kappa_sum += float(rows.kappa.sum())
        self.samples += len(rows.t)
        self.low, self.high = np.minimum(self.low, rows.rho.min(axis=0)), np.maximum(self.high, rows.rho.max(axis=0))
        parallel, serial = kin.singularity_distances(self.machine.geometry, rows.xy, rows.rho)
        self.parallel, self.serial = min(self.parallel, float(parallel.min())), min(self.serial, float(serial.min()))
        dt = self.machine.motion.cycle_time
        for order in (1, 2):                       # the pairs ending in this window's rows, the first's included
            rho = window.plan.rho[max(0, window.before - order):window.before + window.stop - window.first]
            times = window.plan.t[max(0, window.before - order):window.before + window.stop - window.first]
            if len(rho) <= order:
                continue
            rates = np.abs(differences(rho, dt, order))
            for axis in range(3):
                j = int(np.argmax(rates[:, axis]))
                if rates[j, axis] > self.rates[order - 1, axis]:
                    self.rates[order - 1, axis], self.rate_times[order - 1, axis] = rates[j, axis], times[j + order]
        self.end = float(rows.t[-1])

    def problems(self) -> list[str]:
        """As `dynamic_problems` of the whole plan."""
        problems = []
        for order, (what, unit) in enumerate(zip(ORDERS[:2], UNITS[:2]), start=1):
            for axis, joint in enumerate(self.machine.joints):
                limit, rate = self.machine.limits[order - 1, axis], self.rates[order - 1, axis]
                if rate > limit * (1 + 1e-9):
                    problems.append(f"{joint.name} {what} {rate:.4g} {unit} at t = "
                                    f"{self.rate_times[order - 1, axis]:.4f} s exceeds its limit {limit:g} {unit}")
        return problems


def checked_stream(job: Job, start_pose: np.ndarray | None, *, keep: bool = False,
                   figures: PlanFigures | None = None, seconds: float = ch.CHUNK_SECONDS
                   ) -> tuple[StreamCheck, list[ch.Chunk]]:
    """The first pass: the job's stream in chunks, slowed down as `slowed_stream` does, validated
    chunk by chunk; what it keeps is the figures and the digests (and the chunks if `keep`).

    `figures` gathers the plan's figures at the job's own timing. Memory: a few chunks,
    whatever the job's length. Raises `PlanError` or `SetpointError` as the whole job would.
    """
    machine = job.machine
    generated = machine.reserved().limits                # the stream's limits: the rest is the rate ramps'
    scale, whole = 1.0, schedule_job(job)
    planned_duration = whole.duration
    while True:
        schedule = whole if scale == 1.0 else slowed(whole, scale)      # the same poses, slower: nothing planned again
        builder = ch.StreamBuilder(schedule, start_pose)
        plan_use = np.zeros((3, 3))
        followed: sp.SetpointError | None = None     # a segment that cannot be followed: first in the whole job
        refused: sp.SetpointError | None = None      # the approach or the validation: after every segment
        kept, firsts, digests, first_targets, first_pose, last = [], [], [], None, None, None
        for window in windows_ahead(schedule, seconds):
            if figures is not None and scale == 1.0:
                figures.add(window)
                figures.schedule = schedule
            plan_use = np.maximum(plan_use, ch.plan_peaks(window, machine.motion.cycle_time) / generated)
            needed = max(1.0, *(float(np.max(plan_use[order])) ** (1.0 / (order + 1)) for order in range(3)))
            if followed is not None or (scale == 1.0 and needed > 1.0 + 1e-12):
                continue                            # this stream is not the one: only the plan's rates still count
            try:
                rows = builder.follow(window)
            except sp.SetpointError as exc:       # Stretched included
                if not isinstance(exc, sp.Stretched) and scale > 1.0:
                    raise                           # the whole job raises it here too
                followed = exc
                continue
            if refused is not None:
                continue
            try:
                chunk = builder.finish(window, *rows)
            except sp.SetpointError as exc:
                refused = exc
                continue
            firsts.append(chunk.first)
            digests.append(chunk.digest)
            if first_targets is None:
                first_targets, first_pose = chunk.targets[0].copy(), window.rows().rho[0].copy()
            last = chunk
            if keep:
                kept.append(chunk)
        if figures is not None and scale == 1.0:
            figures.done = True
        if scale == 1.0 and needed > 1.0 + 1e-12:
            scale = slower(scale, needed, planned_duration, machine)
        elif isinstance(followed, sp.Stretched):
            log.info("%s", followed)
            scale = slower(scale, max(needed, followed.needed), planned_duration, machine)
        elif followed is not None or refused is not None:
            raise followed or refused
        else:
            v = builder.validator
            return StreamCheck(scale, planned_duration, last.stop, builder.path_start, first_targets, first_pose,
                               tuple(firsts), tuple(digests), v.use, v.deviation, v.low, v.high,
                               machine.motion.cycle_time, schedule, tuple(v.unpaused)), kept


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


def check_job(job: Job, start_pose: np.ndarray | None, *, keep_stream: bool = False) -> PreflightReport:
    """Every pre-run check of the job, with the approach from `start_pose`.

    The stream is made and validated in chunks (`checked_stream`) and only its figures and
    digests are kept, unless `keep_stream` (then `stream` and `validation` hold it whole).
    """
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
    figures = PlanFigures(machine)
    try:
        check, kept = checked_stream(job, start_pose, keep=keep_stream, figures=figures)
    except (sp.SetpointError, PlanError) as exc:
        if figures.done:
            _plan_facts(report, job, figures)
        report.problems.append(str(exc))
    else:
        _plan_facts(report, job, figures)
        report.check = check
        if keep_stream:
            report.stream, targets = ch.assemble(kept, machine.motion.cycle_time, check.time_scale,
                                                 check.planned_duration)
            report.validation = StreamReport(*check.use, check.path_deviation, targets)
        _stream_facts(report, job, check)
        for row, why in check.unpaused:
            report.problems.append(f"the program pauses at cycle {row} (M0, M1 or M6), where the stream does not "
                                   f"stand still ({why}): with global the table moves through the tool's stops; "
                                   "optimal, least_norm and fixed stop there")
        try:
            rate = rate_limits(check.use * machine.limits, machine)
        except ValueError as exc:
            report.problems.append(str(exc))
        else:
            report.rate = rate
            report.add("override", f"largest safe {rate.safe_override * 100:.0f} % (set by {rate.limiting}); "
                                   f"ceiling {rate.ceiling * 100:.0f} % (motion.max_override "
                                   f"{machine.motion.max_override * 100:g} %, within the rate reserve "
                                   f"{machine.motion.rate_reserve * 100:g} %); a ramp over 0..{rate.ceiling * 100:.0f} % "
                                   f"takes {ramp_duration(rate.ceiling, rate.slope, rate.curvature):.3f} s")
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


def tool_event_cycles(stream: sp.Setpoints | StreamCheck) -> list[tuple[int, float, ToolEvent]]:
    """The plan's tool events at their cycles of the stream (the path follows the plan cycle by cycle)."""
    events = stream.events if isinstance(stream, StreamCheck) else stream.plan.events
    return [(stream.path_start + sample, (stream.path_start + sample) * stream.cycle_time, event)
            for sample, event in events]


def _plan_facts(report: PreflightReport, job: Job, figures: PlanFigures) -> None:
    machine = job.machine
    blended = figures.schedule.blended
    if blended is not None:
        report.add("look-ahead", f"{blended.blends} corners blended, {blended.exact_stops} exact stops, "
                                 f"{blended.merged} lines merged; deviation from the programmed path "
                                 f"{blended.deviation * 1e6:.3f} um at most (blends {blended.blend_deviation * 1e6:.3f} um; "
                                 f"default tolerance {machine.motion.blend_tolerance * 1e6:g} um)")
    events = figures.schedule.events
    if events:
        kinds: dict[str, int] = {}
        for _, event in events:
            kinds[event.kind] = kinds.get(event.kind, 0) + 1
        wired = ", ".join(f"{o.output.signal} node {o.output.node_id} 0x{o.output.entry.index:04X}:"
                          f"{o.output.entry.subindex} bit {o.output.bit}" + (f" (settle {o.settle:g} s)" if o.settle else "")
                          for o in machine.outputs)
        report.add("tool events", f"{len(events)} at rest ({', '.join(f'{n} {k}' for k, n in kinds.items())}), "
                                  + (f"switching {wired}" if wired else "logged only: no output is wired"))
    report.add("path duration", f"{figures.end:.3f} s at the job's feeds")
    t, x, y = figures.kappa_at
    report.add("kappa", f"max {figures.kappa_max:.4f} at t = {t:.3f} s ({x:.4f}, {y:.4f}) m, "
                        f"mean {figures.kappa_sum / figures.samples:.4f}")
    for axis, joint in enumerate(machine.joints):
        low, high = figures.low[axis], figures.high[axis]
        report.add(f"{joint.name} travel", f"{low:.4f} .. {high:.4f} m planned, "
                                           f"{(low - joint.soft_min) * 1e3:.3f} / {(joint.soft_max - high) * 1e3:.3f} mm "
                                           f"inside the soft limits")
    report.add("singularity margins", f"parallel {figures.parallel:.3f}, serial {figures.serial:.3f} "
                                      f"(refused below {machine.motion.singularity_margin:g})")
    for problem in figures.problems():
        report.add("note", f"the plan itself: {problem} (the setpoint stage slows the job down)")


def _stream_facts(report: PreflightReport, job: Job, check: StreamCheck) -> None:
    machine = job.machine
    report.add("setpoints", f"{check.cycles} cycles of {machine.motion.cycle_time * 1e3:g} ms, "
                            f"approach {check.path_start * machine.motion.cycle_time:.3f} s, "
                            f"stretch {check.stretch * 100:.3f} %")
    for name, values in zip(("velocity", "acceleration", "jerk"), check.use):
        report.add(f"peak {name}", ", ".join(f"{j.name} {100 * v:.1f} %" for j, v in zip(machine.joints, values)))
    for axis, joint in enumerate(machine.joints):
        low, high = check.low[axis], check.high[axis]
        past = max(joint.soft_min - low, high - joint.soft_max, 0.0)
        report.add(f"{joint.name} setpoints", f"{low:.4f} .. {high:.4f} m, {(low - joint.min) * 1e3:.4f} / "
                                              f"{(joint.max - high) * 1e3:.4f} mm inside the travel "
                                              f"(soft limits {joint.soft_margin * 1e3:g} mm inside it"
                                              + (f", passed by {past * 1e9:.0f} nm between poses)" if past else ")"))
    report.add("path deviation", f"{check.path_deviation * 1e6:.3f} um as encoded "
                                 f"(tolerance {machine.motion.path_tolerance * 1e6:g} um)")
    report.add("encoding", ", ".join(f"{d.name} {1e9 / d.counts_per_meter:.3g} nm" for d in machine.drives)
               + " per count")
