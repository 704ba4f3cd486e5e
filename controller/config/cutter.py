"""Cutter radius compensation (G41 / G42): the tool centre's path beside a programmed contour.

A program written for the part's contour says on which side of it the tool cuts (G41
left, G42 right, seen along the motion) and which tool; this module turns each
programmed move into the moves of the tool's centre, one move at a time as LinuxCNC's
interpreter does (`convert_straight_comp1/comp2`, `convert_arc_comp2` in its
`interp_convert.cc`), so that the reader can keep its line-by-line order and its tool
events at their joints. The rules, derived here in closed form:

- The entry move, the first after G41 / G42, is a straight move from where the tool is;
  it ends with the tool beside the programmed end point, offset by the radius
  perpendicular to the programmed move. It must be longer than the tool's radius.
- Every later move is the programmed one offset by the radius: a line shifted along
  its normal, an arc about the same centre with its radius grown or shrunk by the
  tool's (radially, also for an arc whose end is off its start's circle). An arc the
  tool is inside must be larger than the tool.
- Where two moves meet, the turn of the programmed tangent decides: turning away from
  the tool's side (an outside corner) the tool goes around the programmed corner on an
  arc of its own radius; turning towards it (an inside corner) both offset moves are
  cut back to where they intersect; a turn of less than `TANGENT_TOLERANCE` needs no
  join. As in LinuxCNC, a turn towards the tool's side within `CONCAVE_CORNER_TOLERANCE`
  of a full reversal goes around the outside. An inside corner whose intersection would
  cut a move back past its own start (or the next past its end) is refused: the tool
  cannot reach that corner without gouging.

The path of the tool's centre keeps exactly the tool's radius from the programmed
contour along every offset move and join; the entry move (and the exit after G40, which
is the reader's: a straight move from where the tool is) do not. Lengths are in metres,
angles in radians; a refusal is a `ValueError` whose message the reader puts on the line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from orthoglide.model.path import Arc, Line, Segment

CONCAVE_CORNER_TOLERANCE = 0.01     # rad, LinuxCNC's TOLERANCE_CONCAVE_CORNER
TANGENT_TOLERANCE = 1e-6            # rad: a joint turning less is joined as it is (gap <= radius * 1e-6)
REACH_TOLERANCE = 1e-9              # m: how far an intersection may lie past a move's end by rounding
LEFT, RIGHT = 1, -1                 # G41, G42: the side of the tool, +1 on the left of the motion


def _tangent(segment: Segment, at_end: bool) -> np.ndarray:
    return segment.tangent(np.array(segment.length if at_end else 0.0))


def _direction(segment: Segment) -> float:
    return math.copysign(1.0, segment.sweep) if isinstance(segment, Arc) else 0.0


@dataclass(frozen=True)
class _Offset:
    """A programmed move's offset curve q(tau), tau the length along a line or the angle
    turned along an arc (0 at the programmed start), extended beyond both ends."""

    programmed: Segment
    side: int
    radius: float

    @property
    def end(self) -> float:
        segment = self.programmed
        return abs(segment.sweep) if isinstance(segment, Arc) else segment.length

    def _arc_radius(self, tau: float) -> float:
        arc = self.programmed
        rate = arc.radius_change / abs(arc.sweep)
        return arc.radius + rate * tau - self.side * _direction(arc) * self.radius

    def point(self, tau: float) -> np.ndarray:
        segment = self.programmed
        if isinstance(segment, Line):
            along = np.subtract(segment.end, segment.start) / segment.length
            normal = np.array([-along[1], along[0]])
            return np.asarray(segment.start) + self.side * self.radius * normal + tau * along
        angle = segment.start_angle + _direction(segment) * tau
        return np.asarray(segment.centre) + self._arc_radius(tau) * np.array([math.cos(angle), math.sin(angle)])

    def derivative(self, tau: float) -> np.ndarray:
        segment = self.programmed
        if isinstance(segment, Line):
            return np.subtract(segment.end, segment.start) / segment.length
        sign = _direction(segment)
        angle = segment.start_angle + sign * tau
        radial = np.array([math.cos(angle), math.sin(angle)])
        return (segment.radius_change / abs(segment.sweep)) * radial + self._arc_radius(tau) * sign * np.array(
            [-radial[1], radial[0]])

    def locally(self, at_end: bool) -> tuple:
        """("line", point, direction) or ("circle", centre, radius): the curve near an end."""
        segment = self.programmed
        if isinstance(segment, Line):
            return ("line", self.point(0.0), self.derivative(0.0))
        return ("circle", np.asarray(segment.centre), self._arc_radius(self.end if at_end else 0.0))

    def tau(self, point: np.ndarray, near: float) -> float:
        """The parameter of a point on (or next to) the curve, the one nearest `near` for an arc."""
        segment = self.programmed
        if isinstance(segment, Line):
            return float((point - self.point(0.0)) @ self.derivative(0.0))
        angle = math.atan2(point[1] - segment.centre[1], point[0] - segment.centre[0])
        turned = _direction(segment) * (angle - segment.start_angle)
        return turned + 2 * math.pi * round((near - turned) / (2 * math.pi))

    def piece(self, begin: float, end: float, start_point=None) -> Segment:
        """The tool's segment along this offset from tau = begin to end; a line starts at
        `start_point` when given (where the tool is: the entry move, or a line cut before)."""
        segment = self.programmed
        if isinstance(segment, Line):
            start = self.point(begin) if start_point is None else start_point
            stop = self.point(end)
            return Line((float(start[0]), float(start[1])), (float(stop[0]), float(stop[1])), segment.feed,
                        segment.blend)
        sign = _direction(segment)
        rate = segment.radius_change / abs(segment.sweep)
        return Arc(segment.centre, self._arc_radius(begin), segment.start_angle + sign * begin,
                   sign * (end - begin), segment.feed, rate * (end - begin), segment.blend)


@dataclass(frozen=True)
class _Cut:
    """The last move cut: its offset, where the tool's piece of it starts, the piece."""

    offset: _Offset
    begin: float                    # tau where the tool's piece starts (an arc's; a line keeps its start)
    tool: Segment


