"""G-code programs as paths: a job's `gcode:` section read into Line and Arc segments.

This module owns the small RS274 dialect a job may give instead of `path:` segments,
and turns it into the same `Line` and `Arc` segments (metres, m/s, radians) that the
rest of the controller plans. It exists so that a contour from a CAM program can be
run as it is, and so that every word the controller would not do exactly as written
is refused before anything moves, as one line `FILE:LINE: gcode: what`.

The job's section is either

    gcode: {file: NAME}          # a G-code file, relative to the job file's folder
    gcode:
      program: |                 # or the program inline, as a literal block
        G21 G90
        G0 X100 Y530
        ...

with an optional `rapid_feed` (m/s, default 0.1): the feed of G0 moves; `work_offsets`
(G54..G59), `tools` (diameters by tool number, for G41 / G42) and `g28`, `g30` (the
stored positions), all in metres.

What a program may say is the table in the README ("Writing a job"): the words of 2-D
machining programs, each with its meaning on this machine (moves and arcs in XY as
LinuxCNC reads them, Z as the tool engaged or not against the machine's `engage_z`,
spindle, coolant, dwell, pauses, tools, work offsets, G53, G61 / G64 P Q, cutter radius
compensation as `orthoglide.config.cutter` does it, G28 / G30), or refused with the
reason in one line (other planes, canned cycles, parameters and expressions,
subroutines, other axes). Modal words stay in
force from line to line as in real G-code. Spindle, coolant, engage, dwell, pause and
tool-change words become `ToolEvent`s at the joint of the path where they happen.

Choices made here, which a reader of the program needs to know:

- Where the path starts. G-code moves from wherever the machine is, so the first move
  must start from a known point: the job's `start:` if it gives one (the program's
  first move then runs from there, a G0 included); otherwise the first move must be
  an absolute G0 with both X and Y, whose target becomes the path's start (that G0 is
  not a segment: the approach to the start is the setpoint stream's business).
- A G0 or G1 that does not move (less than 1e-9 m) is skipped quietly (logged at
  debug level): CAM output repeats points, and a job whose `start` is the program's
  first G0 target works. A program with no move at all is refused.
- A unit change (G20 / G21) applies to every number on its own line, and an F keeps
  its speed in m/s across later unit changes (write a new F to mean the new units).
- An arc's radius is the distance from its start to its centre; an end off that circle
  (within LinuxCNC's tolerance) makes the radius change linearly to the end's, so the
  arc ends exactly at the programmed point, where the next move starts.
"""

from __future__ import annotations

import logging
import math
import os
import re
from dataclasses import dataclass, field
from typing import Callable
from pathlib import Path as FilePath

import yaml

from orthoglide.config.cutter import LEFT, RIGHT, Compensation
from orthoglide.config.limits import MAX_JOB_DURATION, MAX_MAGNITUDE
from orthoglide.config.yamlfile import ConfigError, Section, read_text
from orthoglide.model.path import EXACT_STOP, Arc, Blend, Line, Segment, ToolEvent
from orthoglide.model.profile import PathLimits

log = logging.getLogger(__name__)

Fail = Callable[[str], ConfigError]     # the error about the line being read, with this message

DEFAULT_RAPID_FEED = 0.1            # m/s, the feed of G0 moves
MIN_MOVE_MM = 1e-6                  # 1e-9 m: a G0 / G1 shorter than this is skipped
MILLIMETRES_PER_UNIT = {"mm": 1.0, "in": 25.4}
# LinuxCNC's arc tolerances (interp_internal.hh), in the program's units: an I J arc's end
# may be off its start's circle by SPIRAL (any amount up to 100 SPIRAL when that is at most
# 0.1 % of the radius); an R arc's chord may exceed its diameter by RADIUS_TOLERANCE.
SPIRAL_TOLERANCE = {"mm": 2 * 0.01 * math.sqrt(2), "in": 2 * 0.001 * math.sqrt(2)}
SPIRAL_RELATIVE_TOLERANCE = 0.001
RADIUS_TOLERANCE = {"mm": 0.00005 * 25.4, "in": 0.00005}

