"""The joints' own limits along the path, as speed bounds for the time law.

The redundancy makes the joints' rates differ from the tool's: where the tool moves at s'
along a path of unit tangent t and signed curvature k (left normal n), a joint rho(x) that
is a function of the tool's position (`fixed`, `optimal`; `global` with the table held
where it is planned) moves at

    rho'   = R_t                                  (R_e: rho's derivative along e in the plane)
    rho''  = H_tt + k R_n                         (H: its second derivatives)
    rho''' ~ dH_tt/ds + 3 k H_tn - k^2 R_t        (the third-order term in the plane from H_tt's change)

per unit of s, and in time at v = rho' s', a = rho'' s'^2 + rho' s'' and
j = rho''' s'^3 + 3 rho'' s' s'' + rho' s''' (TOPP-RA's statement, with jerk). R and H
come from central differences of the strategy's own joint positions in the plane (so the
numbers are the plan's), the path's derivatives from its geometry: a blend of 12 um needs
no grid that fine. Where k jumps (a line meeting an arc), rho'' jumps by R_n (k_after -
k_before): the joint's acceleration steps by that times s'^2, which the plan's third
differences at the cycle see as a jerk of up to `JUMP` times the step over the cycle time;
the speed at such a junction is bounded for it.

Where a joint keeps its limits at the segment's cap with the path's own acceleration and
jerk, nothing is bounded; elsewhere each joint's acceleration and jerk are shared: the
path's own s'' and s''' take at most `SHARE` of them (times |rho'|, lowering the path's limits where |rho'| is large), the rest
is the curvature terms'. Nodes every `GRID_STEP` along each segment give the bounds per
cell; cells of one level (within `LEVEL` of each other) become one piece of the time law,
so that the slow-down is where the joints need it and nowhere else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orthoglide.config.machine import Machine
from orthoglide.model.path import Arc, Path
from orthoglide.model.profile import PathLimits
from orthoglide.plan.forked import map_in_halves
from orthoglide.plan.timelaw import SpeedBounds

GRID_STEP = 1e-2        # m: nodes along each segment at most this far apart (the ends always); the
                        # joints vary over the links' length, the path's curvature is taken exactly
STENCIL = 1e-3          # m: the step of the differences in the plane (the joints vary over the links' length)
MARGIN = 0.9            # of each limit the bounds aim at: room for the setpoint stage's interpolation
SHARE = 0.5             # of a joint's acceleration and jerk the path's own s'' and s''' may take at most
JUMP = 0.75             # largest third backward difference of a unit step of acceleration, times the cycle
LEVEL = 1.25            # cells whose bounds lie within this factor of each other make one piece
FASTEST = 1e3           # m/s: above any feed; a bound this high is no bound


@dataclass(frozen=True)
class JointDerivatives:
    """Per node and joint (N, 3): the first and second derivatives of rho in the plane."""

    along: np.ndarray       # R_t
    across: np.ndarray      # R_n
    along2: np.ndarray      # H_tt
    mixed: np.ndarray       # H_tn


def joint_derivatives(rho_at, point: np.ndarray, tangent: np.ndarray, h: float = STENCIL) -> JointDerivatives:
    """Central differences of `rho_at((K, N, 2) points) -> (K, N, 3)` around points (N, 2), along
    their tangents and normals (seven positions each, evaluated in one call)."""
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    diagonal = tangent + normal
    offsets = np.stack([np.zeros_like(tangent), tangent, -tangent, normal, -normal, diagonal, -diagonal])
    g = rho_at(point[None] + h * offsets)
    centre, plus_t, minus_t, plus_n, minus_n, plus_d, minus_d = g
    along2 = (plus_t + minus_t - 2 * centre) / h ** 2
    across2 = (plus_n + minus_n - 2 * centre) / h ** 2
    diagonal2 = (plus_d + minus_d - 2 * centre) / h ** 2
    return JointDerivatives((plus_t - minus_t) / (2 * h), (plus_n - minus_n) / (2 * h), along2,
                            (diagonal2 - along2 - across2) / 2)


def path_nodes(path: Path, step: float = GRID_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Arc lengths of the nodes (each segment's ends and points at most `step` apart) and each node's segment."""
    counts = np.maximum(2, np.ceil(np.diff(path.breaks) / step).astype(int) + 1)
    segment = np.repeat(np.arange(len(counts)), counts)
    first = np.cumsum(counts) - counts
    share = (np.arange(len(segment)) - first[segment]) / (counts[segment] - 1)
    s = path.breaks[segment] + share * (path.breaks[segment + 1] - path.breaks[segment])
    s[first] = path.breaks[:-1]                  # exactly the breaks
    s[first + counts - 1] = path.breaks[1:]
    return s, segment


