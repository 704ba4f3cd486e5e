"""The path-time rate: feed hold, resume and override as ramps of how fast the validated stream is run.

The validated stream is a function of path time tau (in rows of the stream, one row per
cycle at the rate 1). The servo advances tau by the rate r each cycle and sends the
stream at tau, interpolated between the two neighbouring rows (`PathTime`). A hold ramps
r from its value to 0, resume back to the override, an override to its new value; each
ramp is one shape fixed before the job (`RateRamp`, a table of a unit ramp, scaled), so
the loop only indexes a table.

Why the axes keep their limits. With p(t) = s(tau(t)) and tau' = r, the chain rule gives

    v = r s',   a = r^2 s'' + r' s',   j = r^3 s''' + 3 r r' s'' + r'' s'.

With V, A, J an axis's peak |s'|, |s''|, |s'''| in the stream (measured on the encoded
targets, what is sent), and r within [0, R] during a ramp (R the override ceiling),
every axis stays within its limits v_m, a_m, j_m if (a sufficient condition: each term at its own peak)

    R V <= v_m,   R^2 A + D V <= a_m,   R^3 J + 3 R D A + E V <= j_m,

D and E the ramp's largest |r'| and |r''|. The stream is generated at (1 - reserve) of
the joints' acceleration and jerk limits (`motion.rate_reserve`); an override may use
half of the reserve (the ceiling R at which R^2 A and R^3 J reach 1 - reserve/2 of the
limits, at least 1, at most `motion.max_override`), and D and E take what is left at R
(`rate_limits`). Ruckig's synchronised profiles use the full jerk they are given, so the
jerk sets the ceiling: (1 - reserve/2)/(1 - reserve) cubed-rooted, 104 % at the default
reserve 0.2, 120 % at 0.6. Interpolation: the cubic Hermite between rows is exact for the
stream's cubic pieces and adds a little jerk where a phase changes between rows
(`INTERPOLATION_JERK`, measured, kept out of the jerk margin).

The interpolation is done in drive counts, on the validated targets and the stream's
velocity converted to counts: at the rate 1 every target sent is exactly a validated
one, and at any other rate the sent targets are checked by the same validation in the
tests (`held_stream`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from orthoglide.config.machine import Machine
from orthoglide.model.differences import peaks
from orthoglide.stream.setpoints import SetpointError, Setpoints
from orthoglide.stream.validate import check_limits, count_quantum, decode, path_deviation

#: What the cubic Hermite between rows adds to the finite-difference jerk of the sent
#: targets, as a share of r J: its acceleration steps a little at the rows where a
#: constant-jerk phase of the stream changes between them. Measured on the paper job at
#: constant rates 0.2 .. 1.2 (held streams, unrounded): at most 0.02 r J; kept at 2.5 times that.
INTERPOLATION_JERK = 0.05


@dataclass(frozen=True)
class RateLimits:
    """What a ramp of the rate may do on this stream."""

    safe_override: float     # the largest steady rate at which the stream keeps every limit
    ceiling: float           # the largest rate a ramp may reach: min(max_override, steady within the reserve)
    slope: float             # 1/s, largest |r'|
    curvature: float         # 1/s^2, largest |r''|
    limiting: str            # which axis and limit set the safe override, in words


def stream_peaks(position: np.ndarray, cycle_time: float) -> np.ndarray:
    """(3, axes) peak |velocity|, |acceleration|, |jerk| of the stream's positions (before rounding to
    counts: the validation allows the rounding its counts on every sent stream), by the loop's estimator."""
    return peaks(position, cycle_time)