# The G codes read here, by number: (modal group, setting). Two codes of one group
# on one line are refused, as in RS274NGC.
G_CODES = {
    0: ("motion mode", 0), 1: ("motion mode", 1), 2: ("motion mode", 2), 3: ("motion mode", 3),
    80: ("motion mode", None),
    4: ("non-modal", "dwell"), 53: ("non-modal", "machine coordinates"),
    28: ("non-modal", "G28"), 30: ("non-modal", "G30"), 28.1: ("non-modal", "G28.1"), 30.1: ("non-modal", "G30.1"),
    17: ("plane", "XY"),
    20: ("units", "in"), 21: ("units", "mm"),
    40: ("cutter compensation", None), 41: ("cutter compensation", LEFT), 42: ("cutter compensation", RIGHT),
    41.1: ("cutter compensation", LEFT), 42.1: ("cutter compensation", RIGHT),
    43: ("tool length offset", "on"), 49: ("tool length offset", "off"),
    54: ("coordinate system", "G54"), 55: ("coordinate system", "G55"), 56: ("coordinate system", "G56"),
    57: ("coordinate system", "G57"), 58: ("coordinate system", "G58"), 59: ("coordinate system", "G59"),
    61: ("path control", "exact path"), 61.1: ("path control", "exact stop"), 64: ("path control", "blend"),
    90: ("distance mode", "absolute"), 91: ("distance mode", "incremental"),
    94: ("feed mode", "units per minute"),
}
MOTION_NAMES = {0: "G0", 1: "G1", 2: "G2", 3: "G3"}
# M codes, by number: (modal group, the tool event they make or None)
M_CODES = {
    0: ("stopping", "pause"), 1: ("stopping", "optional_pause"), 2: ("stopping", "end"), 30: ("stopping", "end"),
    3: ("spindle", "spindle_cw"), 4: ("spindle", "spindle_ccw"), 5: ("spindle", "spindle_stop"),
    6: ("tool change", "tool_change"),
    7: ("coolant", "coolant_mist"), 8: ("coolant", "coolant_flood"), 9: ("coolant", "coolant_off"),
}
PROGRAM_END = {"M2", "M30"}
VALUE_LETTERS = "XYZIJRFNPQSTHD"    # letters that carry a value, at most once a line

# Why a word is refused, by code (G18) or by letter (A): said after the word.
REFUSED = {
    "G18": "only the XY plane, G17: this machine moves in XY", "G19": "only the XY plane, G17: this machine moves in XY",
    "G93": "inverse-time feed: F is in units per minute (G94)", "G95": "feed per revolution: F is in units per minute",
    "G92": "coordinate offsets from the program: give work offsets in the job (gcode.work_offsets)",
    "G10": "offsets set from the program: give work offsets in the job (gcode.work_offsets)",
    "G90.1": "I J are always incremental", "G91.1": "I J are always incremental",
    "G81": "canned cycles (drilling) are not done here", "G82": "canned cycles (drilling) are not done here",
    "G83": "canned cycles (drilling) are not done here", "G73": "canned cycles (drilling) are not done here",
    "G33": "spindle-synchronised motion", "G38.2": "probing",
    "K": "arcs are in the XY plane: use I and J",
    "A": "rotary axis", "B": "rotary axis", "C": "rotary axis",
    "U": "axis", "V": "axis", "W": "axis", "O": "subroutines and control flow (O words) are not read here",
}

_WORD = re.compile(r"([A-Z])([+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+))")


@dataclass(frozen=True)
class Word:
    """One word of a line: its letter, its value, and its text as written (for messages)."""

    letter: str
    value: float
    text: str

    @property
    def code(self) -> str:
        """The word's canonical name: G01 and G1.0 are both G1."""
        return f"{self.letter}{self.value:g}"


@dataclass
class _State:
    """What stays in force from line to line."""

    position: tuple[float, float] | None    # mm, part (machine) coordinates; None until the start is known
    offsets: dict[str, tuple[float, float]]  # mm, the work offsets G54..G59 the job gives
    engage_z: float                          # mm: Z at or below it is the tool cutting
    motion: int | None = None               # 0..3, the last motion code
    units: str = "mm"
    incremental: bool = False
    feed: float | None = None               # m/s, from the last F
    system: str = "G54"
    z: float | None = None                  # mm, program Z; None until given
    blend: Blend | None = None              # G61 / G64 P Q in force; None: the machine's default
    spindle: str | None = None              # "spindle_cw" / "spindle_ccw" while on
    speed: float | None = None              # rev/min, from the last S
    coolant: bool = False
    tool: float | None = None               # from the last T
    length_offset: bool = False             # G43 in force
    pending_retract: bool = False           # the line's move retracts the tool: an event after it
    pending_pause: str | None = None        # the line's M0 / M1: an event after its move
    tools: dict[int, float] = field(default_factory=dict)     # mm: the job's tool diameters, by number
    stored: dict[str, tuple[float, float]] = field(default_factory=dict)  # mm, machine: G28 / G30 positions
    loaded: float | None = None             # the tool in the spindle: the T of the last M6
    compensation: Compensation | None = None  # G41 / G42 in force
    exit_from: tuple[float, float] | None = None  # m: where G40 left the tool, the next move's start


@dataclass(frozen=True)
class Program:
    """A program read: its segments and the tool events at their joints."""

    segments: tuple[Segment, ...]
    events: tuple[ToolEvent, ...]