class Compensation:
    """The tool's moves beside programmed moves, for one G41 / G42 ... G40 run."""

    def __init__(self, side: int, radius: float, name: str):
        self.side = side
        self.radius = radius            # m, >= 0; 0 moves the tool along the programmed path
        self.name = name                # "G41", for messages
        self._last: _Cut | None = None

    @property
    def started(self) -> bool:
        """Whether the entry move has been made (G40 then needs an exit move)."""
        return self._last is not None

    def move(self, programmed: Segment, tool_at: tuple[float, float]) -> tuple[Segment | None, list[Segment]]:
        """The tool's segments for the next programmed move, and the replacement for the
        previous tool segment (its end cut back to an inside corner) or None.
        `tool_at` is where the tool is (the entry move starts there)."""
        if self.radius == 0.0:
            return None, [programmed]
        offset = _Offset(programmed, self.side, self.radius)
        if self._last is None:
            return None, [self._entry(offset, tool_at)]
        if isinstance(programmed, Arc) and self.side * _direction(programmed) > 0 \
                and programmed.min_radius <= self.radius:
            raise ValueError(f"{self.name} cuts inside an arc of radius {programmed.min_radius * 1e3:.6g} mm with a "
                             f"tool of radius {self.radius * 1e3:.6g} mm: the tool does not fit, it would gouge")
        last = self._last
        before, after = _tangent(last.offset.programmed, True), _tangent(programmed, False)
        turn = self.side * math.atan2(before[0] * after[1] - before[1] * after[0], float(before @ after))
        if turn >= math.pi - CONCAVE_CORNER_TOLERANCE:
            turn -= 2 * math.pi                 # (nearly) reversing: around the outside
        begin, replaced, start_point = 0.0, None, None
        if abs(turn) <= TANGENT_TOLERANCE:
            joins = []
        elif turn < 0:                          # outside corner: around it on the tool's radius
            corner = np.asarray(programmed.start)
            leaving = np.asarray(last.tool.end) - corner
            joins = [Arc((float(corner[0]), float(corner[1])), self.radius, math.atan2(leaving[1], leaving[0]),
                         self.side * turn, programmed.feed, 0.0, programmed.blend)]
        else:                                   # inside corner: both cut back to their intersection
            cut_at, begin = self._intersection(last.offset, offset, np.asarray(programmed.start))
            replaced = last.offset.piece(last.begin, cut_at, last.tool.start)
            self._check_kept(last, replaced, cut_at)
            if not -REACH_TOLERANCE / self._scale(offset) <= begin < offset.end - REACH_TOLERANCE / self._scale(offset):
                raise ValueError(self._gouge())
            joins, start_point = [], replaced.end
        tool = offset.piece(begin, offset.end, start_point)
        self._last = _Cut(offset, begin, tool)
        return replaced, joins + [tool]

    def _entry(self, offset: _Offset, tool_at) -> Line:
        programmed = offset.programmed
        if not isinstance(programmed, Line):
            raise ValueError(f"the first move after {self.name} is the entry move: it must be straight "
                             "(G0 or G1), not an arc")
        if programmed.length <= self.radius:
            raise ValueError(f"the entry move after {self.name} is {programmed.length * 1e3:.6g} mm long: it must be "
                             f"longer than the tool's radius, {self.radius * 1e3:.6g} mm")
        entry = offset.piece(0.0, offset.end, np.asarray(tool_at))
        self._last = _Cut(offset, 0.0, entry)
        return entry

    def _intersection(self, first: _Offset, second: _Offset, corner: np.ndarray) -> tuple[float, float]:
        """Where the two offset curves cross nearest the programmed corner. Candidates: the
        crossings of their lines and circles in closed form (a spiral's circle taken at the
        corner) and the first's end; each polished by Newton's method on the curves themselves."""
        guesses = _crossings(first.locally(at_end=True), second.locally(at_end=False)) + [first.point(first.end)]
        found = []
        for guess in guesses:
            a, b = _polish(first, second, first.tau(guess, near=first.end), second.tau(guess, near=0.0))
            point = first.point(a)
            if np.linalg.norm(point - second.point(b)) <= REACH_TOLERANCE:
                found.append((float(np.linalg.norm(point - corner)), a, b))
        if not found:
            raise ValueError(self._gouge())
        _, cut_at, begin = min(found)
        return cut_at, begin

    @staticmethod
    def _scale(offset: _Offset) -> float:
        """Metres per unit of tau."""
        return offset._arc_radius(0.0) if isinstance(offset.programmed, Arc) else 1.0

    def _check_kept(self, last: _Cut, replaced: Segment, cut_at: float) -> None:
        """The previous move, cut back, must still run forwards."""
        if isinstance(replaced, Line):
            kept = np.subtract(replaced.end, replaced.start) @ np.subtract(last.tool.end, last.tool.start)
            if not (kept > 0 and replaced.length > 0):
                raise ValueError(self._gouge())
        elif not last.begin < cut_at <= last.offset.end + REACH_TOLERANCE / self._scale(last.offset):
            raise ValueError(self._gouge())

    def _gouge(self) -> str:
        return (f"{self.name}: the tool (radius {self.radius * 1e3:.6g} mm) cannot reach this inside corner "
                "without gouging (a move is shorter than the tool needs, or an arc too tight)")


