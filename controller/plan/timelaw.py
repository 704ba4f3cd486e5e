"""The time law s(t): how far along the path the tool is at each instant, with look-ahead.

The tool starts and ends at rest, and stops where it is told to (exact stops: a corner
that is not blended, a tool event). Each segment has a speed bound, its `cap`: its
feed, and on an arc of radius r also sqrt(a r) and (j r^2)^(1/3), so that the sideways
acceleration v^2 / r and the sideways jerk v^3 / r^2 stay within the path's limits
(`max_path_acceleration`, `max_path_jerk`) there, and only there. A joint is passed at
the lower of its two segments' caps, or slower where the segments around it are too
short to reach that speed: grbl's planner does this with a backward and a forward pass
over its junction speeds; so does this, with the jerk-limited distance in closed form,
so that the passes are linear in the number of segments. Each segment is then one
time-optimal jerk-limited 1-D move (Ruckig) between its joint speeds, or a cruise at
its cap, and the law is kept as a table of constant-jerk phases, sampled vectorised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from ruckig import RuckigError

from orthoglide.config.limits import MAX_JOB_DURATION
from orthoglide.model.path import Arc, Path
from orthoglide.model.profile import PathLimits, monotonic, profile

#: the passes aim this far inside the closed-form distance, so that Ruckig's own
#: numerics always find the monotonic move
REACH_MARGIN = 1e-9


class TimeLawError(ValueError):
    """A path no time law is built for: one beyond the limits on input."""


@dataclass(frozen=True)
class TimeLaw:
    """s(t) as constant-jerk phases; `arrivals[i]` is when the tool reaches joint i,
    `starts[i]` when it leaves it along segment i (later by the joint's hold)."""

    phase_start: np.ndarray         # (K,) s
    phase_state: np.ndarray         # (K, 4): s, ds/dt, d2s/dt2 at the phase's start, and its jerk
    starts: np.ndarray              # (n,) s
    arrivals: np.ndarray            # (n + 1,) s
    unscaled_duration: float
    time_scale: float = 1.0         # > 1: the same law run that many times slower

    def scaled(self, time_scale: float) -> "TimeLaw":
        """The same law run `time_scale` times slower: s'(t) = s(t / time_scale)."""
        return TimeLaw(self.phase_start * time_scale, self.phase_state, self.starts * time_scale,
                       self.arrivals * time_scale, self.unscaled_duration, self.time_scale * time_scale)

    @property
    def duration(self) -> float:
        return self.unscaled_duration * self.time_scale

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, ds/dt, d2s/dt2) at times t (clamped to [0, duration])."""
        k = self.time_scale
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration) / k
        start = self.phase_start / k
        index = np.clip(np.searchsorted(start, t, side="right") - 1, 0, len(start) - 1)
        dt = t - start[index]
        s0, v0, a0, j = self.phase_state[index].T
        s = s0 + dt * (v0 + dt * (a0 / 2 + dt * j / 6))
        v = v0 + dt * (a0 + dt * j / 2)
        a = a0 + dt * j
        return s, v / k, a / (k * k)

    def time_at(self, s: np.ndarray) -> np.ndarray:
        """The instant the tool is at arc length s (at a stop, when it leaves): the inverse of
        `sample`'s s(t), by bisection in the constant-jerk phase that holds s."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, float(self.phase_state[-1, 0]))
        index = np.clip(np.searchsorted(self.phase_state[:, 0], s, side="right") - 1, 0, len(self.phase_start) - 1)
        s0, v0, a0, j = self.phase_state[index].T
        length = np.diff(np.r_[self.phase_start, self.phase_start[-1]])[index] / self.time_scale
        low, high = np.zeros(len(s)), length
        for _ in range(TIME_AT_BISECTIONS):
            dt = 0.5 * (low + high)
            short = s0 + dt * (v0 + dt * (a0 / 2 + dt * j / 6)) < s
            low, high = np.where(short, dt, low), np.where(short, high, dt)
        return (self.phase_start[index] / self.time_scale + high) * self.time_scale


TIME_AT_BISECTIONS = 64     # a phase of 8 h (a cruise) halved 64 times: 2e-15 s


