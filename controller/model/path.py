"""Geometric paths on the work-piece (table frame): lines and arcs, parametrised by arc length.

A `Path` is a chain of segments that join end to start. It evaluates positions and unit
tangents at any arc lengths at once (vectorised), and tells where the tangent breaks
(corners), which the time law turns into exact stops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Line:
    start: tuple[float, float]
    end: tuple[float, float]
    feed: float                      # m/s, the tool's speed along this segment

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)

    def point(self, u: np.ndarray) -> np.ndarray:
        start, end = np.asarray(self.start), np.asarray(self.end)
        return start + (u / self.length)[..., None] * (end - start)

    def tangent(self, u: np.ndarray) -> np.ndarray:
        start, end = np.asarray(self.start), np.asarray(self.end)
        return np.broadcast_to((end - start) / self.length, np.shape(u) + (2,))


@dataclass(frozen=True)
class Arc:
    centre: tuple[float, float]
    radius: float
    start_angle: float               # radians, of the start point seen from the centre
    sweep: float                     # radians, > 0 counter-clockwise
    feed: float

    @property
    def length(self) -> float:
        return self.radius * abs(self.sweep)

    @property
    def start(self) -> tuple[float, float]:
        return tuple(self.point(np.array(0.0)))

    @property
    def end(self) -> tuple[float, float]:
        return tuple(self.point(np.array(self.length)))

    def _angle(self, u: np.ndarray) -> np.ndarray:
        return self.start_angle + math.copysign(1.0, self.sweep) * np.asarray(u) / self.radius

    def point(self, u: np.ndarray) -> np.ndarray:
        angle = self._angle(u)
        return np.asarray(self.centre) + self.radius * np.stack([np.cos(angle), np.sin(angle)], axis=-1)

    def tangent(self, u: np.ndarray) -> np.ndarray:
        angle = self._angle(u)
        direction = math.copysign(1.0, self.sweep)
        return direction * np.stack([-np.sin(angle), np.cos(angle)], axis=-1)


Segment = Line | Arc


@dataclass(frozen=True)
class Path:
    """Segments joined end to start; s runs from 0 to `length`."""

    segments: tuple[Segment, ...]
    breaks: np.ndarray = field(init=False, repr=False)   # cumulative arc length at each joint

    def __post_init__(self) -> None:
        lengths = [seg.length for seg in self.segments]
        object.__setattr__(self, "breaks", np.concatenate([[0.0], np.cumsum(lengths)]))

    @property
    def length(self) -> float:
        return float(self.breaks[-1])

    def _locate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        index = np.clip(np.searchsorted(self.breaks, s, side="right") - 1, 0, len(self.segments) - 1)
        return index, s - self.breaks[index]

    def _evaluate(self, s: np.ndarray, what: str) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        index, local = self._locate(s)
        out = np.empty(s.shape + (2,))
        for i, segment in enumerate(self.segments):
            mask = index == i
            if mask.any():
                out[mask] = getattr(segment, what)(local[mask])
        return out

    def point(self, s: np.ndarray) -> np.ndarray:
        """Positions (..., 2) at arc lengths s."""
        return self._evaluate(s, "point")

    def tangent(self, s: np.ndarray) -> np.ndarray:
        """Unit tangents dr/ds (..., 2) at arc lengths s."""
        return self._evaluate(s, "tangent")

    def corners(self, tolerance_rad: float = 1e-9) -> list[int]:
        """Indices i of the joints between segment i-1 and i where the tangent breaks."""
        result = []
        for i in range(1, len(self.segments)):
            before = self.segments[i - 1].tangent(np.array(self.segments[i - 1].length))
            after = self.segments[i].tangent(np.array(0.0))
            turn = math.atan2(before[0] * after[1] - before[1] * after[0], float(before @ after))
            if abs(turn) > tolerance_rad:
                result.append(i)
        return result


@dataclass(frozen=True)
class Placement:
    """Where a part lies on the table: a point p of the part is at offset + R(rotate_deg) (scale p).

    Rotation and scale are about the part's own origin (the origin of its program or of
    its `path:` coordinates); feeds are cutting speeds and do not scale.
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
        if isinstance(segment, Line):
            start, end = self.point(segment.start), self.point(segment.end)
            return Line((float(start[0]), float(start[1])), (float(end[0]), float(end[1])), segment.feed)
        centre = self.point(segment.centre)
        return Arc((float(centre[0]), float(centre[1])), segment.radius * self.scale,
                   segment.start_angle + math.radians(self.rotate_deg), segment.sweep, segment.feed)

    def path(self, path: Path) -> Path:
        return Path(tuple(self.segment(s) for s in path.segments))