def rate_limits(stream_peak: np.ndarray, machine: Machine) -> RateLimits:
    """The override ceiling and the ramps' r', r'' bounds from the stream's peaks (see the module's docstring)."""
    limits = machine.limits
    names = [j.name for j in machine.joints]
    with np.errstate(divide="ignore"):
        use = stream_peak / limits
        steady = np.stack([1.0 / use[0], use[1] ** -0.5, use[2] ** (-1.0 / 3.0)])      # per order and axis
    order, axis = np.unravel_index(int(np.argmin(steady)), steady.shape)
    safe = float(steady[order, axis])
    # an override may use half the reserve, the ramps keep the other half; the stream at 100 %
    # uses at most `keep` of the acceleration and jerk, so this is at least 1
    half = 1.0 - machine.motion.rate_reserve / 2
    within = float(min(np.min(steady[0]), np.min(steady[1]) * math.sqrt(half), np.min(steady[2]) * half ** (1 / 3)))
    ceiling = max(1.0, min(machine.motion.max_override, within))
    velocity, acceleration, jerk = np.maximum(stream_peak, 1e-300)
    a_margin = np.min((limits[1] - ceiling ** 2 * acceleration) / velocity)
    best = None
    for share in np.linspace(0.02, 0.98, 49):     # split the margins between r' and r'' for the shortest ramp
        slope = share * a_margin
        curvature = np.min((limits[2] - ceiling ** 3 * jerk - INTERPOLATION_JERK * ceiling * jerk
                            - 3 * ceiling * slope * acceleration) / velocity)
        if curvature <= 0:
            continue
        duration = ramp_duration(ceiling, slope, curvature)
        if best is None or duration < best[0]:
            best = (duration, slope, curvature)
    if best is None:
        raise ValueError("the stream leaves no jerk margin for a ramp of the rate; raise motion.rate_reserve")
    what = ("velocity", "acceleration", "jerk")[order]
    return RateLimits(safe, ceiling, float(best[1]), float(best[2]), f"{names[axis]} {what}")


def ramp_duration(height: float, slope: float, curvature: float) -> float:
    """Duration of the fastest ramp of `height` with |r'| <= slope and |r''| <= curvature."""
    if height >= slope ** 2 / curvature:
        return height / slope + slope / curvature
    return 2.0 * math.sqrt(height / curvature)


def unit_ramp(limits: RateLimits, cycle_time: float) -> np.ndarray:
    """The ramp's shape: u at every cycle from 0 to 1 (last), for a ramp of height `ceiling`.

    r'' is +E, 0, -E (an S-curve of the rate): r' is continuous, so the axes'
    acceleration is; r'' steps, so their jerk does, within the bound.
    """
    height, slope, curvature = limits.ceiling, limits.slope, limits.curvature
    if height >= slope ** 2 / curvature:
        rise, cruise = slope / curvature, height / slope - slope / curvature
    else:
        rise, cruise = math.sqrt(height / curvature), 0.0
    peak = curvature * rise
    total = 2 * rise + cruise
    t = np.minimum(np.arange(int(math.ceil(total / cycle_time - 1e-9)) + 1) * cycle_time, total)
    r = np.where(t < rise, curvature * t ** 2 / 2,
                 np.where(t < rise + cruise, curvature * rise ** 2 / 2 + peak * (t - rise),
                          height - curvature * (total - t) ** 2 / 2))
    u = r / height
    u[-1] = 1.0
    return u


class Rate:
    """The rate, cycle by cycle: ramps from where it is to each commanded value with the one shape.

    A value commanded while a ramp runs is taken when that ramp ends (r' must come back
    to 0 before a new ramp starts, or the axes' acceleration would step). Floats only:
    the servo calls `step` every cycle.
    """

    def __init__(self, shape: np.ndarray, ceiling: float):
        self.shape = shape
        self.last = len(shape) - 1
        self.ceiling = ceiling
        self.value = 1.0
        self._from = self._to = 1.0
        self._k = self.last
        self._pending: float | None = None

    def command(self, value: float) -> float:
        """Ramp to `value` (clamped to 0..ceiling); the value it will reach."""
        value = min(max(float(value), 0.0), self.ceiling)
        if self._k < self.last:
            self._pending = value
        else:
            self._start(value)
        return value

    def _start(self, value: float) -> None:
        self._pending = None
        if value != self.value:
            self._from, self._to, self._k = self.value, value, 0

    def rest(self) -> None:
        """The rate 0 at once, without a ramp: only where the stream itself stands still (a pause's row)."""
        self.value = self._from = self._to = 0.0
        self._k = self.last
        self._pending = None

    @property
    def ramping(self) -> bool:
        return self._k < self.last or self._pending is not None

    @property
    def target(self) -> float:
        return self._pending if self._pending is not None else self._to

    def step(self) -> float:
        """The rate of this cycle."""
        if self._k < self.last:
            self._k += 1
            self.value = self._from + (self._to - self._from) * (self.shape[self._k] * 1.0)
        elif self._pending is not None:
            self._start(self._pending)
            return self.step()
        return self.value


