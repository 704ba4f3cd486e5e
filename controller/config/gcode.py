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

with an optional `rapid_feed` (m/s, default 0.1): the feed of G0 moves.

What a program may say, all in the XY plane of the table frame:

- G0 (rapid, at `rapid_feed`), G1 (line), G2 / G3 (clockwise / counter-clockwise arc)
  with X Y (the end point) and either I J (the centre, always incremental from the
  arc's start) or R (the radius: R > 0 the arc of at most 180 degrees, R < 0 the longer
  one; R cannot make a full circle, I J can: end point = start point).
- F: the feed in units per minute (G94, the only feed mode), kept until the next F.
- G20 (inch) / G21 (mm, the default), G90 (absolute, the default) / G91 (incremental X Y).
- G17 (XY plane), G40 (cutter compensation off) and G94 are accepted because they
  state what is always so here; G-code preambles carry them.
- M2 / M30 end the program: nothing after that line is read.
- N line numbers are ignored (errors name the line of the file), so are `%` lines,
  blank lines and comments, `( ... )` and from `;` to the end of the line. Letters may
  be either case and spaces may stand anywhere, as in RS274NGC (`G1X10` = `g1 x 10`).

Modal words stay in force from line to line as in real G-code: a line with only X Y
moves in the last motion mode. Everything else is refused, naming the word: Z and
other axes, G18 / G19, dwell, cutter compensation, spindle, coolant, tools, pauses,
parameters and expressions, a G2 / G3 without I J or R or without X Y, an arc whose
end is more than 1e-6 m off the circle through its start, a G1 / G2 / G3 before any F.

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
- An arc's radius is the distance from its start to its centre; after it, the tool is
  at the programmed end point (at most 1e-6 m from the arc's own end), where the next
  move starts.
"""

from __future__ import annotations

import logging
import math
import os
import re
from dataclasses import dataclass
from typing import Callable
from pathlib import Path as FilePath

import yaml

from orthoglide.config.limits import MAX_MAGNITUDE
from orthoglide.config.yamlfile import ConfigError, Section, read_text
from orthoglide.model.path import Arc, Line, Segment
from orthoglide.model.profile import PathLimits

log = logging.getLogger(__name__)

Fail = Callable[[str], ConfigError]     # the error about the line being read, with this message

DEFAULT_RAPID_FEED = 0.1            # m/s, the feed of G0 moves
ARC_END_TOLERANCE_MM = 1e-3         # 1e-6 m: how far an arc's end may be off its circle
MIN_MOVE_MM = 1e-6                  # 1e-9 m: a G0 / G1 shorter than this is skipped
MILLIMETRES_PER_UNIT = {"mm": 1.0, "in": 25.4}

# The G codes read here, by number: (modal group, setting). Two codes of one group
# on one line are refused, as in RS274NGC.
G_CODES = {
    0: ("motion mode", 0), 1: ("motion mode", 1), 2: ("motion mode", 2), 3: ("motion mode", 3),
    17: ("plane", "XY"),
    20: ("units", "in"), 21: ("units", "mm"),
    40: ("cutter compensation", "off"),
    90: ("distance mode", "absolute"), 91: ("distance mode", "incremental"),
    94: ("feed mode", "units per minute"),
}
MOTION_NAMES = {0: "G0", 1: "G1", 2: "G2", 3: "G3"}
PROGRAM_END = {"M2", "M30"}
VALUE_LETTERS = "XYIJRFN"           # letters that carry a value, at most once a line

# Why a word is refused, by code (G4, M3) or by letter (Z): said after the word.
REFUSED = {
    "G4": "dwell", "G18": "only the XY plane, G17", "G19": "only the XY plane, G17",
    "G41": "cutter compensation", "G42": "cutter compensation", "G43": "tool length offset",
    "G93": "inverse-time feed: F is in units per minute (G94)", "G95": "feed per revolution",
    "G53": "machine coordinates", "G54": "work offsets", "G92": "coordinate offsets",
    "G90.1": "I J are always incremental", "G91.1": "I J are always incremental",
    "M0": "program pause", "M1": "optional pause", "M3": "spindle", "M4": "spindle", "M5": "spindle",
    "M6": "tool change", "M7": "coolant", "M8": "coolant", "M9": "coolant",
    "Z": "the path is in the XY plane", "K": "arcs are in the XY plane: use I and J",
    "A": "rotary axis", "B": "rotary axis", "C": "rotary axis",
    "U": "axis", "V": "axis", "W": "axis",
    "T": "tool selection", "S": "spindle speed", "P": "no word takes a P here", "O": "subroutines",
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

    position: tuple[float, float] | None    # mm, table frame; None until the start is known
    motion: int | None = None               # 0..3, the last motion code
    units: str = "mm"
    incremental: bool = False
    feed: float | None = None               # m/s, from the last F


def read_gcode_section(section: Section, start: tuple[float, float] | None,
                       limits: PathLimits) -> tuple[Segment, ...]:
    """The segments of a job's `gcode:` section; raises `ConfigError` on any mistake.

    `limits` is part of the interface the job's segment readers share; G-code gives
    every feed itself (F), so it is not needed here.
    """
    rapid_feed = section.number("rapid_feed", DEFAULT_RAPID_FEED, above=0.0, unit="m/s")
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
    return read_gcode(text, start, rapid_feed, file=file, first_line=first_line)


def read_gcode(text: str, start: tuple[float, float] | None, rapid_feed: float = DEFAULT_RAPID_FEED,
               *, file: str = "<program>", first_line: int = 1) -> tuple[Segment, ...]:
    """The segments of a G-code program; line i of `text` (0-based) is reported as
    line `first_line + i` of `file`."""
    state = _State(None if start is None else (float(start[0]) * 1000.0, float(start[1]) * 1000.0))
    segments: list[Segment] = []
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if len(lines) > 1 and lines[-1] == "":
        lines.pop()                     # the newline that ends the last line starts none
    line_number = first_line

    def fail(message: str) -> ConfigError:
        return ConfigError(file, line_number, "gcode", message)

    for index, raw in enumerate(lines):
        line_number = first_line + index
        words, ended = _words(raw, fail)
        segment = _execute(words, state, rapid_feed, fail)
        if segment is not None:
            segments.append(segment)
        if ended:
            break
    if not segments:
        raise ConfigError(file, line_number, "gcode",
                          "the program makes no move: it needs a G1, G2 or G3 "
                          "(or a G0 after the start point)")
    log.debug("%s: %d segments from G-code", file, len(segments))
    return tuple(segments)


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
            raise fail(f"cannot read '{rest}': a word is a letter and a number, e.g. X12.5 "
                       "(no parameters or expressions)")
        value = float(match[2])
        if not abs(value) <= MAX_MAGNITUDE:
            raise fail(f"word {match[1]} has a number beyond +-{MAX_MAGNITUDE:g}")
        words.append(Word(match[1], value, match[0]))
        position = match.end()
    ended = False
    for word in words:
        if word.letter == "M" and word.code in PROGRAM_END:
            ended = True
        elif word.letter == "G" and word.value in G_CODES:
            continue
        elif word.letter not in VALUE_LETTERS:
            why = REFUSED.get(word.code) or REFUSED.get(word.letter)
            raise fail(f"unsupported word {word.text}" + (f" ({why})" if why else ""))
    return words, ended


# -- one line's words into a move ------------------------------------------------------------

def _execute(words: list[Word], state: _State, rapid_feed: float, fail: Fail) -> Segment | None:
    """Apply one line to the modal state; the segment it moves along, if any."""
    modes: dict[str, tuple[Word, object]] = {}
    values: dict[str, Word] = {}
    for word in words:
        if word.letter == "G":
            group, setting = G_CODES[word.value]
            if group in modes:
                raise fail(f"{modes[group][0].text} and {word.text} on one line: both set the {group}")
            modes[group] = (word, setting)
        elif word.letter in VALUE_LETTERS:
            if word.letter in values:
                raise fail(f"{values[word.letter].text} and {word.text} on one line: "
                           f"{word.letter} may be given once")
            values[word.letter] = word

    if "units" in modes:
        state.units = modes["units"][1]
    if "distance mode" in modes:
        state.incremental = modes["distance mode"][1] == "incremental"
    if "F" in values:
        if not values["F"].value > 0:
            raise fail(f"{values['F'].text}: the feed must be > 0 ({state.units} per minute)")
        state.feed = _millimetres(values["F"], state.units) / 60_000.0
    if "motion mode" in modes:
        state.motion = modes["motion mode"][1]

    axes = [values.get("X"), values.get("Y")]
    arc_words = [values[letter] for letter in "IJR" if letter in values]
    if axes == [None, None]:
        explicit = modes.get("motion mode")
        if explicit is not None and explicit[1] in (2, 3):
            raise fail(f"{explicit[0].text} needs its end point X and/or Y "
                       "(for a full circle, the start point)")
        if arc_words:
            raise fail(f"{arc_words[0].text} without an end point: an arc needs X and/or Y")
        return None
    if state.motion is None:
        first = next(word for word in axes if word is not None)
        raise fail(f"{first.text} with no motion mode in force: give G0, G1, G2 or G3 first")
    name = MOTION_NAMES[state.motion]
    if arc_words and state.motion in (0, 1):
        raise fail(f"{arc_words[0].text} belongs to an arc, but the motion mode is {name}")

    if state.position is None:
        _set_start(axes, state, name, fail)
        return None
    here = state.position
    target = tuple(here[axis] if word is None
                   else here[axis] + _millimetres(word, state.units) if state.incremental
                   else _millimetres(word, state.units)
                   for axis, word in enumerate(axes))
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
        return Line(_metres(here), _metres(target), feed)
    return _arc(here, target, values, state.motion == 3, state.units, feed, fail)


def _set_start(axes: list[Word | None], state: _State, name: str, fail: Fail) -> None:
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
    state.position = (_millimetres(axes[0], state.units), _millimetres(axes[1], state.units))


def _arc(start: tuple[float, float], end: tuple[float, float], values: dict[str, Word],
         counter_clockwise: bool, units: str, feed: float, fail: Fail) -> Arc:
    """The arc of a G2 / G3 from `start` to `end` (mm), centred by I J or by R."""
    name = "G3" if counter_clockwise else "G2"
    direction = 1.0 if counter_clockwise else -1.0
    per_unit = MILLIMETRES_PER_UNIT[units]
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
    if radius < MIN_MOVE_MM:
        raise fail(f"{name}'s centre is its start point: an arc needs a radius")
    end_radius = math.dist(end, centre)
    if abs(end_radius - radius) > ARC_END_TOLERANCE_MM:
        raise fail(f"{name} end is {end_radius / per_unit:.6g} {units} from the centre but the start "
                   f"is {radius / per_unit:.6g} {units} from it: the end is not on the arc's circle")
    start_angle = math.atan2(start[1] - centre[1], start[0] - centre[0])
    if chord < MIN_MOVE_MM:
        turn = 2 * math.pi                              # ends where it starts: a full circle
    else:
        end_angle = math.atan2(end[1] - centre[1], end[0] - centre[0])
        turn = ((end_angle - start_angle) * direction) % (2 * math.pi) or 2 * math.pi
    return Arc(_metres(centre), radius / 1000.0, start_angle, direction * turn, feed)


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
    if half > abs(radius) + ARC_END_TOLERANCE_MM:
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