def read_gcode_section(section: Section, start: tuple[float, float] | None,
                       limits: PathLimits, engage_z: float = 0.0) -> Program:
    """The program of a job's `gcode:` section; raises `ConfigError` on any mistake.

    `limits` is part of the interface the job's segment readers share; G-code gives
    every feed itself (F), so it is not needed here. `engage_z` (m) is the machine's.
    """
    rapid_feed = section.number("rapid_feed", DEFAULT_RAPID_FEED, above=0.0, unit="m/s")
    offsets = {}
    if "work_offsets" in section:
        table = section.section("work_offsets")
        for name in ("G54", "G55", "G56", "G57", "G58", "G59"):
            if name in table:
                x, y = table.vector(name, 2)
                offsets[name] = (x * 1000.0, y * 1000.0)
        table.done()
    tools = {}
    if "tools" in section:
        table = section.section("tools")
        for number in list(table.data):
            if isinstance(number, bool) or not isinstance(number, int) or number < 0:
                raise table.error(str(number), "a tool number is a whole number >= 0")
            tools[number] = table.number(number, min=0.0, max=1.0, unit="m") * 1000.0
        table.done()
    stored = {}
    for code in ("G28", "G30"):
        position = section.vector(code.lower(), 2, None)
        if position is not None:
            stored[code] = (position[0] * 1000.0, position[1] * 1000.0)
    if "file" in section and "program" in section:
        raise section.error("program", "give either file or program, not both")
    if "file" in section:
        name = section.string("file")
        path = FilePath(os.path.normpath(FilePath(section.file).parent / name))
        try:
            text = read_text(path)
        except ConfigError as exc:
            raise section.error("file", f"{exc.message}: {path}") from None
        file, first_line = str(path), 1
    elif "program" in section:
        text = section.string("program")
        file, first_line = section.file, _program_first_line(section)
    else:
        raise section.here_error("give the program as 'file: NAME' or inline as 'program: |'")
    section.done()
    return read_program(text, start, rapid_feed, file=file, first_line=first_line, offsets=offsets,
                        engage_z=engage_z, tools=tools, stored=stored)


def read_gcode(text: str, start: tuple[float, float] | None, rapid_feed: float = DEFAULT_RAPID_FEED,
               **options) -> tuple[Segment, ...]:
    """The segments of a G-code program (see `read_program`)."""
    return read_program(text, start, rapid_feed, **options).segments


def read_program(text: str, start: tuple[float, float] | None, rapid_feed: float = DEFAULT_RAPID_FEED, *,
                 file: str = "<program>", first_line: int = 1, offsets: dict | None = None,
                 engage_z: float = 0.0, tools: dict | None = None, stored: dict | None = None) -> Program:
    """The segments and tool events of a G-code program; line i of `text` (0-based) is
    reported as line `first_line + i` of `file`. `offsets`: mm, by G54..G59; `engage_z`: m;
    `tools`: diameters (mm) by tool number; `stored`: the G28 / G30 positions (mm, machine)."""
    state = _State(None if start is None else (float(start[0]) * 1000.0, float(start[1]) * 1000.0),
                   {"G54": (0.0, 0.0), **(offsets or {})}, engage_z * 1000.0,
                   tools=dict(tools or {}), stored=dict(stored or {}))
    segments: list[Segment] = []
    events: list[ToolEvent] = []
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if len(lines) > 1 and lines[-1] == "":
        lines.pop()                     # the newline that ends the last line starts none
    line_number = first_line

    def fail(message: str) -> ConfigError:
        return ConfigError(file, line_number, "gcode", message)

    def event(kind: str, value: float | None = None, hold: float = 0.0) -> None:
        events.append(ToolEvent(len(segments), kind, value, hold, line_number))

    for index, raw in enumerate(lines):
        line_number = first_line + index
        words, ended = _words(raw, fail)
        for segment in _execute(words, state, rapid_feed, fail, event, segments):
            _add(segment, state, segments, fail)
        if state.pending_retract:
            event("retract")
            state.pending_retract = False
        if state.pending_pause:
            event(state.pending_pause)
            state.pending_pause = None
        if ended:
            if state.spindle:
                event("spindle_stop")
            if state.coolant:
                event("coolant_off")
            break
    if not segments:
        raise ConfigError(file, line_number, "gcode",
                          "the program makes no move: it needs a G1, G2 or G3 "
                          "(or a G0 after the start point)")
    log.debug("%s: %d segments and %d tool events from G-code", file, len(segments), len(events))
    return Program(tuple(segments), tuple(events))