def _polish(first: _Offset, second: _Offset, a: float, b: float) -> tuple[float, float]:
    """Newton's method for first(a) = second(b), from (a, b); a non-converging start gives
    whatever it reached (the caller checks the gap)."""
    for _ in range(30):
        gap = first.point(a) - second.point(b)
        if abs(gap[0]) + abs(gap[1]) <= 1e-15:                # m: as close as rounding gets
            break
        da, db = first.derivative(a), second.derivative(b)
        determinant = db[0] * da[1] - da[0] * db[1]        # of [da, -db]
        if not abs(determinant) > 1e-300 or not np.all(np.isfinite(gap)):
            break
        step_a = (db[0] * gap[1] - db[1] * gap[0]) / determinant
        step_b = (da[0] * gap[1] - da[1] * gap[0]) / determinant
        a, b = a - step_a, b - step_b
    return float(a), float(b)


def _crossings(first: tuple, second: tuple) -> list[np.ndarray]:
    """The points where two lines or circles (as `_Offset.locally` gives them) cross."""
    if first[0] == "circle" and second[0] == "line":
        first, second = second, first
    if first[0] == "line" and second[0] == "line":
        (_, a, u), (_, b, v) = first, second
        determinant = u[0] * v[1] - u[1] * v[0]
        if determinant == 0.0:
            return []
        along = ((b[0] - a[0]) * v[1] - (b[1] - a[1]) * v[0]) / determinant
        return [a + along * u]
    if first[0] == "line":
        (_, a, u), (_, centre, radius) = first, second
        b = float(u @ (a - centre))
        discriminant = b * b - (float((a - centre) @ (a - centre)) - radius * radius)
        if discriminant < 0.0:
            return []
        root = math.sqrt(discriminant)
        return [a + (-b - root) * u, a + (-b + root) * u]
    (_, c1, r1), (_, c2, r2) = first, second
    between = c2 - c1
    d = float(np.linalg.norm(between))
    if d == 0.0 or d > r1 + r2 or d < abs(r1 - r2):
        return []
    along = (r1 * r1 - r2 * r2 + d * d) / (2 * d)
    height = math.sqrt(max(r1 * r1 - along * along, 0.0))
    e = between / d
    across = np.array([-e[1], e[0]])
    return [c1 + along * e + height * across, c1 + along * e - height * across]