def segment_caps(path: Path, feeds: np.ndarray, limits: PathLimits) -> np.ndarray:
    """Each segment's speed bound: its feed, and on arcs the sideways acceleration and jerk."""
    caps = np.array(feeds, dtype=float)
    for i, segment in enumerate(path.segments):
        if isinstance(segment, Arc):
            r = segment.min_radius
            caps[i] = min(caps[i], math.sqrt(limits.max_acceleration * r), (limits.max_jerk * r * r) ** (1 / 3))
    return caps


def speed_change_distance(v_low: float, v_high: float, limits: PathLimits) -> float:
    """The distance of the fastest jerk-limited change of speed between v_low and v_high,
    from and to zero acceleration (symmetric, so it is the mean speed times the time).

    Within it, a move between these speeds always exists; a slightly shorter one can exist
    too (a brief dip in speed first), so the passes built on it are safe, a little cautious.
    """
    a, j = limits.max_acceleration, limits.max_jerk
    change = v_high - v_low
    time = change / a + a / j if change >= a * a / j else 2.0 * math.sqrt(max(change, 0.0) / j)
    return 0.5 * (v_low + v_high) * time


def reachable_speed(v: float, length: float, limits: PathLimits) -> float:
    """The highest speed w >= v with speed_change_distance(v, w) <= length (closed form)."""
    a, j = limits.max_acceleration, limits.max_jerk
    if length <= 0.0:
        return v
    # the change stays below a^2/j (acceleration never saturates): with x = sqrt(w - v),
    # length = (2 v + x^2) x / sqrt(j), a cubic with one real root
    p, q = 2.0 * v, length * math.sqrt(j)
    root = math.sqrt(q * q / 4 + p ** 3 / 27)
    x = math.cbrt(q / 2 + root) + math.cbrt(q / 2 - root)
    for _ in range(2):                              # polish against the cancellation above
        x -= (x ** 3 + p * x - q) / (3 * x * x + p)
    change = x * x
    if change >= a * a / j:                          # saturated: a quadratic in the change
        b = v / a + a / (2 * j)
        change = a * (-b + math.sqrt(b * b - 2.0 * (v * a / j - length) / a))
    return v + max(change, 0.0)


@dataclass(frozen=True)
class SpeedBounds:
    """Where the joints need the tool slower than the path's own limits allow
    (`orthoglide.plan.joint_caps`): the path cut into pieces at `breaks` (every joint of the
    path among them), each with a speed cap and the path acceleration and jerk it may use,
    and a speed cap at each break (inf: none)."""

    breaks: np.ndarray              # (m + 1,) arc lengths
    caps: np.ndarray                # (m,) m/s
    acceleration: np.ndarray        # (m,) m/s^2
    jerk: np.ndarray                # (m,) m/s^3
    at_breaks: np.ndarray           # (m + 1,) m/s