def _millimetres(word: Word, units: str) -> float:
    """A word's length (or feed per minute) in mm: the geometry is worked out in mm, so that
    a program in mm gives its own decimals (530 mm is 0.53 m, not 0.5300000000000001)."""
    return word.value * MILLIMETRES_PER_UNIT[units]


def _metres(point_mm: tuple[float, float]) -> tuple[float, float]:
    return (point_mm[0] / 1000.0, point_mm[1] / 1000.0)


# -- one line into words ------------------------------------------------------------------

def _strip_comments(raw: str, fail: Fail) -> str:
    """The line without its ( ... ) comments and without what follows a ';'.

    One pass from left to right, each search starting where the last one ended, so
    that a line of many comments takes linear time.
    """
    kept = []
    position = 0
    while True:
        paren = raw.find("(", position)
        end = len(raw) if paren == -1 else paren
        semicolon = raw.find(";", position, end)
        if semicolon != -1:
            kept.append(raw[position:semicolon])
            break
        kept.append(raw[position:end])
        if paren == -1:
            break
        close = raw.find(")", paren)
        if close == -1:
            raise fail("comment '(' is not closed on its line")
        position = close + 1
    return "".join(kept)


def _words(raw: str, fail: Fail) -> tuple[list[Word], bool]:
    """The line's words, checked one by one; and whether the line ends the program."""
    text = re.sub(r"\s+", "", _strip_comments(raw, fail)).upper()
    if not text or text == "%":
        return [], False
    words: list[Word] = []
    position = 0
    while position < len(text):
        match = _WORD.match(text, position)
        if match is None:
            rest = text[position:]
            if "A" <= rest[0] <= "Z" and rest[1:2] not in ("#", "["):
                raise fail(f"word {rest[0]} has no number")
            raise fail(f"cannot read '{rest}': parameters (#) and expressions ([ ]) are not read here, "
                       "a word is a letter and a number, e.g. X12.5")
        value = float(match[2])
        if not abs(value) <= MAX_MAGNITUDE:
            raise fail(f"word {match[1]} has a number beyond +-{MAX_MAGNITUDE:g}")
        words.append(Word(match[1], value, match[0]))
        position = match.end()
    ended = False
    for word in words:
        if word.letter == "M" and word.value in M_CODES:
            ended = ended or word.code in PROGRAM_END
        elif word.letter == "G" and word.value in G_CODES:
            continue
        elif word.letter not in VALUE_LETTERS or word.letter in "GM":
            why = REFUSED.get(word.code) or REFUSED.get(word.letter)
            default = "an unknown G code" if word.letter == "G" else "an unknown M code" if word.letter == "M" else None
            raise fail(f"unsupported word {word.text}" + (f" ({why or default})" if why or default else ""))
    return words, ended


# -- one line's words into a move ------------------------------------------------------------

