"""Redundancy resolution: choosing the table position rho1(t) for a path on the work-piece.

Once rho1 is chosen at a path point, the sliders follow by inverse kinematics, so the
tool is exactly on the path whatever the strategy. For a fixed point r_c, moving rho1
with rho2, rho3 closed by inverse kinematics is exactly the self-motion along the
one-dimensional null space of J (the paper's rho_h = (I - J^+ J) z): the paper's
gradient projection and a search over rho1 explore the same set, and a global search
over rho1 finds the minimum that a local gradient descent may miss.

Strategies: `fixed` (table held), `least_norm` (rho' = J^+ r_c'), `optimal` (per-point
global minimum of the objective's cost, kappa by default, see `objective`) and `global`
(the whole rho1(t) under the table's velocity and acceleration limits, minimising the
worst and then the mean cost).
"""

from __future__ import annotations

from contextlib import closing
from dataclasses import dataclass

import numpy as np

from orthoglide.model import kinematics as kin
from orthoglide.config.job import Objective
from orthoglide.config.machine import Machine
from orthoglide.plan.forked import made_ahead
from orthoglide.plan.objective import KAPPA, closed_cost

GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0
WINDOW_KNOTS = 256          # `global`'s receding window: about 23 s of path on the shipped machine
OVERLAP_KNOTS = 96          # knots of each window that the next one plans again
COST_BLOCK = 16             # knots whose costs are evaluated together
MAX_ACCELERATION_BINS = 16  # `global`'s knots at most this many grid cells of acceleration apart (the moves per knot)
COST_DEPTH = 2              # `global`'s windows whose costs a child evaluates ahead of the one being solved
COST_DTYPE = np.float32     # `global`'s costs and totals: single precision halves the memory its passes go through
EDGE_BISECTIONS = 30        # a grid cell of 32 mm halved 30 times: 3e-11 m