def signed_curvature(path: Path) -> np.ndarray:
    """Per segment: 0 on a line, +-1/r on an arc (+ counter-clockwise, towards the left normal),
    r the smaller of its radii."""
    return np.array([np.copysign(1.0 / seg.min_radius, seg.sweep) if isinstance(seg, Arc) else 0.0
                     for seg in path.segments])


def largest_speed(c1: np.ndarray, c2: np.ndarray, c3: np.ndarray, budget: np.ndarray) -> np.ndarray:
    """The largest v in [0, FASTEST] with c1 v + c2 v^2 + c3 v^3 <= budget (c >= 0; 0 where budget <= 0), by bisection."""
    low, high = np.zeros(np.shape(budget)), np.full(np.shape(budget), FASTEST)
    with np.errstate(invalid="ignore", over="ignore"):
        for _ in range(60):
            mid = 0.5 * (low + high)
            ok = c1 * mid + c2 * mid ** 2 + c3 * mid ** 3 <= budget
            low, high = np.where(ok, mid, low), np.where(ok, high, mid)
    return low


def joint_limits(machine: Machine) -> np.ndarray:
    """(3, 3) order x joint: what the bounds aim at, the stream's own limits (`Machine.reserved`)
    times `MARGIN`."""
    return machine.reserved().limits * MARGIN


NODE_BLOCK = 4096       # nodes whose stencils are evaluated together: memory bounded by the block, not the path


def speed_bounds(path: Path, rho_at, machine: Machine, limits: PathLimits, segment_caps: np.ndarray,
                 stops, step: float = GRID_STEP) -> SpeedBounds | None:
    """The pieces of `path` where the joints need the tool slower than `segment_caps` and `limits`
    allow, with what they allow there; None where they need nothing anywhere.

    `rho_at(points, s)` gives the strategy's joints at points of the plane, (K, N, 2) -> (K, N, 3),
    near the path's nodes at arc lengths s (N,), each of the K rows a path-like sequence (the
    nodes moved by one offset of the stencil). The nodes are taken `NODE_BLOCK` at a time (with
    the two before and the one after that the differences along the path and the junctions
    look at), so that what is held is a few numbers per cell, whatever the path's length.
    """
    s, segment = path_nodes(path, step)
    curvature = signed_curvature(path)
    at_breaks = np.full(len(path.segments) + 1, np.inf)
    moving = np.ones(len(path.segments) + 1, bool)
    moving[list(stops)] = False
    blocks = map_in_halves(lambda first: _block_cells(path, rho_at, machine, limits, segment_caps, s, segment,
                                                      curvature, moving, first, min(len(s), first + NODE_BLOCK), step),
                           range(0, len(s), NODE_BLOCK))
    cell_end, cell_segment, cap, path_a, path_j, joint, junction = (np.concatenate(column) for column in zip(*blocks))
    at_breaks[joint] = junction
    binds = ((cap < segment_caps[cell_segment]) | (path_a < limits.max_acceleration)
             | (path_j < limits.max_jerk))
    caps_of = np.minimum(segment_caps[:-1], segment_caps[1:]) if len(segment_caps) > 1 else np.zeros(0)
    if not binds.any() and not np.any(at_breaks[1:-1] < caps_of):
        return None
    return _pieces(path, cell_end, cell_segment, cap, path_a, path_j, limits, segment_caps, at_breaks)