def _execute(words: list[Word], state: _State, rapid_feed: float, fail: Fail, event,
             segments: list[Segment]) -> Segment | None:
    """Apply one line to the modal state, in RS274NGC's order of execution: F, S, T, M6,
    M3-M5, M7-M9, G4, the modes, the move, M0 / M1. Tool events go to `event` (at the
    joint before this line's move); the segment it moves along, if any."""
    modes: dict[str, tuple[Word, object]] = {}
    values: dict[str, Word] = {}
    m_words: dict[str, tuple[Word, str]] = {}
    for word in words:
        if word.letter == "G":
            group, setting = G_CODES[word.value]
            if group in modes:
                raise fail(f"{modes[group][0].text} and {word.text} on one line: both set the {group}")
            modes[group] = (word, setting)
        elif word.letter == "M":
            group, kind = M_CODES[word.value]
            if group in m_words:
                raise fail(f"{m_words[group][0].text} and {word.text} on one line: both set the {group}")
            m_words[group] = (word, kind)
        else:
            if word.letter in values:
                raise fail(f"{values[word.letter].text} and {word.text} on one line: "
                           f"{word.letter} may be given once")
            values[word.letter] = word
    non_modal = modes.get("non-modal", (None, None))[1]
    path_control = modes.get("path control", (None, None))[1]
    motion_word = modes.get("motion mode")
    arc_motion = (motion_word[1] if motion_word else state.motion) in (2, 3)
    for letter, allowed, where in (("P", non_modal == "dwell" or path_control == "blend" or arc_motion,
                                    "G4 (seconds), G64 (tolerance) or G2 / G3 (turns)"),
                                   ("Q", path_control == "blend", "G64 (merge tolerance)"),
                                   ("H", "tool length offset" in modes, "G43 (tool length offset)"),
                                   ("D", modes.get("cutter compensation", (None, None))[1] is not None,
                                    "G41 / G42 (the tool) or G41.1 / G42.1 (the diameter)")):
        if letter in values and not allowed:
            raise fail(f"{values[letter].text}: {letter} belongs to {where}")

    if "units" in modes:
        state.units = modes["units"][1]
    if "F" in values:
        if not values["F"].value > 0:
            raise fail(f"{values['F'].text}: the feed must be > 0 ({state.units} per minute)")
        state.feed = _millimetres(values["F"], state.units) / 60_000.0
    if "S" in values:
        if values["S"].value < 0:
            raise fail(f"{values['S'].text}: the spindle speed must be >= 0 rev/min")
        state.speed = values["S"].value
        if state.spindle and "spindle" not in m_words:
            event("spindle_speed", state.speed)
    if "T" in values:
        if values["T"].value < 0 or values["T"].value != int(values["T"].value):
            raise fail(f"{values['T'].text}: a tool number is a whole number >= 0")
        state.tool = values["T"].value
    if "tool change" in m_words:
        event("tool_change", state.tool)
        state.loaded = state.tool
    if "spindle" in m_words:
        kind = m_words["spindle"][1]
        state.spindle = None if kind == "spindle_stop" else kind
        event(kind, None if kind == "spindle_stop" else state.speed)
    if "coolant" in m_words:
        kind = m_words["coolant"][1]
        state.coolant = kind != "coolant_off"
        event(kind)
    if non_modal == "dwell":
        if "P" not in values or not 0 <= values["P"].value <= MAX_JOB_DURATION:
            raise fail(f"G4 needs its dwell P in seconds, 0..{MAX_JOB_DURATION:g}")
        event("dwell", hold=values["P"].value)
    if "cutter compensation" in modes:
        _cutter_compensation(*modes["cutter compensation"], values, state, segments, fail)
    if "coordinate system" in modes:
        name = modes["coordinate system"][1]
        if name not in state.offsets:
            raise fail(f"{name} has no work offset: give it in the job as gcode.work_offsets.{name}: [x, y] (m)")
        state.system = name
    if path_control is not None:
        state.blend = _path_control(path_control, values, state.units, fail)
    if "distance mode" in modes:
        state.incremental = modes["distance mode"][1] == "incremental"
    if "tool length offset" in modes:
        state.length_offset = modes["tool length offset"][1] == "on"
    if motion_word is not None:
        state.motion = motion_word[1]

    if non_modal in ("G28", "G30", "G28.1", "G30.1"):
        moves = _stored_position(modes["non-modal"][0], values, modes, state, rapid_feed, fail, event)
    else:
        moves = [_move(values, modes, state, rapid_feed, fail, event, non_modal == "machine coordinates")]
    if "stopping" in m_words and m_words["stopping"][1] != "end":
        state.pending_pause = m_words["stopping"][1]
    return [move for move in moves if move is not None]


def _add(programmed: Segment, state: _State, segments: list[Segment], fail: Fail) -> None:
    """Append a programmed move as the tool makes it: beside the contour under G41 / G42
    (the previous segment's end may move back to an inside corner), from where G40 left
    the tool for the move after it."""
    if state.compensation is not None:
        tool_at = tuple(float(v) for v in segments[-1].end) if segments else programmed.start
        try:
            replaced, moves = state.compensation.move(programmed, tool_at)
        except ValueError as exc:
            raise fail(str(exc)) from None
        if replaced is not None:
            segments[-1] = replaced
        segments.extend(moves)
        return
    if state.exit_from is not None:
        if isinstance(programmed, Arc):
            raise fail("the move after G40 leaves the compensated path: it must be straight (G0 or G1), not an arc")
        start, state.exit_from = state.exit_from, None
        if math.dist(start, programmed.end) * 1000.0 < MIN_MOVE_MM:
            return
        programmed = Line(start, programmed.end, programmed.feed, programmed.blend)
    segments.append(programmed)


def _cutter_compensation(word: Word, side: int | None, values: dict[str, Word], state: _State,
                         segments: list[Segment], fail: Fail) -> None:
    """G40 off; G41 / G42 on with the diameter of tool D (or of the loaded tool) from the
    job's `tools`, G41.1 / G42.1 with the diameter D itself (negative: the other side)."""
    if side is None:
        if state.compensation is not None and state.compensation.started and segments:
            state.exit_from = tuple(float(v) for v in segments[-1].end)
        state.compensation = None
        return
    if state.compensation is not None:
        raise fail(f"{word.text} with cutter compensation already on ({state.compensation.name}): "
                   "turn it off with G40 first")
    d = values.get("D")
    if word.value in (41.1, 42.1):
        if d is None:
            raise fail(f"{word.text} needs D, the tool's diameter")
        diameter = _millimetres(d, state.units)
    else:
        tool = state.loaded if d is None else d.value
        if d is not None and (d.value < 0 or d.value != int(d.value)):
            raise fail(f"{d.text}: D is a tool number, a whole number >= 0")
        if tool is None:
            raise fail(f"{word.text} without D and no tool loaded (T M6): give D, the tool's number")
        if int(tool) not in state.tools:
            raise fail(f"tool {int(tool)} has no diameter: give it in the job as gcode.tools: "
                       f"{{{int(tool)}: DIAMETER}} (m)")
        diameter = state.tools[int(tool)]
    if diameter < 0:
        side, diameter = -side, -diameter
    state.compensation = Compensation(side, diameter / 2000.0, word.code)
    state.exit_from = None