class PathTime:
    """The validated targets as a function of path time: cubic Hermite in counts between rows.

    Per row, the cubic's coefficients are prepared before the job; `at` is one dot
    product and a rounding into arrays the caller owns. At a whole tau it returns the
    row's validated counts exactly.
    """

    def __init__(self, counts: np.ndarray, velocity: np.ndarray, machine: Machine):
        """counts: (M, axes) the validated targets; velocity: (M, axes) m/s of the stream at those rows."""
        counts = np.asarray(counts, float)
        per_row = (velocity * machine.motion.cycle_time
                   * np.array([d.counts_per_meter * d.sign for d in machine.drives]))   # counts per row
        p0, p1 = counts[:-1], counts[1:]
        m0, m1 = per_row[:-1], per_row[1:]
        coefficients = np.stack([p0, m0, 3 * (p1 - p0) - 2 * m0 - m1, 2 * (p0 - p1) + m0 + m1], axis=1)
        last = np.zeros((1, 4, counts.shape[1]))
        last[0, 0] = counts[-1]
        self.coefficients = np.concatenate([coefficients, last])       # (M, 4, axes): the last row is constant
        self.end = float(len(counts) - 1)
        self._powers = np.ones(4)
        self._values = np.zeros(counts.shape[1])

    def at(self, tau: float, out: np.ndarray) -> None:
        """The targets (counts) at path time `tau` (rows, 0..end) into `out`."""
        row = int(tau)
        u = tau - row
        powers = self._powers
        powers[1] = u
        powers[2] = u * u
        powers[3] = u * u * u
        np.dot(powers, self.coefficients[row], out=self._values)
        np.rint(self._values, out=self._values)
        out[:] = self._values

    def sample(self, tau: np.ndarray) -> np.ndarray:
        """The targets at every tau at once (offline: the tests' and `check`'s held streams)."""
        tau = np.asarray(tau, float)
        row = np.minimum(tau.astype(np.int64), len(self.coefficients) - 1)
        u = tau - row
        powers = np.stack([np.ones_like(u), u, u * u, u * u * u], axis=1)
        return np.rint(np.einsum("nk,nka->na", powers, self.coefficients[row])).astype(np.int32)


def path_times(rate: Rate, commands: dict[int, float], end: float, cycles: int) -> tuple[np.ndarray, np.ndarray]:
    """(tau, rate) at each of `cycles` cycles, `commands` {cycle: rate} acted on at their cycles, as the servo does.

    Cycle k sends the stream at tau_k and advances tau by the rate of that cycle; tau
    stops at `end` (the stream's last row, at rest).
    """
    taus, rates = np.empty(cycles), np.empty(cycles)
    tau = 0.0
    for cycle in range(cycles):
        if cycle in commands:
            rate.command(commands[cycle])
        taus[cycle] = tau
        rates[cycle] = rate.step()
        tau = min(tau + rates[cycle], end)
    return taus, rates


def validate_sent(counts: np.ndarray, tau: np.ndarray, stream: Setpoints, machine: Machine) -> float:
    """Check targets sent at path times `tau` as `validate` checks a job; the largest path deviation (m).

    Every target inside the travel, every finite difference inside its limit with the
    allowance for whole counts, and the tool within `path_tolerance` of the plan at the
    same path time (the plan's cycles, linearly between them). `SetpointError` at the first fault.
    """
    dt = stream.cycle_time
    names = [j.name for j in machine.joints]

    def refuse(what: str, cycle: int, axis: int | None, value: float, limit: str) -> None:
        where = f"cycle {cycle}, tau {tau[min(cycle, len(tau) - 1)]:.3f}" + (f", {names[axis]}" if axis is not None else "")
        raise SetpointError(f"sent targets refused at {where}: {what} {value:.6g} {limit}")

    sent = decode(machine, counts)
    check_limits(sent, count_quantum(machine), machine, dt, refuse, "encoded ")
    plan = stream.plan
    on_path = tau >= stream.path_start
    along = tau[on_path] - stream.path_start
    planned = np.column_stack([np.interp(along, np.arange(len(plan.xy)), plan.xy[:, i]) for i in range(2)])
    deviation = path_deviation(machine, sent[on_path], planned, plan.assembly)
    if len(deviation) and not deviation.max() <= machine.motion.path_tolerance:
        cycle = int(np.flatnonzero(on_path)[np.argmax(np.where(np.isfinite(deviation), deviation, np.inf))])
        refuse("path deviation", cycle, None, float(deviation.max()) * 1e6,
               f"um exceeds path_tolerance {machine.motion.path_tolerance * 1e6:g} um")
    return float(deviation.max()) if len(deviation) else 0.0
