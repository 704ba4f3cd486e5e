"""Geometric paths on the work-piece (table frame): lines and arcs, parametrised by arc length.

A `Path` is a chain of segments that join end to start, with the tool events (spindle,
coolant, engage, dwell, pause) that happen at its joints. It evaluates positions and
unit tangents at any arc lengths at once (vectorised over the samples and the segments
alike, so a path of 200,000 segments costs what its samples cost), and tells where the
tangent breaks (corners). Each segment may carry the blending in force where it ends
(`Blend`, G64 P Q / G61); the time law's look-ahead (`orthoglide.plan.blend`) decides
from it which corners are blended and which are exact stops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class Blend:
    """How a corner after a segment may be passed: within `tolerance` of the programmed
    corner (G64 P, m; 0: an exact stop, G61), merging runs of lines that stay within
    `merge` of one line (G64 Q, m)."""

    tolerance: float
    merge: float


EXACT_STOP = Blend(0.0, 0.0)


@dataclass(frozen=True)
class Line:
    start: tuple[float, float]
    end: tuple[float, float]
    feed: float                      # m/s, the tool's speed along this segment
    blend: Blend | None = None       # at its end; None: the machine's default

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)

    def point(self, u: np.ndarray) -> np.ndarray:
        start, end = np.asarray(self.start), np.asarray(self.end)
        return start + (np.asarray(u) / self.length)[..., None] * (end - start)

    def tangent(self, u: np.ndarray) -> np.ndarray:
        start, end = np.asarray(self.start), np.asarray(self.end)
        return np.broadcast_to((end - start) / self.length, np.shape(u) + (2,))


@dataclass(frozen=True)
class Arc:
    """An arc about `centre`; with `radius_change` != 0 the radius changes linearly with
    the angle (LinuxCNC's arcs whose end is not quite on the start's circle, which end
    exactly at the programmed point). The parameter is the length along the mean radius,
    which is the arc length to a relative (radius_change / (sweep radius))^2 / 2."""

    centre: tuple[float, float]
    radius: float                    # at the start
    start_angle: float               # radians, of the start point seen from the centre
    sweep: float                     # radians, > 0 counter-clockwise
    feed: float
    radius_change: float = 0.0       # end radius - start radius
    blend: Blend | None = None

    @property
    def length(self) -> float:
        return abs(self.sweep) * (self.radius + 0.5 * self.radius_change)

    @property
    def min_radius(self) -> float:
        return min(self.radius, self.radius + self.radius_change)

    @property
    def start(self) -> tuple[float, float]:
        return tuple(self.point(np.array(0.0)))

    @property
    def end(self) -> tuple[float, float]:
        return tuple(self.point(np.array(self.length)))

    def point(self, u: np.ndarray) -> np.ndarray:
        return _arc_point(np.asarray(self.centre), self.radius, self.start_angle, math.copysign(1.0, self.sweep),
                          self.radius_change / abs(self.sweep), np.asarray(u, dtype=float))

    def tangent(self, u: np.ndarray) -> np.ndarray:
        return _arc_tangent(self.radius, self.start_angle, math.copysign(1.0, self.sweep),
                            self.radius_change / abs(self.sweep), np.asarray(u, dtype=float))


def _arc_angle(radius, rate, u):
    """The angle turned phi(u) from u = radius phi + rate phi^2 / 2 (rate = dr/dphi), in a
    form that is exact for rate = 0 and has no cancellation."""
    return 2.0 * u / (radius + np.sqrt(np.maximum(radius * radius + 2.0 * rate * u, 0.0)))


def _arc_point(centre, radius, start_angle, sign, rate, u):
    phi = _arc_angle(radius, rate, u)
    angle = start_angle + sign * phi
    r = np.asarray(radius + rate * phi)[..., None]
    return centre + r * np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def _arc_tangent(radius, start_angle, sign, rate, u):
    phi = _arc_angle(radius, rate, u)
    angle = start_angle + sign * phi
    r = radius + rate * phi
    radial = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    along = np.stack([-np.sin(angle), np.cos(angle)], axis=-1)
    d = np.asarray(rate)[..., None] * radial + np.asarray(sign * r)[..., None] * along
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


Segment = Line | Arc


#: what each tool event means; every one happens with the tool at rest (an exact stop)
EVENT_KINDS = {
    "spindle_cw": "spindle on, clockwise (M3)", "spindle_ccw": "spindle on, counter-clockwise (M4)",
    "spindle_stop": "spindle off (M5)", "spindle_speed": "spindle speed, rev/min (S)",
    "coolant_mist": "mist coolant on (M7)", "coolant_flood": "flood coolant on (M8)",
    "coolant_off": "coolant off (M9)", "engage": "tool engaged: Z down to cutting", "retract": "tool retracted: Z up",
    "dwell": "dwell: hold still for `hold` s (G4)", "pause": "program pause (M0)",
    "optional_pause": "optional pause (M1)", "tool_change": "tool change to T`value` (M6): a pause",
}
#: the events at which the job pauses until the operator resumes (M1 only with optional stop on)
PAUSE_KINDS = ("pause", "optional_pause", "tool_change")


@dataclass(frozen=True)
class ToolEvent:
    """Something the tool does at a joint of the path (0: before the first segment,
    len(segments): after the last), with the tool at rest; `hold` s of standing still."""

    joint: int
    kind: str
    value: float | None = None
    hold: float = 0.0
    line: int | None = None          # the program line it came from, for the log


@dataclass(frozen=True)
class Path:
    """Segments joined end to start; s runs from 0 to `length`."""

    segments: tuple[Segment, ...]
    events: tuple[ToolEvent, ...] = ()
    breaks: np.ndarray = field(init=False, repr=False)   # cumulative arc length at each joint
    _table: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        count = len(self.segments)
        table = {"arc": np.zeros(count, dtype=bool), "a": np.zeros((count, 2)), "b": np.zeros((count, 2)),
                 "radius": np.ones(count), "angle": np.zeros(count), "sign": np.ones(count),
                 "rate": np.zeros(count), "length": np.zeros(count)}
        for i, seg in enumerate(self.segments):
            if isinstance(seg, Arc):
                table["arc"][i] = True
                table["a"][i] = seg.centre
                table["radius"][i], table["angle"][i] = seg.radius, seg.start_angle
                table["sign"][i], table["rate"][i] = math.copysign(1.0, seg.sweep), seg.radius_change / abs(seg.sweep)
            else:
                table["a"][i] = seg.start
                table["b"][i] = np.subtract(seg.end, seg.start) / seg.length
            table["length"][i] = seg.length
        object.__setattr__(self, "_table", table)
        object.__setattr__(self, "breaks", np.concatenate([[0.0], np.cumsum(table["length"])]))

    @property
    def length(self) -> float:
        return float(self.breaks[-1])

    def _locate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        index = np.clip(np.searchsorted(self.breaks, s, side="right") - 1, 0, len(self.segments) - 1)
        return index, s - self.breaks[index]

    def _evaluate(self, s: np.ndarray, tangent: bool) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        index, local = self._locate(s.ravel())
        t = self._table
        out = np.empty(local.shape + (2,))
        line = ~t["arc"][index]
        i, u = index[line], local[line]
        out[line] = t["b"][i] if tangent else t["a"][i] + u[:, None] * t["b"][i]
        i, u = index[~line], local[~line]
        if len(i):
            out[~line] = (_arc_tangent(t["radius"][i], t["angle"][i], t["sign"][i], t["rate"][i], u) if tangent
                          else _arc_point(t["a"][i], t["radius"][i], t["angle"][i], t["sign"][i], t["rate"][i], u))
        return out.reshape(s.shape + (2,))

    def point(self, s: np.ndarray) -> np.ndarray:
        """Positions (..., 2) at arc lengths s."""
        return self._evaluate(s, tangent=False)

    def tangent(self, s: np.ndarray) -> np.ndarray:
        """Unit tangents dr/ds (..., 2) at arc lengths s."""
        return self._evaluate(s, tangent=True)

    def turns(self) -> np.ndarray:
        """The tangent's turn (rad, signed) at each inner joint i = 1 .. len - 1 (index i - 1)."""
        if len(self.segments) < 2:
            return np.zeros(0)
        before = self._end_tangents()[:-1]
        after = self._start_tangents()[1:]
        cross = before[:, 0] * after[:, 1] - before[:, 1] * after[:, 0]
        return np.arctan2(cross, np.sum(before * after, axis=1))

    def _start_tangents(self) -> np.ndarray:
        return self.tangent(self.breaks[:-1])

    def _end_tangents(self) -> np.ndarray:
        t = self._table
        out = t["b"].copy()
        arc = np.nonzero(t["arc"])[0]
        if len(arc):
            out[arc] = _arc_tangent(t["radius"][arc], t["angle"][arc], t["sign"][arc], t["rate"][arc],
                                    t["length"][arc])
        return out

    def corners(self, tolerance_rad: float = 1e-9) -> list[int]:
        """Indices i of the joints between segment i-1 and i where the tangent breaks."""
        return (np.nonzero(np.abs(self.turns()) > tolerance_rad)[0] + 1).tolist()