def _path_control(mode: str, values: dict[str, Word], units: str, fail: Fail) -> Blend | None:
    """G61 / G61.1: exact stops; G64 P Q: blend within P, merge within Q (default P)."""
    if mode != "blend":
        return EXACT_STOP
    if "P" not in values:
        if "Q" in values:
            raise fail(f"G64 {values['Q'].text} needs its P (the blend tolerance) too")
        return None
    tolerance = _millimetres(values["P"], units) / 1000.0
    merge = _millimetres(values["Q"], units) / 1000.0 if "Q" in values else tolerance
    if not (0.0 <= tolerance <= 0.01 and 0.0 <= merge <= 0.01):
        raise fail(f"G64 P and Q are tolerances from 0 to 10 mm, got {values['P'].text}"
                   + (f" {values['Q'].text}" if "Q" in values else ""))
    return Blend(tolerance, merge)


def _move(values: dict[str, Word], modes: dict, state: _State, rapid_feed: float, fail: Fail, event,
          machine: bool) -> Segment | None:
    """The line's move, if it has one; Z changes the tool's engagement (tool events)."""
    axes = [values.get("X"), values.get("Y")]
    arc_words = [values[letter] for letter in "IJR" if letter in values]
    explicit = modes.get("motion mode")
    if explicit is not None and explicit[1] is None:        # G80: no motion mode (no canned cycle runs)
        state.motion = None
    z_word = values.get("Z")
    if machine and (state.motion not in (0, 1) or state.incremental):
        raise fail("G53 moves in machine coordinates with G0 or G1 and G90 only")
    if machine and state.compensation is not None:
        raise fail(f"G53 with cutter compensation on ({state.compensation.name}): turn it off with G40 first")
    if z_word is not None:
        _set_z((state.z or 0.0) + _millimetres(z_word, state.units) if state.incremental
               else _millimetres(z_word, state.units), state, event)
    if axes == [None, None]:
        if explicit is not None and explicit[1] in (2, 3) and "R" in values:
            raise fail(f"{explicit[0].text} {values['R'].text} needs its end point X and/or Y "
                       "(an R arc cannot be a full circle: give I and J)")
        if state.motion in (2, 3) and ("I" in values or "J" in values):
            axes = [None, None]                              # I J alone: a full circle from here
        elif arc_words:
            raise fail(f"{arc_words[0].text} without an end point: an arc needs X and/or Y")
        elif explicit is not None and explicit[1] in (2, 3) and z_word is None:
            raise fail(f"{explicit[0].text} needs its end point X and/or Y, or I and J for a full circle")
        else:
            return None
    if state.motion is None:
        first = next((word for word in axes if word is not None), arc_words[0] if arc_words else None)
        raise fail(f"{first.text} with no motion mode in force: give G0, G1, G2 or G3 first")
    name = MOTION_NAMES[state.motion]
    if arc_words and state.motion in (0, 1):
        raise fail(f"{arc_words[0].text} belongs to an arc, but the motion mode is {name}")
    offset = (0.0, 0.0) if machine else state.offsets[state.system]
    if state.position is None:
        _set_start(axes, state, name, offset, fail)
        return None
    here = state.position
    target = _target(axes, state, offset)
    if state.motion == 0:
        feed = rapid_feed
    elif state.feed is None:
        raise fail(f"{name} with no feed: give F ({state.units} per minute) on this line or before it")
    else:
        feed = state.feed
    state.position = target
    if state.motion in (0, 1):
        if math.dist(here, target) < MIN_MOVE_MM:
            log.debug("skipped a %s that does not move, at (%g, %g) mm", name, *here)
            return None
        return Line(_metres(here), _metres(target), feed, state.blend)
    return _arc(here, target, values, state, feed, fail)


def _target(axes: list[Word | None], state: _State, offset) -> tuple[float, float]:
    """Where the axis words send the tool (mm, machine): absolute in the coordinate system
    at `offset`, or incremental from here; an axis not named stays."""
    here = state.position
    return tuple(here[axis] if word is None
                 else here[axis] + _millimetres(word, state.units) if state.incremental
                 else _millimetres(word, state.units) + offset[axis]
                 for axis, word in enumerate(axes))


