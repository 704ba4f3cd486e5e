"""Job files: which machine, which redundancy strategy, and the path on the work-piece.

A job is read whole and checked before anything else happens; every mistake is a
`ConfigError` naming the file, the line and the key. Paths are given as segments
(`line`, `arc`, `circle`) or as G-code (`gcode`), in the part's coordinates, and
`placement` puts the part on the table (the segments are placed here, before planning);
`objective` says what the redundancy is resolved for. See the README.
"""

from __future__ import annotations

import difflib
import os
import math
from dataclasses import dataclass, replace
from pathlib import Path as FilePath

from orthoglide.config.limits import MAX_CYCLES, MAX_JOB_DURATION, MAX_STREAM_CYCLES
from orthoglide.config.yamlfile import ConfigError, Section, load_section
from orthoglide.config.machine import Machine, load_machine
from orthoglide.model.path import Arc, Line, Path, Placement, Segment, ToolEvent
from orthoglide.model.profile import PathLimits, feed_for_duration

STRATEGIES = ("fixed", "least_norm", "optimal", "global")
OBJECTIVES = ("kappa", "manipulability", "weighted")


@dataclass(frozen=True)
class Objective:
    """What the optimising strategies minimise at each pose (see orthoglide.plan.objective).

    `kappa`: the condition number; `manipulability`: 1/w, w = sqrt(det(J J^T));
    `weighted`: kappa plus `limits` times the joints' closeness to their travel ends
    plus `singularities` times the closeness to both kinds of singularity.
    """

    name: str = "kappa"
    limits: float = 0.0
    singularities: float = 0.0


DEFAULT_WEIGHTS = {"limits": 0.1, "singularities": 0.1}


@dataclass(frozen=True)
class Job:
    file: str
    machine: Machine
    strategy: str
    path: Path
    initial_table_position: float | None
    objective: Objective = Objective()
    placement: Placement = Placement()      # already applied to `path`; kept to write the job back
    optional_stop: bool = False             # M1 pauses the job (as M0) when on; `run --optional-stop` too

    @property
    def path_limits(self) -> PathLimits:
        return PathLimits(self.machine.motion.max_path_acceleration, self.machine.motion.max_path_jerk)


def _feed(section: Section, length: float, limits: PathLimits) -> float:
    """A segment's feed, given as `feed` (m/s) or as `duration` (s, rest to rest)."""
    if "duration" in section and "feed" in section:
        raise section.error("duration", "give either feed or duration, not both")
    if "duration" in section:
        duration = section.number("duration", above=0.0, max=MAX_JOB_DURATION, unit="s")
        try:
            return feed_for_duration(length, duration, limits)
        except ValueError as exc:
            raise section.error("duration", str(exc)) from None
    return section.number("feed", above=0.0, unit="m/s")


def _direction(section: Section) -> float:
    return 1.0 if section.string("direction", "ccw", choices=("ccw", "cw")) == "ccw" else -1.0


def _line(section: Section, start: tuple[float, float], limits: PathLimits, scale: float) -> Line:
    end = section.vector("to", 2)
    if math.dist(start, end) < 1e-9:
        raise section.error("to", f"ends where it starts ({end[0]:g}, {end[1]:g}): a line needs a length")
    segment = Line(start, end, _feed(section, scale * math.dist(start, end), limits))
    section.done()
    return segment


def _arc(section: Section, start: tuple[float, float], limits: PathLimits, scale: float) -> Arc:
    centre = section.vector("centre", 2)
    radius = math.dist(start, centre)
    if radius < 1e-9:
        raise section.error("centre", "is the arc's start point: an arc needs a radius")
    direction = _direction(section)
    start_angle = math.atan2(start[1] - centre[1], start[0] - centre[0])
    if ("end" in section) == ("sweep_deg" in section):
        raise section.here_error("give exactly one of end or sweep_deg")
    if "end" in section:
        end = section.vector("end", 2)
        end_radius = math.dist(end, centre)
        if abs(end_radius - radius) > 1e-6:
            raise section.error("end", f"is {end_radius:.6g} m from the centre but the start is "
                                f"{radius:.6g} m from it")
        turn = (math.atan2(end[1] - centre[1], end[0] - centre[0]) - start_angle) * direction
        sweep = direction * (turn % (2 * math.pi) or 2 * math.pi)
    else:
        sweep_deg = section.number("sweep_deg", above=0.0, max=3600.0, unit="degrees")
        sweep = direction * math.radians(sweep_deg)
    segment = Arc(centre, radius, start_angle, sweep, _feed(section, scale * radius * abs(sweep), limits))
    section.done()
    return segment