def admissible_cost(machine: Machine, xy: np.ndarray, rho1: np.ndarray, objective: Objective = KAPPA, *,
                    with_table: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The objective's cost and the joints for table positions rho1 (broadcast against xy[..., 0]).

    +inf where not admissible: C out of reach, a joint outside its soft limits, or the pose
    closer than `singularity_margin` to either kind of singularity.
    """
    return closed_cost(objective, machine, xy, rho1, with_table=with_table)


def per_point_optimum(machine: Machine, xy: np.ndarray, objective: Objective = KAPPA, grid_points: int = 64,
                      iterations: int = 40) -> np.ndarray:
    """The table position of least cost for each path point (N,), NaN where none is admissible.

    A grid over the table's soft limits (its ends a hair inside, where the weighted
    cost is finite) finds every basin of the cost at once: golden-section search and
    Newton's method (`_basin_minima`) then refine each of the grid's local minima to 1e-10 m
    or better, all points and basins together.
    A minimum may also sit on an edge of the admissible set (a singularity margin, a
    slider's end: where 1/w and the weighted cost often have theirs): wherever
    admissibility changes between neighbouring grid points, bisection finds the edge and
    its cost competes too. What stays assumed is that no basin and no admissible piece
    holds no grid point (the grid step is 1/63 of the travel).
    """
    table = machine.joints[0]
    grid = np.linspace(table.soft_min, table.soft_max, grid_points)
    grid[[0, -1]] += np.array([1.0, -1.0]) * 1e-9 * (table.soft_max - table.soft_min)
    k, _ = admissible_cost(machine, xy[:, None, :], grid[None, :], objective)
    best_x = np.full(len(xy), np.nan)
    best_k = np.full(len(xy), np.inf)
    for end in (table.soft_min, table.soft_max):                       # the soft limits themselves compete as they are
        _keep_best(np.arange(len(xy)), np.full(len(xy), end),
                   admissible_cost(machine, xy, np.full(len(xy), end), objective)[0], best_x, best_k)
    padded = np.pad(k, ((0, 0), (1, 1)), constant_values=np.inf)
    point, cell = np.nonzero(np.isfinite(k) & (k <= padded[:, :-2]) & (k <= padded[:, 2:]))
    _keep_best(point, grid[cell], k[point, cell], best_x, best_k)
    step = grid[1] - grid[0]
    x, value = _basin_minima(_runs_cost(machine, xy[point], objective),
                             np.maximum(grid[cell] - step, table.soft_min), np.minimum(grid[cell] + step, table.soft_max),
                             iterations)
    _keep_best(point, x, value, best_x, best_k)
    point, cell = np.nonzero(np.isfinite(k[:, 1:]) != np.isfinite(k[:, :-1]))
    x, value = _edges(lambda x: admissible_cost(machine, xy[point], x, objective)[0], grid, np.isfinite(k[point, cell]),
                      cell, EDGE_BISECTIONS)
    _keep_best(point, x, value, best_x, best_k)
    return best_x


ANCHOR_EVERY = 32           # `path_optimum`'s full search: every 32nd point of a path


def path_optimum(machine: Machine, xy: np.ndarray, objective: Objective = KAPPA, anchor_every: int = ANCHOR_EVERY,
                 chunk: int = 16384) -> np.ndarray:
    """`per_point_optimum` along a path, whose consecutive points are close: the same optima, far faster.

    Every `anchor_every`-th point (and the last) gets the full global search, all of a
    chunk's anchors in one call (the search's cost is mostly per call, not per point).
    Between two anchors the optimum moves little, so each point in between is refined by
    Newton's method from the anchors' optima interpolated (first a third and two thirds
    into the gap along a line, then the others along the cubic through those four); where it converges to an
    interior minimum that is, at that point, no worse than either anchor's own optimum,
    that is the point's optimum (the basin of the global optimum at both ends). Wherever
    it does not converge, ends worse, or the minimum sits on an edge of the admissible set
    (a soft limit, a singularity margin), that point gets the full search too: a jump of
    the optimum to another basin between two anchors is one (a test, at every place in a
    gap). What stays assumed: no better basin appears and vanishes again between two
    anchors (32 points: 32 ms of path at the 1 ms cycle). Memory is bounded by `chunk`
    points at a time, whatever the path's length. A point's result depends only on its
    gap, between the anchors on either side: a run over a piece of a path that starts on an anchor and
    ends on one gives the whole run's results there, bit for bit.
    """
    count = len(xy)
    result = np.full(count, np.nan)
    for start in range(0, count, chunk):
        stop = min(count, start + chunk + 1)              # the next chunk's first point is an anchor here too
        result[start:stop] = _path_chunk(machine, xy[start:stop], objective, anchor_every)
    return result


def _path_chunk(machine: Machine, xy: np.ndarray, objective: Objective, every: int) -> np.ndarray:
    count = len(xy)
    anchors = np.unique(np.r_[np.arange(0, count, every), count - 1])
    best = np.full(count, np.nan)
    best[anchors] = per_point_optimum(machine, xy[anchors], objective)
    # a third and two thirds into each gap from the anchors' optima joined by a line, then the
    # rest of the gap from the cubic through its anchors and those two: within a few nanometres
    # of the optimum where the path is smooth, so that one Newton step ends there
    length = np.diff(anchors)
    long = np.flatnonzero(length >= 6)
    nodes = anchors[long][:, None] + np.round(length[long][:, None] * np.array([1 / 3, 2 / 3])).astype(int)
    if len(nodes):
        _refine(machine, xy, objective, anchors, best, nodes.ravel(), _line(anchors, best, nodes.ravel()))
    inner = np.setdiff1d(np.arange(count), np.r_[anchors, nodes.ravel()])
    if len(inner):
        guess = _line(anchors, best, inner)
        gap = np.searchsorted(anchors, inner) - 1
        node_of_gap = np.full(len(length), -1)
        node_of_gap[long] = np.arange(len(long))
        cubic = node_of_gap[gap] >= 0
        gap = gap[cubic]
        at = np.column_stack([anchors[gap], nodes[node_of_gap[gap]], anchors[gap + 1]])
        guess[cubic] = _lagrange(at, best[at], inner[cubic])
        _refine(machine, xy, objective, anchors, best, inner, guess)
    return best


def optimum_near(machine: Machine, xy: np.ndarray, start: np.ndarray, objective: Objective = KAPPA) -> np.ndarray:
    """The per-point optimum at points xy, each close to a point whose optimum is `start` (a
    stencil around a path's points): Newton's method from there, the full search wherever
    it does not converge to an interior minimum."""
    return _polished(machine, xy, start, objective)


def _polished(machine: Machine, at: np.ndarray, guess: np.ndarray, objective: Objective,
              rivals: np.ndarray | None = None) -> np.ndarray:
    """The optimum at points `at`: Newton's method from `guess` where it converges to an interior
    minimum (no worse, at each point, than its `rivals`' table positions (K, N), if given); the
    full search where it does not."""
    f = _runs_cost(machine, at, objective)
    found, cost, ok = _newton(f, guess)
    if rivals is not None:
        rival_cost = f(np.arange(len(at)), rivals.ravel()).reshape(rivals.shape)
        ok &= np.all(cost <= rival_cost * (1 + 1e-12), axis=0)
    if not ok.all():
        found[~ok] = per_point_optimum(machine, at[~ok], objective)
    return found


def _runs_cost(machine: Machine, at: np.ndarray, objective: Objective):
    """f(which, x): the cost of table positions x at points at[which], x holding one or more runs
    of len(which) (what `_newton` and `_basin_minima` evaluate, each run in one call)."""
    def f(which: np.ndarray, x: np.ndarray) -> np.ndarray:
        return admissible_cost(machine, np.tile(at[which], (len(x) // len(which), 1)), x, objective)[0]
    return f


def _line(anchors: np.ndarray, best: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The optima of the anchors on either side of each point joined by a line, at the point."""
    gap = np.searchsorted(anchors, points) - 1
    left, right = anchors[gap], anchors[gap + 1]
    return best[left] + (points - left) / (right - left) * (best[right] - best[left])


def _lagrange(at: np.ndarray, values: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The cubic through (at[i, j], values[i, j]), j = 0..3, at points[i]."""
    out = np.zeros(len(points))
    for j in range(4):
        weight = np.ones(len(points))
        for m in range(4):
            if m != j:
                weight *= (points - at[:, m]) / (at[:, j] - at[:, m])
        out += weight * values[:, j]
    return out


def _refine(machine: Machine, xy: np.ndarray, objective: Objective, anchors: np.ndarray, best: np.ndarray,
            points: np.ndarray, guess: np.ndarray) -> None:
    """best[points] from Newton's method started at `guess`, where it converges to an interior
    minimum no worse, at that point, than either anchor's own optimum (the basin of the global
    optimum at both ends); the full search where it does not."""
    gap = np.searchsorted(anchors, points) - 1
    best[points] = _polished(machine, xy[points], guess, objective,
                             np.stack([best[anchors[gap]], best[anchors[gap + 1]]]))


NEWTON_STEP = 1e-5          # m: the finite-difference step of the Newton refinement
NEWTON_ITERATIONS = 4       # at most: from the anchors' interpolation two steps usually converge
NEWTON_CONVERGED = 1e-8     # m: a step this small ends the refinement (it lands within about 1e-12 m)


def _newton(f, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Newton's method on the cost of each point from x, by central differences; (x, cost, converged).

    `f(which, x)` is the cost at points `which` of one or more runs of table positions. A
    point is converged once a step is below `NEWTON_CONVERGED`, every step before it finite and the
    curvature positive (a minimum, not an edge: the cost finite on both sides), and its
    cost no higher than where it started; only the points still moving are evaluated
    again, the three positions of a step in one call. The cost returned is the one before
    that last step (of under 1e-8 m): at most the cost where the step lands plus a term
    of second order in the step, negligible against the 1e-12 the callers compare to.
    """
    h = NEWTON_STEP
    x = x.copy()
    cost = np.full(len(x), np.inf)
    start = np.full(len(x), np.inf)
    converged = np.zeros(len(x), dtype=bool)
    active = np.flatnonzero(np.isfinite(x))
    for iteration in range(NEWTON_ITERATIONS):
        if len(active) == 0:
            break
        here = x[active]
        centre, plus, minus = np.split(f(active, np.concatenate([here, here + h, here - h])), 3)
        if iteration == 0:
            start[active] = centre
        with np.errstate(invalid="ignore", divide="ignore"):        # inf beside an edge: not converged
            curvature = plus - 2 * centre + minus
            step = np.where(curvature > 0, -h * (plus - minus) / (2 * curvature), np.inf)
        moving = (np.isfinite(step) & np.isfinite(centre) & np.isfinite(plus) & np.isfinite(minus)
                  & (np.abs(step) < 1e-2))
        x[active[moving]] += step[moving]
        done = moving & (np.abs(step) < NEWTON_CONVERGED) & (centre <= start[active])
        converged[active[done]] = True
        cost[active[done]] = centre[done]
        active = active[moving & ~done]
    return x, cost, converged


GOLDEN_BEFORE_NEWTON = 12  # golden steps that bring a bracket of two grid cells (64 mm) to 0.2 mm


def _basin_minima(f, low: np.ndarray, high: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """The minimum in each bracket as `iterations` golden-section steps find it, in far fewer calls
    of `f(which, x)` (the cost at brackets `which`; a call costs mostly its own overhead here,
    a few hundred points): golden steps until the brackets are small, then Newton's method from
    each one's best point, which converges in two or three steps where the cost is smooth; the
    brackets where it does not (an edge of the admissible set nearby, a step out of the
    bracket) go on by golden section to the end. A converged Newton point inside the bracket
    and no worse than its best point is the minimum golden section closes in on, found to
    1e-10 m and better."""
    every = np.arange(len(low))
    if len(every) == 0:
        return low.copy(), np.full(0, np.inf)
    x, value, low, high = _golden(lambda x: f(every, x), low, high, GOLDEN_BEFORE_NEWTON)
    found, cost, ok = _newton(f, x)
    ok &= (cost <= value) & (found >= low) & (found <= high)
    x[ok], value[ok] = found[ok], cost[ok]
    rest = np.flatnonzero(~ok)
    if len(rest) and iterations > GOLDEN_BEFORE_NEWTON:
        more, more_value, _, _ = _golden(lambda x: f(rest, x), low[rest], high[rest], iterations - GOLDEN_BEFORE_NEWTON)
        better = more_value < value[rest]
        x[rest[better]], value[rest[better]] = more[better], more_value[better]
    return x, value


def _golden(f, low: np.ndarray, high: np.ndarray, iterations: int) -> tuple[np.ndarray, ...]:
    """Golden-section search of each bracket [low, high] at once; the best point seen in each,
    its cost, and the brackets left."""
    best_x, best_f = low.copy(), np.full(len(low), np.inf)

    def evaluate(x: np.ndarray) -> np.ndarray:
        value = f(x)
        better = value < best_f
        best_x[better], best_f[better] = x[better], value[better]
        return value

    x1 = high - GOLDEN * (high - low)
    x2 = low + GOLDEN * (high - low)
    f1, f2 = evaluate(x1), evaluate(x2)
    for _ in range(iterations):
        left = f1 <= f2            # the minimum is in [low, x2]
        high = np.where(left, x2, high)
        low = np.where(left, low, x1)
        x_new = np.where(left, high - GOLDEN * (high - low), low + GOLDEN * (high - low))
        f_new = evaluate(x_new)
        x1, x2, f1, f2 = (np.where(left, x_new, x2), np.where(left, x1, x_new),
                          np.where(left, f_new, f2), np.where(left, f1, f_new))
    return best_x, best_f, low, high


def _edges(f, grid: np.ndarray, left_admissible: np.ndarray, cell: np.ndarray,
           iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Bisect each change of admissibility between grid[cell] and grid[cell + 1]; its admissible end."""
    inside = np.where(left_admissible, grid[cell], grid[cell + 1])
    outside = np.where(left_admissible, grid[cell + 1], grid[cell])
    for _ in range(iterations):
        middle = 0.5 * (inside + outside)
        ok = np.isfinite(f(middle))
        inside, outside = np.where(ok, middle, inside), np.where(ok, outside, middle)
    return inside, f(inside)


def _keep_best(point: np.ndarray, x: np.ndarray, value: np.ndarray, best_x: np.ndarray, best_k: np.ndarray) -> None:
    """best_x[p], best_k[p] = the candidate (x, value) of least value among those of point p, if better."""
    if len(point) == 0:
        return
    order = np.lexsort((value, point))                       # per point, its best candidate first
    first = order[np.r_[True, point[order][1:] != point[order][:-1]]]
    better = value[first] < best_k[point[first]]
    best_x[point[first][better]] = x[first][better]
    best_k[point[first][better]] = value[first][better]


LEAST_NORM_BLOCK = 4096       # steps of the least-norm integration whose path points are evaluated together


def least_norm(machine: Machine, path_point, path_tangent, s: np.ndarray, rho1_start: float,
               step: float = 1e-3) -> np.ndarray:
    """rho1 at arc lengths s (sorted, s[-1] the path's end) integrating d rho/ds = J^+ dr_c/ds from rho1_start."""
    return hermite(*least_norm_nodes(machine, path_point, path_tangent, float(s[-1]), rho1_start, step), s)


def least_norm_nodes(machine: Machine, path_point, path_tangent, length: float, rho1_start: float,
                     step: float = 1e-3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(nodes, rho1, d rho1/ds) integrating d rho/ds = J^+ dr_c/ds from rho1_start over [0, length].

    Classical RK4 on a uniform grid in s (the least-norm motion depends on the path,
    not on the time law); `hermite` interpolates it with the exact slopes. The nodes
    are sized by the path's length (one per `step`), not by the job's cycles.
    """
    geometry = machine.geometry
    steps = max(1, int(np.ceil(length / step)))
    h = length / steps
    rate = kin.least_norm_table_rate
    values = np.empty(steps + 1)
    slopes = np.empty(steps + 1)
    y = rho1_start
    first = path_point(np.zeros(1))[0].tolist(), path_tangent(np.zeros(1))[0].tolist()
    k1 = rate(geometry, first[0], y, first[1])
    values[0], slopes[0] = y, k1
    i = 0
    try:
        # the path at the nodes and midpoints of a block of steps, evaluated at once (a block
        # at a time: Python floats for a whole long job would take gigabytes); only rho1 is sequential
        for block in range(0, steps, LEAST_NORM_BLOCK):
            count = min(LEAST_NORM_BLOCK, steps - block)
            half = h * (2 * block + np.arange(2 * count + 1)) / 2
            points, tangents = path_point(half).tolist(), path_tangent(half).tolist()
            for j in range(count):
                i = block + j
                mid, end = 2 * j + 1, 2 * j + 2
                k2 = rate(geometry, points[mid], y + h / 2 * k1, tangents[mid])
                k3 = rate(geometry, points[mid], y + h / 2 * k2, tangents[mid])
                k4 = rate(geometry, points[end], y + h * k3, tangents[end])
                y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                k1 = rate(geometry, points[end], y, tangents[end])
                values[i + 1], slopes[i + 1] = y, k1
    except (ValueError, ZeroDivisionError):      # the links cannot reach: no motion from here on
        values[i + 1:], slopes[i + 1:] = np.nan, np.nan
    return np.linspace(0.0, length, steps + 1), values, slopes


def hermite(nodes: np.ndarray, values: np.ndarray, slopes: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation on sorted nodes."""
    i = np.clip(np.searchsorted(nodes, x, side="right") - 1, 0, len(nodes) - 2)
    h = nodes[i + 1] - nodes[i]
    u = (x - nodes[i]) / h
    h00 = (1 + 2 * u) * (1 - u) ** 2
    h10 = u * (1 - u) ** 2
    h01 = u * u * (3 - 2 * u)
    h11 = u * u * (u - 1)
    return h00 * values[i] + h10 * h * slopes[i] + h01 * values[i + 1] + h11 * h * slopes[i + 1]


@dataclass(frozen=True)
class BSpline:
    """A uniform cubic B-spline: rho1(t) with control points c_{-1} .. c_{M+1}.

    Its velocity lies within max|dc|/dt and its acceleration within max|d2c|/dt^2
    (the convex-hull property of the derivative splines), which is how `global`
    enforces the table's limits exactly on the continuous curve.
    """

    control: np.ndarray
    interval: float

    def __call__(self, t: np.ndarray) -> np.ndarray:
        spans = len(self.control) - 3
        x = np.clip(np.asarray(t) / self.interval, 0.0, spans)
        k = np.minimum(np.floor(x).astype(int), spans - 1)
        u = x - k
        c = self.control
        b0 = (1 - u) ** 3 / 6
        b1 = (3 * u ** 3 - 6 * u ** 2 + 4) / 6
        b2 = (-3 * u ** 3 + 3 * u ** 2 + 3 * u + 1) / 6
        b3 = u ** 3 / 6
        return b0 * c[k] + b1 * c[k + 1] + b2 * c[k + 2] + b3 * c[k + 3]


def global_schedule(machine: Machine, xy_at, duration: float, rho1_start: float, objective: Objective = KAPPA,
                    grid_cells: int = 400, acceleration_bins: int = 8, window: int = WINDOW_KNOTS,
                    overlap: int = OVERLAP_KNOTS) -> BSpline:
    """Dynamic programming over the B-spline's control points on a grid of table positions.

    The state at knot k is (c_k, c_k - c_{k-1}); a transition picks c_{k+1}. The curve's
    value at knot k is (c_{k-1} + 4 c_k + c_{k+1}) / 6, so each transition knows the exact
    pose of the curve at that knot and its kappa. Bounds on the first and second
    differences of c give the velocity and acceleration limits. Two passes: the first
    minimises the worst kappa over the knots, the second the sum of kappa among the
    schedules that reach that worst value. Start and end are at rest.

    The grid has `grid_cells` cells over the table's travel; the knot interval is chosen
    so that the acceleration limit spans `acceleration_bins` cells per knot, or more where
    the table's jerk needs them: the curve's jerk on a span is the third difference of c
    over dt^3, at most 2 a_max / dt, so knots at least 2 a_max / j_max apart keep it within
    the limit (up to `MAX_ACCELERATION_BINS` cells of acceleration per knot; beyond, the
    setpoint stage's slow-down keeps it). The curve's values at a knot lie on a grid six
    times finer (c_k plus a sixth of the second difference), so the costs are evaluated
    there, once for all the transitions that share a value, and kept in single precision
    (kappa to 1e-7 of itself).

    A job of more than `window` knots is solved in receding windows of `window` knots:
    each window starts from the state the previous one committed, ends free (the last at
    rest), and commits its first `window - overlap` knots; the worst cost committed so
    far is the bar below which a later window minimises the sum. Where a window can keep
    under that bar, its own worst cannot raise the job's, so its first pass is skipped.
    Memory is bounded by the window, whatever the job's length.
    """
    table = machine.joints[0]
    grid_step = (table.soft_max - table.soft_min) / grid_cells
    spacing = np.sqrt(acceleration_bins * grid_step / table.max_acceleration)
    for_jerk = min(2.0 * table.max_acceleration / table.max_jerk,
                   np.sqrt(MAX_ACCELERATION_BINS * grid_step / table.max_acceleration))
    knots = max(2, int(np.ceil(duration / spacing)) if for_jerk <= spacing else int(duration / for_jerk))
    dt = duration / knots
    a = int(np.floor(table.max_acceleration * dt * dt / grid_step + 1e-9))   # acceleration bins
    w = int(np.floor(table.max_velocity * dt / grid_step + 1e-9))             # velocity bins
    below = int(np.floor((rho1_start - table.soft_min) / grid_step + 1e-9))
    above = int(np.floor((table.soft_max - rho1_start) / grid_step + 1e-9))
    grid = rho1_start + grid_step * np.arange(-below, above + 1)
    lattice = _Lattice(len(grid), w, a)
    fine = rho1_start + grid_step * np.arange(-6 * below - a, 6 * above + a + 1) / 6   # (i, e) at 6 i + e + a

    def fine_costs(first: int, last: int) -> np.ndarray:
        """The cost at knots first..last of every value on the fine grid: (last - first + 1, len(fine))."""
        cost = np.empty((max(0, last - first + 1), len(fine)), dtype=COST_DTYPE)
        for k in range(first, last + 1, COST_BLOCK):    # the kinematics' temporaries a few knots at a time
            xy = xy_at(dt * np.arange(k, min(k + COST_BLOCK, last + 1)))
            cost[k - first:k - first + len(xy)] = admissible_cost(machine, xy[:, None, :], fine[None, :], objective)[0]
        return cost

    commit = max(1, window - overlap)
    spans = [(first, min(knots, first + window)) for first in range(1, knots, commit)]
    spans = spans[:next(j for j, (_, last) in enumerate(spans) if last == knots) + 1]

    def new_costs():
        """Each window's costs at the knots the window before did not have (the first's from knot 0)."""
        done = -1
        for _, last in spans:
            yield fine_costs(done + 1, last)
            done = last

    indices = [below, below]                             # c_{-1}, c_0
    state, worst = (below, 0), -np.inf                   # c_1 = start, d_1 = 0
    costs, costs_first = fine_costs(0, -1), 0
    with closing(made_ahead(new_costs, COST_DEPTH, name="costs", child=None if len(spans) > 1 else False)) as blocks:
        for (first, last), block in zip(spans, blocks):
            costs = np.concatenate([costs[first - 1 - costs_first:], block])   # knots first - 1 .. last
            costs_first = first - 1
            worst, states = lattice.window(costs, first, state, worst, at_rest=last == knots)
            if last == knots:
                indices += [i for i, _ in states] + [states[-1][0]]          # c_first .. c_M, c_{M+1} = c_M
            else:
                indices += [i for i, _ in states[:commit]]                   # c_first .. c_{first + commit - 1}
                state = states[commit]
    return BSpline(grid[np.array(indices)], dt)


class _Lattice:
    """`global_schedule`'s dynamic programming over the states (i, d) of a window's knots.

    A knot's totals are kept transposed and padded with +inf, T[d + w + a, i + w], so that
    a transition's predecessors and costs are strided views of the knot's totals and costs
    (no gathers): one ufunc over (e, d, i) and one reduction over e per knot. No back
    pointers are stored: the walk back recomputes a knot's few candidates from the totals,
    which are kept, and takes the first that gives the total (the smallest e, as a loop
    over e ascending that keeps strict improvements would).
    """

    def __init__(self, n: int, w: int, a: int):
        self.n, self.w, self.a = n, w, a
        self.width, self.moves = 2 * w + 1, 2 * a + 1
        self.rows, self.columns = 2 * w + 2 * a + 1, n + 2 * w              # a knot's padded totals
        self.fine = np.arange(self.moves)[:, None] + 6 * np.arange(n)[None, :]   # (e + a, i) on the fine grid
        self._totals = np.empty((0, self.rows, self.columns), dtype=COST_DTYPE)  # kept from one solve to the next

    def window(self, fine_costs: np.ndarray, first: int, state: tuple[int, int], committed_worst: float,
               at_rest: bool) -> tuple[float, list[tuple[int, int]]]:
        """The worst cost so far and the states (i_k, d_k), k = first..last, of a window from
        `state`, whose costs at knots first - 1 .. last on the fine grid are `fine_costs`."""
        w, n = self.w, self.n
        cost = np.full((len(fine_costs), self.moves, self.columns), np.inf, dtype=COST_DTYPE)
        cost[:, :, w:w + n] = fine_costs[:, self.fine]                   # cost[k, e + a, i + w]
        if np.isfinite(committed_worst):
            total, states = self.solve(cost, first, state, np.add, committed_worst, at_rest)
            if np.isfinite(total):
                return committed_worst, states
        worst, _ = self.solve(cost, first, state, np.maximum, np.inf, at_rest)    # above the bar, if any
        if not np.isfinite(worst):
            raise ValueError("no table schedule within the table's limits keeps every pose admissible")
        _, states = self.solve(cost, first, state, np.add, worst, at_rest)
        return worst, states

    def solve(self, cost: np.ndarray, first: int, state: tuple[int, int], combine, allowed: float,
              at_rest: bool) -> tuple[float, list[tuple[int, int]]]:
        """Forward from `state` (i_first, d_first), over the costs no greater than `allowed`,
        `combine`d (np.maximum: the worst; np.add: the sum), at rest at the end if `at_rest`;
        the best total and the states (i_k, d_k) from the window's first knot to its last (none
        where no schedule keeps under `allowed`)."""
        n, w, a, width, moves, rows, columns = self.n, self.w, self.a, self.width, self.moves, self.rows, self.columns
        c = np.where(cost <= allowed, cost, np.inf)      # c[j]: knot first - 1 + j
        if len(self._totals) < len(c) - 1:               # every solve writes the insides of its knots' totals but the first's
            self._totals = np.full((len(c) - 1, rows, columns), np.inf, dtype=COST_DTYPE)
        totals = self._totals[:len(c) - 1]               # knots first .. last
        totals[0] = np.inf
        i0, d0 = state
        totals[0, d0 + w + a, i0 + w] = c[0, a, i0 + w] if first == 1 else (0.0 if combine is np.add else -np.inf)
        item = c.itemsize
        # the transition to (i, d) from (i - d, d - e): T[d - e + w + a, i - d + w] and cost[e + a, i - d + w]
        before = np.lib.stride_tricks.as_strided(
            totals.reshape(-1)[2 * a * columns + 2 * w:], (len(totals), moves, width, n),
            (rows * columns * item, -columns * item, (columns - 1) * item, item))
        costs = np.lib.stride_tricks.as_strided(c.reshape(-1)[2 * w:], (len(c), moves, width, n),
                                                (moves * columns * item, columns * item, -item, item))
        # the positions i whose cost at a knot is finite for some e: below and above them, no
        # transition leaves, so only the targets within w of a band of finite sources are worked out
        finite = np.isfinite(c[:, :, w:w + n]).any(axis=1)
        finite_low = np.argmax(finite, axis=1).tolist()
        finite_high = (n - np.argmax(finite[:, ::-1], axis=1)).tolist()
        candidates = np.empty(moves * width * n, dtype=COST_DTYPE)
        least = np.empty(width * n, dtype=COST_DTYPE)    # a reduction into a contiguous array is 3x faster
        low, high = i0, i0 + 1                           # the finite totals of knot k lie within low .. high - 1
        for k in range(len(totals) - 1):                 # choose c_{k+1}: the cost at knot k
            low, high = max(low, finite_low[k + 1]), min(high, finite_high[k + 1])      # the sources
            inside = totals[k + 1, a:a + width, w:w + n]
            inside.fill(np.inf)
            if low >= high:                              # nothing finite goes on from here
                low = high = 0
                continue
            low, high = max(low - w, 0), min(high + w, n)                               # the targets
            band = high - low
            into = candidates[:moves * width * band].reshape(moves, width, band)
            combine(before[k, :, :, low:high], costs[k + 1, :, :, low:high], out=into)
            inside[:, low:high] = np.minimum.reduce(into, axis=0, out=least[:width * band].reshape(width, band))
        if at_rest:                # the last transitions come to rest: d_M = d_{M+1} = 0, the cost at knot M with e = 0
            final = combine(totals[-1, w + a, w:w + n], c[-1, a, w:w + n])
            i, d = int(np.argmin(final)), 0
            best = final[i]
        else:                      # a free end: the next window goes on from it
            free = totals[-1, a:a + width, w:w + n].T                    # (i, d + w)
            i, d = np.unravel_index(int(np.argmin(free)), free.shape)
            i, d = int(i), int(d) - w
            best = free[i, d + w]
        if not np.isfinite(best):
            return float(best), []
        e = np.arange(-a, a + 1)
        states = [(i, d)]
        for k in range(len(totals) - 1, 0, -1):          # walk back from (i_k, d_k)
            r = i - d
            candidate = combine(totals[k - 1, d - e + w + a, r + w], c[k, :, r + w])
            step = int(e[np.argmax(candidate == totals[k, d + w + a, i + w])])
            i, d = r, d - step
            states.append((i, d))
        return float(best), states[::-1]