def _set_z(z: float, state: _State, event) -> None:
    """Z (mm) as the tool engaged or not: going down past `engage_z` is an `engage` event at
    the start of the line's move (a plunge or a ramp), going up a `retract` at its end;
    None is Z home, above the work (the tool retracted)."""
    was = state.z is not None and state.z <= state.engage_z
    now = z is not None and z <= state.engage_z
    state.z = z
    if now and not was:
        event("engage")
    elif was and not now:
        state.pending_retract = True


def _stored_position(word: Word, values: dict[str, Word], modes: dict, state: _State, rapid_feed: float,
                     fail: Fail, event) -> list[Segment]:
    """G28 / G30 as LinuxCNC moves: a rapid to the intermediate point the axis words give
    (in the coordinate system and distance mode in force), then a rapid to the stored
    position (machine coordinates) of the named axes, or of all when none is named (Z's
    is Z home: the tool retracted). G28.1 / G30.1 store where the tool is."""
    code = word.code[:3]
    named = [values.get(letter) for letter in "XYZ"]
    if "motion mode" in modes and modes["motion mode"][1] is not None:
        raise fail(f"{word.text} and {modes['motion mode'][0].text} on one line: both use the axis words")
    if word.code.endswith(".1"):
        if any(named):
            raise fail(f"{word.text} stores where the tool is: it takes no axis words")
        if state.position is None:
            raise fail(f"{word.text} before the path's start is known: there is no position to store")
        state.stored[code] = state.position
        return []
    if state.compensation is not None:
        raise fail(f"{word.text} with cutter compensation on ({state.compensation.name}): turn it off with G40 first")
    every = not any(named)
    home_axes = [every or named[axis] is not None for axis in (0, 1)]
    stored = state.stored.get(code)
    if stored is None and any(home_axes):
        raise fail(f"{word.text} has no stored position: give it in the job as gcode.{code.lower()}: [x, y] "
                   f"(m, machine coordinates, as G53 moves), or store one with {code}.1")
    if named[2] is not None:
        _set_z((state.z or 0.0) + _millimetres(named[2], state.units) if state.incremental
               else _millimetres(named[2], state.units), state, event)
    if every or named[2] is not None:
        _set_z(None, state, event)
    if state.position is None:
        if not all(home_axes):
            raise fail(f"{word.text} moves only one axis, but the path has no start: begin with G0 X Y, "
                       "or give the job a start")
        state.position = stored                 # the start; the approach to it is the stream's
        return []
    here = state.position
    waypoint = _target(named[:2], state, state.offsets[state.system])
    final = tuple(stored[axis] if home_axes[axis] else waypoint[axis] for axis in (0, 1))
    state.position = final
    return [Line(_metres(a), _metres(b), rapid_feed, state.blend)
            for a, b in ((here, waypoint), (waypoint, final)) if math.dist(a, b) >= MIN_MOVE_MM]


def _set_start(axes: list[Word | None], state: _State, name: str, offset, fail: Fail) -> None:
    """The first move of a job without `start`: an absolute G0 to the start point."""
    if state.motion != 0:
        raise fail(f"{name} is the first move, but the path has no start: begin with G0 to the "
                   "start point, or give the job a start")
    if state.incremental:
        raise fail("the first G0 is incremental (G91), but the path has no start: make it "
                   "absolute (G90), or give the job a start")
    if None in axes:
        missing = "X" if axes[0] is None else "Y"
        raise fail(f"the first G0 sets the path's start point, so it needs both X and Y; {missing} is missing")
    state.position = (_millimetres(axes[0], state.units) + offset[0], _millimetres(axes[1], state.units) + offset[1])