def _block_cells(path: Path, rho_at, machine: Machine, limits: PathLimits, segment_caps: np.ndarray, s: np.ndarray,
                 segment: np.ndarray, curvature: np.ndarray, moving: np.ndarray,
                 first: int, stop: int, step: float) -> tuple[np.ndarray, ...]:
    """(end, segment, cap, path acceleration, path jerk) of the cells that start at nodes first ..
    stop - 1 (a cell: two nodes of one segment), then the path's joints at those nodes and their
    speed bounds."""
    low, high = max(0, first - 2), min(len(s), stop + 1)
    s, segment = s[low:high], segment[low:high]
    d = joint_derivatives(lambda points: rho_at(points, s), path.point(s), path.tangent(s))
    kappa = curvature[segment][:, None]
    velocity, acceleration, jerk = joint_limits(machine)
    with np.errstate(invalid="ignore"):
        same = segment[1:] == segment[:-1]              # cells: pairs of nodes of one segment
        third = np.abs(np.diff(d.along2, axis=0)) / np.maximum(np.diff(s), step)[:, None]
        first_order = np.abs(d.along)
        second = np.abs(d.along2 + kappa * d.across)
        third_node = 3 * np.abs(kappa * d.mixed) + kappa ** 2 * np.abs(d.along)
        p1, p2 = np.maximum(first_order[1:], first_order[:-1])[same], np.maximum(second[1:], second[:-1])[same]
        p3 = (np.maximum(third_node[1:], third_node[:-1]) + third)[same]
    # NaN (a stencil point out of reach or out of the limits) bounds nothing here: the setpoint stage still checks
    p1, p2, p3 = (np.nan_to_num(p, nan=0.0) for p in (p1, p2, p3))
    cell_segment = segment[1:][same]
    with np.errstate(divide="ignore"):
        path_a = np.minimum(limits.max_acceleration, np.min(SHARE * acceleration / p1, axis=1))
        path_j = np.minimum(limits.max_jerk, np.min(SHARE * jerk / p1, axis=1))
        cap = np.min(np.minimum(velocity / p1, np.sqrt((acceleration - p1 * path_a[:, None]) / p2)), axis=1)
    budget = jerk - p1 * path_j[:, None]
    cap = np.minimum(cap, np.min(largest_speed(3 * p2 * path_a[:, None], 0.0, p3, budget), axis=1))
    cap = np.minimum(cap, segment_caps[cell_segment])
    # a cell whose joints keep their limits at its segment's cap with the path's own limits needs no share
    v, a, j = segment_caps[cell_segment][:, None], limits.max_acceleration, limits.max_jerk
    free = np.all((p1 * v <= velocity) & (p2 * v * v + p1 * a <= acceleration)
                  & (p3 * v ** 3 + 3 * p2 * v * a + p1 * j <= jerk), axis=1)
    cap[free], path_a[free], path_j[free] = segment_caps[cell_segment][free], a, j
    # junctions: the joints' acceleration steps where the curvature does
    cell_first = np.flatnonzero(same)                   # each cell's first node (in the block)
    inner = np.flatnonzero(segment[1:] != segment[:-1]) + 1     # first node of a segment after the first
    inner = inner[(inner + low >= first) & (inner + low < stop)]
    joint = segment[inner]                                      # the path's joint there
    inner, joint = inner[moving[joint]], joint[moving[joint]]
    bound = np.zeros(0)
    if len(inner):
        step_rho = np.nan_to_num(np.abs(d.across[inner] * (kappa[inner] - kappa[inner - 1])), nan=0.0)
        before, after = np.searchsorted(cell_first, inner - 1), np.searchsorted(cell_first, inner)
        sides = np.stack([before - 1, after]).clip(0, len(cap) - 1)   # the cells on either side
        q1, q2, q3 = (np.max(p[sides], axis=0) for p in (p1, p2, p3))
        qa, qj = np.min(path_a[sides], axis=0), np.min(path_j[sides], axis=0)
        bound = np.min(largest_speed(3 * q2 * qa[:, None], JUMP * step_rho / machine.motion.cycle_time,
                                     q3, jerk - q1 * qj[:, None]), axis=1)
    mine = (cell_first + low >= first) & (cell_first + low < stop)
    return s[1:][same][mine], cell_segment[mine], cap[mine], path_a[mine], path_j[mine], joint, bound


def _level(value: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """0 at or above the reference, -1, -2, ... for each factor `LEVEL` below it."""
    with np.errstate(divide="ignore"):
        return np.minimum(0, np.floor(np.log(np.maximum(value, 1e-300) / reference) / np.log(LEVEL))).astype(int)


def _pieces(path: Path, cell_end: np.ndarray, cell_segment: np.ndarray, cap: np.ndarray, path_a: np.ndarray,
            path_j: np.ndarray, limits: PathLimits, segment_caps: np.ndarray, at_breaks: np.ndarray) -> SpeedBounds:
    """Runs of cells of one segment and one level of each bound, as pieces (the least bounds of the run)."""
    key = np.stack([cell_segment, _level(cap, segment_caps[cell_segment]),
                    _level(path_a, np.full(len(cap), limits.max_acceleration)),
                    _level(path_j, np.full(len(cap), limits.max_jerk))], axis=1)
    new = np.r_[True, np.any(key[1:] != key[:-1], axis=1)]
    run = np.cumsum(new) - 1
    first = np.flatnonzero(new)
    ends = cell_end[np.r_[first[1:] - 1, len(cap) - 1]]
    breaks = np.r_[0.0, ends]                                        # the path's joints among them, exactly
    pieces = len(first)
    least = [np.full(pieces, np.inf) for _ in range(3)]
    for target, value in zip(least, (cap, path_a, path_j)):
        np.minimum.at(target, run, value)
    junction = np.full(pieces + 1, np.inf)
    junction[np.searchsorted(breaks, path.breaks)] = at_breaks
    return SpeedBounds(breaks, least[0], least[1], least[2], junction)
