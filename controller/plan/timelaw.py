"""The time law s(t): how far along the path the tool is at each instant.

The tool starts and ends at rest. Along each segment it moves at the segment's feed,
with jerk-limited ramps (Ruckig, one degree of freedom) at the start and end, where
the feed changes, and at corners. Corners (a break in the tangent) are exact stops:
the tool never leaves the path, at the cost of stopping there. Where consecutive
segments join smoothly, the tool passes the joint at the lower of the two feeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import RuckigError, Trajectory

from orthoglide.config.limits import MAX_JOB_DURATION
from orthoglide.model.path import Path
from orthoglide.model.profile import PathLimits, monotonic, profile


class TimeLawError(ValueError):
    """A path no time law is built for: one beyond the limits on input."""


@dataclass(frozen=True)
class TimeLaw:
    """s(t) over the whole path as a chain of 1-D Ruckig moves."""

    starts: np.ndarray              # start time of each move
    moves: tuple[Trajectory, ...]
    unscaled_duration: float
    time_scale: float = 1.0         # > 1: the same law run that many times slower

    def scaled(self, time_scale: float) -> "TimeLaw":
        """The same law run `time_scale` times slower: s'(t) = s(t / time_scale)."""
        return TimeLaw(self.starts, self.moves, self.unscaled_duration, self.time_scale * time_scale)

    @property
    def duration(self) -> float:
        return self.unscaled_duration * self.time_scale

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, ds/dt, d2s/dt2) at times t (clamped to [0, duration])."""
        scale = self.time_scale
        s, v, a = self._sample_unscaled(np.asarray(t, dtype=float) / scale)
        return s, v / scale, a / (scale * scale)

    def _sample_unscaled(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.clip(t, 0.0, self.unscaled_duration)
        index = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.moves) - 1)
        out = np.empty((3,) + t.shape)
        flat_t, flat_i = t.ravel(), index.ravel()
        flat = out.reshape(3, -1)
        for k in range(flat_t.size):
            move = self.moves[flat_i[k]]
            p, v, a = move.at_time(min(flat_t[k] - self.starts[flat_i[k]], move.duration))
            flat[0, k], flat[1, k], flat[2, k] = p[0], v[0], a[0]
        return out[0], out[1], out[2]


def build_time_law(path: Path, limits: PathLimits) -> TimeLaw:
    """Chain jerk-limited moves over the segments: stop at corners and at both ends."""
    corners = set(path.corners())
    count = len(path.segments)
    feeds = [seg.feed for seg in path.segments]
    # speed at each joint: 0 at the ends and at corners, else the lower neighbouring feed
    speed = [0.0] + [0.0 if i in corners else min(feeds[i - 1], feeds[i]) for i in range(1, count)] + [0.0]
    # backward pass: every segment must be able to brake from its entry to its exit speed
    for i in range(count - 1, 0, -1):
        if speed[i] > speed[i + 1] and _move(path, i, speed[i], speed[i + 1], feeds[i], limits) is None:
            low, high = speed[i + 1], speed[i]
            for _ in range(60):
                mid = 0.5 * (low + high)
                low, high = (mid, high) if _move(path, i, mid, speed[i + 1], feeds[i], limits) else (low, mid)
            speed[i] = low
    # forward pass: where a segment is too short to reach its exit speed, lower that speed
    moves: list[Trajectory] = []
    for i in range(count):
        while (move := _move(path, i, speed[i], speed[i + 1], feeds[i], limits)) is None:
            if speed[i + 1] == 0.0:
                raise TimeLawError(f"segment {i + 1}: no jerk-limited move along it ends at rest")
            speed[i + 1] = 0.0 if speed[i + 1] < 1e-9 else 0.8 * speed[i + 1]
        moves.append(move)
    starts = np.concatenate([[0.0], np.cumsum([m.duration for m in moves])])
    if not starts[-1] <= MAX_JOB_DURATION:
        raise TimeLawError(f"the path takes {starts[-1]:.6g} s at its feeds, more than MAX_JOB_DURATION, "
                           f"{MAX_JOB_DURATION:g} s (see the README's limits on input)")
    return TimeLaw(starts[:-1], tuple(moves), float(starts[-1]))


def _move(path: Path, i: int, v_start: float, v_end: float, feed: float,
          limits: PathLimits) -> Trajectory | None:
    """Segment i's move between these joint speeds, or None if it would run backwards."""
    try:
        move = profile(path.breaks[i], path.breaks[i + 1], v_start, v_end, feed, limits)
    except RuckigError:
        return None
    return move if monotonic(move) else None
