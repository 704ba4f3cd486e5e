"""Jerk-limited motion along a path, one degree of freedom: the tool's limits and its moves.

This is the part of the time law that a job file needs already: a segment given by its
`duration` is the segment whose lone rest-to-rest move takes that long, so reading the
job needs `feed_for_duration` before any planning. The time law over a whole path
(`orthoglide.plan.timelaw`) chains these moves.
"""

from __future__ import annotations

from dataclasses import dataclass

from ruckig import InputParameter, Ruckig, Trajectory


@dataclass(frozen=True)
class PathLimits:
    """Limits of the tool's motion along the path (not the joints')."""

    max_acceleration: float
    max_jerk: float


def profile(start: float, end: float, v_start: float, v_end: float, feed: float,
            limits: PathLimits) -> Trajectory:
    """The time-optimal jerk-limited 1-D move from (start, v_start, 0) to (end, v_end, 0)."""
    inp = InputParameter(1)
    inp.current_position = [start]
    inp.current_velocity = [v_start]
    inp.current_acceleration = [0.0]
    inp.target_position = [end]
    inp.target_velocity = [v_end]
    inp.target_acceleration = [0.0]
    inp.max_velocity = [feed]
    inp.max_acceleration = [limits.max_acceleration]
    inp.max_jerk = [limits.max_jerk]
    trajectory = Trajectory(1)
    Ruckig(1).calculate(inp, trajectory)
    return trajectory


def monotonic(trajectory: Trajectory) -> bool:
    """True when the move never runs backwards along the path: its speed is >= 0 throughout.

    The speed is piecewise quadratic (constant jerk per phase), so its least value in each
    phase is at an end of the phase or where the acceleration crosses zero.
    """
    for phases in trajectory.profiles[0]:
        for duration, jerk, v, a in zip(phases.t, phases.j, phases.v, phases.a):
            lowest = min(v, v + a * duration + jerk * duration * duration / 2)
            if jerk != 0.0 and 0.0 < -a / jerk < duration:
                lowest = min(lowest, v - a * a / (2 * jerk))
            if lowest < -1e-12:
                return False
    return True


def rest_to_rest_duration(length: float, feed: float, limits: PathLimits) -> float:
    """How long a lone segment of this length takes at this feed, from rest to rest."""
    return profile(0.0, length, 0.0, 0.0, feed, limits).duration


def feed_for_duration(length: float, duration: float, limits: PathLimits) -> float:
    """The feed at which a lone segment, from rest to rest, takes exactly `duration`.

    Raises ValueError when even an unbounded feed cannot make it that fast.
    """
    fastest = rest_to_rest_duration(length, 1e6, limits)
    if duration < fastest:
        raise ValueError(f"cannot be done in {duration:g} s: the path limits need at least {fastest:.4g} s")
    low, high = length / duration, 1e6        # duration(feed) decreases with the feed
    for _ in range(200):
        mid = 0.5 * (low + high)
        if rest_to_rest_duration(length, mid, limits) > duration:
            low = mid
        else:
            high = mid
        if high - low <= 1e-13 * high:
            break
    return high