def build_time_law(path: Path, limits: PathLimits, *, stops=None, feeds=None,
                   holds: dict[int, float] | None = None, bounds: SpeedBounds | None = None) -> TimeLaw:
    """The time law over `path`: at rest at both ends and at the joints `stops` (default:
    the corners), holding still `holds[i]` s at joint i, each segment within its cap
    (`feeds`, default the segments' feeds, bounded on arcs by `segment_caps`) and, with
    `bounds`, each piece of it within the joints' bounds too."""
    count = len(path.segments)
    stops = set(path.corners() if stops is None else stops) | {0, count}
    holds = holds or {}
    caps = segment_caps(path, [seg.feed for seg in path.segments] if feeds is None else feeds, limits)
    if bounds is None:
        breaks, joint_of, junction = path.breaks, np.arange(count + 1), np.full(count + 1, np.inf)
        piece_limits = [limits] * count
    else:
        breaks = bounds.breaks
        joint_of = np.searchsorted(breaks, path.breaks)
        if not np.array_equal(breaks[np.minimum(joint_of, len(breaks) - 1)], path.breaks):
            raise ValueError("the bounds' breaks must hold every joint of the path")
        segment_of = np.searchsorted(path.breaks, breaks[:-1], side="right") - 1
        caps = np.minimum(caps[segment_of], bounds.caps)
        piece_limits = [PathLimits(min(limits.max_acceleration, a), min(limits.max_jerk, j))
                        for a, j in zip(bounds.acceleration.tolist(), bounds.jerk.tolist())]
        junction = bounds.at_breaks
    pieces = len(breaks) - 1
    stops = {int(joint_of[joint]) for joint in stops}
    holds = {int(joint_of[joint]): hold for joint, hold in holds.items()}
    lengths = np.diff(breaks) * (1.0 - REACH_MARGIN)
    speed = np.empty(pieces + 1)
    speed[0] = speed[pieces] = 0.0
    speed[1:pieces] = np.minimum(np.minimum(caps[:-1], caps[1:]), junction[1:pieces])
    for joint in stops:
        speed[joint] = 0.0
    for i in range(pieces - 1, -1, -1):             # backward: every piece can brake to its exit speed
        if speed[i] > speed[i + 1]:
            speed[i] = min(speed[i], reachable_speed(speed[i + 1], lengths[i], piece_limits[i]))
    for i in range(pieces):                         # forward: every piece can reach its exit speed
        if speed[i + 1] > speed[i]:
            speed[i + 1] = min(speed[i + 1], reachable_speed(speed[i], lengths[i], piece_limits[i]))
    phase_start: list[float] = []
    phase_state: list[tuple[float, float, float, float]] = []
    starts, arrivals = np.empty(pieces), np.empty(pieces + 1)
    now = 0.0
    for i in range(pieces + 1):
        arrivals[i] = now
        if holds.get(i, 0.0) > 0.0:
            phase_start.append(now)
            phase_state.append((breaks[i], 0.0, 0.0, 0.0))
            now += holds[i]
        if i == pieces:
            break
        starts[i] = now
        now = _segment_phases(breaks, i, speed, caps[i], piece_limits[i], now, phase_start, phase_state)
    if not now <= MAX_JOB_DURATION:
        raise TimeLawError(f"the path takes {now:.6g} s at its feeds, more than MAX_JOB_DURATION, "
                           f"{MAX_JOB_DURATION:g} s (see the README's limits on input)")
    phase_start.append(now)                         # the end: at rest
    phase_state.append((path.length, 0.0, 0.0, 0.0))
    return TimeLaw(np.array(phase_start), np.array(phase_state), starts[joint_of[:-1]], arrivals[joint_of], now)


FLAT_SPEED = 1e-6      # m/s: a segment whose ends' speeds differ less is crossed at constant speed if need be


def _segment_phases(breaks: np.ndarray, i: int, speed: np.ndarray, cap: float, limits: PathLimits, now: float,
                    phase_start: list, phase_state: list) -> float:
    """Append piece i's phases (from time `now`); the time it ends. Where Ruckig finds no
    monotonic move (a numerical edge the passes leave), lowers speed[i + 1]; or, on a
    segment so short that the passes let its speed change by under `FLAT_SPEED` (the
    nanometre lines left between two blends of a fine polygon), crosses it at speed[i]
    and starts the next segment at that speed."""
    start, end = breaks[i], breaks[i + 1]
    if speed[i] == cap and speed[i + 1] == cap:
        phase_start.append(now)
        phase_state.append((start, cap, 0.0, 0.0))
        return now + (end - start) / cap
    while True:
        try:
            move = profile(start, end, speed[i], speed[i + 1], cap, limits)
        except RuckigError:
            move = None
        if move is not None and monotonic(move):
            break
        if speed[i] > 0.0 and abs(speed[i + 1] - speed[i]) < FLAT_SPEED:
            speed[i + 1] = speed[i]
            phase_start.append(now)
            phase_state.append((start, speed[i], 0.0, 0.0))
            return now + (end - start) / speed[i]
        if speed[i + 1] == 0.0:
            raise TimeLawError(f"the path from s = {start:.6g} m to {end:.6g} m: no jerk-limited move along it ends at rest")
        speed[i + 1] = 0.0 if speed[i + 1] < 1e-9 else 0.99 * speed[i + 1]
    phases = move.profiles[0][0]
    for duration, jerk, s, v, a in zip(phases.t, phases.j, phases.p, phases.v, phases.a):
        if duration > 0.0:
            phase_start.append(now)
            phase_state.append((s, v, a, jerk))
            now += duration
    return now