def _arc(start: tuple[float, float], end: tuple[float, float], values: dict[str, Word], state: _State,
         feed: float, fail: Fail) -> Arc:
    """The arc of a G2 / G3 from `start` to `end` (mm), centred by I J or by R, read as
    LinuxCNC reads it: it ends exactly at `end`, turning P times about its centre."""
    counter_clockwise = state.motion == 3
    units = state.units
    name = "G3" if counter_clockwise else "G2"
    direction = 1.0 if counter_clockwise else -1.0
    per_unit = MILLIMETRES_PER_UNIT[units]
    turns = 1
    if "P" in values:
        if values["P"].value < 1 or values["P"].value != int(values["P"].value) or values["P"].value > 100:
            raise fail(f"{name} {values['P'].text}: P is the number of turns, a whole number 1..100")
        turns = int(values["P"].value)
    chord = math.dist(start, end)
    if "R" in values:
        if "I" in values or "J" in values:
            raise fail(f"{name} with both R and I/J: give the centre one way")
        centre = _centre_from_radius(start, end, values["R"], direction, units, name, fail)
    elif "I" in values or "J" in values:
        offset = [_millimetres(values[letter], units) if letter in values else 0.0 for letter in "IJ"]
        centre = (start[0] + offset[0], start[1] + offset[1])
    else:
        raise fail(f"{name} needs its centre: the offset I and/or J, or the radius R")
    radius = math.dist(start, centre)
    end_radius = math.dist(end, centre)
    if radius < RADIUS_TOLERANCE[units] * per_unit or end_radius < RADIUS_TOLERANCE[units] * per_unit:
        raise fail(f"{name}'s centre is its start or end point: an arc needs a radius")
    error = abs(end_radius - radius)
    spiral = SPIRAL_TOLERANCE[units] * per_unit
    if error > 100 * spiral or (error > SPIRAL_RELATIVE_TOLERANCE * max(radius, end_radius) and error > spiral):
        raise fail(f"{name} end is {end_radius / per_unit:.6g} {units} from the centre but the start "
                   f"is {radius / per_unit:.6g} {units} from it: {error / per_unit:.4g} {units} apart, more "
                   f"than LinuxCNC's {spiral / per_unit:.4g} {units} (or 0.1 % of the radius)")
    start_angle = math.atan2(start[1] - centre[1], start[0] - centre[0])
    if chord < MIN_MOVE_MM:
        turn = 2 * math.pi                              # ends where it starts: a full circle
    else:
        end_angle = math.atan2(end[1] - centre[1], end[0] - centre[0])
        turn = ((end_angle - start_angle) * direction) % (2 * math.pi) or 2 * math.pi
    turn += 2 * math.pi * (turns - 1)
    return Arc(_metres(centre), radius / 1000.0, start_angle, direction * turn, feed,
               (end_radius - radius) / 1000.0, state.blend)


def _centre_from_radius(start, end, radius_word: Word, direction: float, units: str,
                        name: str, fail: Fail) -> tuple[float, float]:
    """The centre (mm) of an R-form arc: R > 0 the arc of at most 180 degrees, R < 0 the longer."""
    radius = _millimetres(radius_word, units)
    chord = math.dist(start, end)
    if chord < MIN_MOVE_MM:
        raise fail(f"{name} {radius_word.text} ends where it starts: a full circle needs I and J")
    if abs(radius) < MIN_MOVE_MM:
        raise fail(f"{radius_word.text}: the radius must not be zero")
    half = chord / 2
    if half - abs(radius) > RADIUS_TOLERANCE[units] * MILLIMETRES_PER_UNIT[units]:
        raise fail(f"{radius_word.text} is too small to reach the end point, "
                   f"{chord / MILLIMETRES_PER_UNIT[units]:.6g} {units} away")
    height = math.sqrt(max(radius * radius - half * half, 0.0))
    along = ((end[0] - start[0]) / chord, (end[1] - start[1]) / chord)
    left = (-along[1], along[0])
    # the short arc's centre lies on the side it turns to (left for G3, right for G2),
    # the long arc's on the other
    side = direction * math.copysign(1.0, radius)
    middle = ((start[0] + end[0]) / 2, (start[1] + end[1]) / 2)
    return (middle[0] + side * height * left[0], middle[1] + side * height * left[1])


# -- where an inline program's lines stand in the job file ------------------------------------

def _program_first_line(section: Section) -> int:
    """The job-file line (1-based) of the inline program's first line.

    A literal block (`program: |`, with any chomping or indentation indicator, on the
    key's line or the next) starts on the line after its indicator and keeps one
    program line per file line. A one-line scalar is on its own line. Folded and
    multi-line flow scalars do not keep the lines, so they are refused.
    """
    node = _scalar_node(section.file, section.path.split(".") + ["program"])
    if node is None:                 # not found by composing (e.g. a merge key): assume 'program: |'
        return (section.line_of("program") or 0) + 1
    if node.style == "|":
        return node.start_mark.line + 2
    if node.style != ">" and node.start_mark.line == node.end_mark.line and "\n" not in node.value.rstrip("\n"):
        return node.start_mark.line + 1
    raise section.error("program", "must be a literal block ('program: |' and the G-code lines "
                        "under it) so that each G-code line keeps its line in the file")


def _scalar_node(file: str, keys: list[str]) -> yaml.ScalarNode | None:
    """The YAML node at `keys` in `file`, composed again for its position and style."""
    try:
        node = yaml.compose(read_text(file), Loader=yaml.SafeLoader)
    except (ConfigError, yaml.YAMLError):
        return None
    for key in keys:
        if not isinstance(node, yaml.MappingNode):
            return None
        node = next((value for name, value in node.value
                     if isinstance(name, yaml.ScalarNode) and name.value == key), None)
    return node if isinstance(node, yaml.ScalarNode) else None