def _circle(section: Section, start: tuple[float, float] | None, limits: PathLimits, scale: float) -> Arc:
    centre = section.vector("centre", 2)
    diameter = section.number("diameter", above=0.0, unit="m")
    start_angle = math.radians(section.number("start_angle_deg", 0.0, min=-360.0, max=360.0))
    turns = section.number("turns", 1.0, above=0.0, max=100.0)
    sweep = _direction(section) * 2 * math.pi * turns
    radius = diameter / 2
    arc_start = (centre[0] + radius * math.cos(start_angle), centre[1] + radius * math.sin(start_angle))
    if start is not None and math.dist(start, arc_start) > 1e-9:
        raise section.here_error(f"starts at ({arc_start[0]:.6g}, {arc_start[1]:.6g}) but the path "
                                 f"is at ({start[0]:.6g}, {start[1]:.6g}); add a line to it first")
    segment = Arc(centre, radius, start_angle, sweep, _feed(section, scale * radius * abs(sweep), limits))
    section.done()
    return segment


_SEGMENT_READERS = {"line": _line, "arc": _arc, "circle": _circle}


def _segments(root: Section, limits: PathLimits, cycle_time: float, scale: float, engage_z: float = 0.0,
              whole: bool = False) -> tuple[tuple[Segment, ...], tuple[ToolEvent, ...]]:
    """The path as written, in the part's coordinates, and its tool events (G-code only);
    a `duration` holds for the placed (scaled) segment."""
    start = root.vector("start", 2, None)
    if "gcode" in root:
        if "path" in root:
            raise root.error("gcode", "give either path or gcode, not both")
        from orthoglide.config.gcode import read_gcode_section
        program = read_gcode_section(root.section("gcode"), start, limits, engage_z)
        _check_duration(program.segments, limits, cycle_time, scale,
                        lambda i, message: root.error("gcode", f"move {i + 1}: {message}"), whole)
        return program.segments, program.events
    segments: list[Segment] = []
    where: list[tuple[int | None, str]] = []
    for index, item, line in root.sequence("path"):
        entry = Section(item, root.file, f"path[{index}]", line) if isinstance(item, dict) else None
        if entry is None or len(item) != 1:
            raise ConfigError(root.file, line, f"path[{index}]",
                              f"must be one of {', '.join(_SEGMENT_READERS)} with its keys, "
                              "e.g. '- line: {to: [0.1, 0.2], feed: 0.05}'")
        kind = next(iter(item))
        if kind not in _SEGMENT_READERS:
            close = difflib.get_close_matches(str(kind), list(_SEGMENT_READERS), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise entry.error(str(kind), f"unknown segment kind{hint}")
        body = entry.section(kind)
        here = segments[-1].end if segments else start
        if here is None and kind != "circle":
            raise root.error("start", f"is needed: path[{index}] is a {kind}, which starts where the path is")
        segments.append(_SEGMENT_READERS[kind](body, here, limits, scale))
        where.append((line, f"path[{index}].{kind}"))
    _check_duration(tuple(segments), limits, cycle_time, scale,
                    lambda i, message: ConfigError(root.file, *where[i], message), whole)
    return tuple(segments), ()


def _check_duration(segments: tuple[Segment, ...], limits: PathLimits, cycle_time: float, scale: float,
                    error_at, whole: bool = False) -> None:
    """Refuse a path past the limits on input (`MAX_JOB_DURATION`, and `MAX_STREAM_CYCLES`,
    or `MAX_CYCLES` for a command that holds the `whole` job), at the segment that crosses
    them, before any planning asks for that many samples.

    The path up to a segment takes at least as long as each of: sum(length / feed) (no
    segment is faster than its feed), 2 sqrt(length / a) (bang-bang acceleration from
    rest to rest) and (32 length / j)^(1/3) (bang-bang jerk), lengths as placed (`scale`).
    """
    time_at_feeds = length = 0.0
    for index, segment in enumerate(segments):
        time_at_feeds += scale * segment.length / segment.feed
        length += scale * segment.length
        least = max(time_at_feeds, 2.0 * math.sqrt(length / limits.max_acceleration),
                    (32.0 * length / limits.max_jerk) ** (1.0 / 3.0))
        cycles = least / cycle_time
        most = MAX_CYCLES if whole else MAX_STREAM_CYCLES
        if least > MAX_JOB_DURATION or cycles > most:
            what = (f"more than MAX_JOB_DURATION, {MAX_JOB_DURATION:g} s" if least > MAX_JOB_DURATION
                    else f"{cycles:.3g} cycles of {cycle_time * 1e3:g} ms, more than " +
                    (f"MAX_CYCLES, {MAX_CYCLES:,}, that plan, setpoints and compare hold whole; check and run "
                     f"take it in chunks (up to {MAX_STREAM_CYCLES:,})" if whole else
                     f"MAX_STREAM_CYCLES, {MAX_STREAM_CYCLES:,}"))
            raise error_at(index, f"the path takes at least {least:.6g} s up to here: {what} "
                                  "(see the README's limits on input)")


def _placement(root: Section) -> Placement:
    if "placement" not in root:
        return Placement()
    section = root.section("placement")
    offset = section.vector("offset", 2, (0.0, 0.0))
    rotate = section.number("rotate_deg", 0.0, min=-360.0, max=360.0, unit="degrees")
    scale = section.number("scale", 1.0, above=0.0, max=1000.0)
    section.done()
    return Placement(offset, rotate, scale)


def _objective(root: Section) -> Objective:
    name = root.string("objective", "kappa", choices=OBJECTIVES)
    if "objective_weights" not in root:
        return Objective(name, **(DEFAULT_WEIGHTS if name == "weighted" else {}))
    if name != "weighted":
        raise root.error("objective_weights", f"only applies to objective: weighted, not {name}")
    section = root.section("objective_weights")
    weights = {key: section.number(key, default, min=0.0, max=1e6) for key, default in DEFAULT_WEIGHTS.items()}
    section.done()
    return Objective(name, **weights)


def load_job(path: str | FilePath, *, whole: bool = False) -> Job:
    """Read a job file and the machine file it names; raises `ConfigError` on any mistake.

    `whole`: for a command that holds the whole job (`plan`, `setpoints`, `compare`), which
    refuses a path of more than `MAX_CYCLES`; `check` and `run` work in chunks.
    """
    root = load_section(path)
    machine_key = root.string("machine")
    machine_file = FilePath(os.path.normpath(FilePath(path).parent / machine_key))
    try:
        machine = load_machine(machine_file)
    except ConfigError as exc:
        if exc.line is None and exc.message == "file not found":
            raise root.error("machine", f"file not found: {machine_file}") from None
        raise
    strategy = root.string("strategy", "optimal", choices=STRATEGIES)
    initial = root.number("initial_table_position", None, unit="m")
    if initial is not None:
        table = machine.joints[0]
        if not table.soft_min <= initial <= table.soft_max:
            raise root.error("initial_table_position", f"must be within the table's soft limits "
                             f"{table.soft_min:.9g}..{table.soft_max:.9g} m, got {initial:g}")
    limits = PathLimits(machine.motion.max_path_acceleration, machine.motion.max_path_jerk)
    objective = _objective(root)
    placement = _placement(root)
    segments, events = _segments(root, limits, machine.motion.cycle_time, placement.scale, machine.motion.engage_z,
                                 whole)
    events = tuple(replace(e, hold=e.hold + settle) if (settle := machine.settle_time(e.kind)) else e
                   for e in events)               # the motion waits for the outputs the event switches
    optional_stop = root.boolean("optional_stop", False)
    root.done()
    return Job(str(path), machine, strategy, placement.path(Path(segments, events)), initial, objective, placement,
               optional_stop)