@dataclass(frozen=True)
class Placement:
    """Where a part lies on the table: a point p of the part is at offset + R(rotate_deg) (scale p).

    Rotation and scale are about the part's own origin (the origin of its program or of
    its `path:` coordinates); feeds are cutting speeds and do not scale, nor do blend
    tolerances (they bound the tool's deviation on the table).
    """

    offset: tuple[float, float] = (0.0, 0.0)
    rotate_deg: float = 0.0
    scale: float = 1.0

    @property
    def matrix(self) -> np.ndarray:
        c, s = math.cos(math.radians(self.rotate_deg)), math.sin(math.radians(self.rotate_deg))
        return self.scale * np.array([[c, -s], [s, c]])

    def point(self, p) -> np.ndarray:
        """The table-frame position of part points p (..., 2)."""
        return np.asarray(self.offset) + np.asarray(p, dtype=float) @ self.matrix.T

    def then(self, after: "Placement") -> "Placement":
        """This placement followed by `after`: p -> after.point(self.point(p))."""
        offset = after.point(self.offset)
        return Placement((float(offset[0]), float(offset[1])), self.rotate_deg + after.rotate_deg,
                         self.scale * after.scale)

    def segment(self, segment: Segment) -> Segment:
        (xx, xy), (yx, yy) = self.matrix.tolist()
        ox, oy = self.offset

        def place(p: tuple[float, float]) -> tuple[float, float]:       # one point, in plain floats
            return (ox + xx * p[0] + xy * p[1], oy + yx * p[0] + yy * p[1])

        if isinstance(segment, Line):
            return replace(segment, start=place(segment.start), end=place(segment.end))
        return replace(segment, centre=place(segment.centre), radius=segment.radius * self.scale,
                       radius_change=segment.radius_change * self.scale,
                       start_angle=segment.start_angle + math.radians(self.rotate_deg))

    def path(self, path: Path) -> Path:
        """The path placed; the same path where the placement is none (a long program is not copied)."""
        if self == Placement():
            return path
        return Path(tuple(self.segment(s) for s in path.segments), path.events)
