"""Where to clamp the part: the placement of a job's path on the table that makes its worst pose best.

A candidate moves the job's path (as the job places it) rigidly about the centre of its
bounding box: p -> centre + shift + R(angle)(p - centre). Its score is the worst, over
points sampled along the path, of the best cost the table can give at that point (the
per-point optimum of the job's objective: exactly the `optimal` strategy's worst, and
no strategy does better); +inf where a point is out of reach. The search is global
over the reachable placements: every shift of a coarse lattice (and, with rotation,
every angle of a coarse set) that the workspace map says keeps the path in reach is
scored, then the best few are refined by compass search down to 0.1 mm (and 0.01
degree). The caller plans every strategy at the result to check its poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from orthoglide.config.job import Job
from orthoglide.model.path import Path, Placement
from orthoglide.plan.redundancy import admissible_cost, per_point_optimum
from orthoglide.plan.workspace import WorkspaceMap

COARSE_SAMPLES = 24             # path points scored in the coarse search
FINE_SAMPLES = 240              # path points scored while refining
COARSE_CANDIDATES = 1500        # about this many shifts per angle in the coarse lattice
REFINED = 4                     # best coarse candidates refined
ANGLES = 12                     # coarse angles over a turn, with rotation


@dataclass(frozen=True)
class Candidate:
    shift: tuple[float, float]
    angle_deg: float
    score: float


def samples(path: Path, count: int) -> np.ndarray:
    """`count` points spread evenly by arc length, ends included."""
    return path.point(np.linspace(0.0, path.length, count))


def centre_of(path: Path) -> np.ndarray:
    xy = samples(path, 2000)
    return 0.5 * (xy.min(axis=0) + xy.max(axis=0))


def moved(xy: np.ndarray, centre: np.ndarray, shifts: np.ndarray, angles_deg: np.ndarray) -> np.ndarray:
    """Points (C, N, 2) of the path moved by each candidate (shift (C, 2), angle (C,))."""
    a = np.radians(angles_deg)
    c, s = np.cos(a)[:, None], np.sin(a)[:, None]
    d = xy - centre
    turned = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], axis=-1)
    return centre + shifts[:, None, :] + turned


def scores(job: Job, xy: np.ndarray) -> np.ndarray:
    """The worst per-point-optimal cost of each candidate's points (C, N, 2); +inf if one is out of reach."""
    flat = xy.reshape(-1, 2)
    best = per_point_optimum(job.machine, flat, job.objective)
    value, _ = admissible_cost(job.machine, flat, np.nan_to_num(best), job.objective)
    value = np.where(np.isfinite(best), value, np.inf)
    return value.reshape(xy.shape[:-1]).max(axis=1)


def search(job: Job, wmap: WorkspaceMap, rotate: bool = False) -> list[Candidate]:
    """The refined candidates, best first (their score is on FINE_SAMPLES points)."""
    centre = centre_of(job.path)
    coarse, fine = samples(job.path, COARSE_SAMPLES), samples(job.path, FINE_SAMPLES)
    reach = wmap.points()[np.isfinite(wmap.kappa_best)]
    low, high = reach.min(axis=0) - centre, reach.max(axis=0) - centre
    step = math.sqrt(np.prod(high - low) / COARSE_CANDIDATES)
    grid = np.stack(np.meshgrid(np.arange(low[0], high[0] + step, step), np.arange(low[1], high[1] + step, step)),
                    axis=-1).reshape(-1, 2)
    angles = np.arange(ANGLES) * 360.0 / ANGLES if rotate else np.zeros(1)
    shifts = np.repeat(grid, len(angles), axis=0)
    turns = np.tile(angles, len(grid))
    inside = wmap.reachable(moved(coarse, centre, shifts, turns)).all(axis=1)
    shifts, turns = shifts[inside], turns[inside]
    if len(shifts) == 0:
        return []
    value = scores(job, moved(coarse, centre, shifts, turns))
    order = np.argsort(value)
    picked: list[int] = []
    for i in order:                                   # the best few, from distinct places
        if not np.isfinite(value[i]) or len(picked) == REFINED:
            break
        if all(np.hypot(*(shifts[i] - shifts[j])) > 2 * step or turns[i] != turns[j] for j in picked):
            picked.append(int(i))
    refined = [_refine(job, fine, centre, shifts[i], turns[i], step, rotate) for i in picked]
    return sorted(refined, key=lambda c: c.score)


def _refine(job: Job, xy: np.ndarray, centre: np.ndarray, shift: np.ndarray, angle: float, step: float,
            rotate: bool) -> Candidate:
    """Compass search on (shift, angle): try each axis both ways, halve the steps when none is better."""
    x = np.array([shift[0], shift[1], angle])
    scale = np.array([step, step, 360.0 / ANGLES if rotate else 0.0]) / 2
    best = scores(job, moved(xy, centre, x[None, :2], x[None, 2]))[0]
    directions = np.concatenate([np.eye(3), -np.eye(3)])[[0, 1, 3, 4] + ([2, 5] if rotate else [])]
    while scale[0] > 1e-4 or (rotate and scale[2] > 1e-2):
        trial = x + directions * scale
        value = scores(job, moved(xy, centre, trial[:, :2], trial[:, 2]))
        i = int(np.argmin(value))
        if value[i] < best:
            x, best = trial[i], value[i]
        else:
            scale = scale / 2
    return Candidate((float(x[0]), float(x[1])), float(x[2]), float(best))


def placed_job(job: Job, candidate: Candidate) -> Job:
    """The job with its path moved by the candidate (and its placement saying so)."""
    from dataclasses import replace

    centre = centre_of(job.path)
    a = math.radians(candidate.angle_deg)
    offset = centre + np.asarray(candidate.shift) - np.array([math.cos(a) * centre[0] - math.sin(a) * centre[1],
                                                              math.sin(a) * centre[0] + math.cos(a) * centre[1]])
    move = Placement((float(offset[0]), float(offset[1])), candidate.angle_deg, 1.0)
    return replace(job, path=move.path(job.path), placement=job.placement.then(move))
