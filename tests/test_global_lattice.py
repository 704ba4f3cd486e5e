"""`global`'s dynamic programming (`redundancy._Lattice`) against every schedule of a small lattice."""

import itertools

import numpy as np
import pytest

from orthoglide.plan.redundancy import COST_DTYPE, _Lattice

N, W, A = 6, 2, 1                 # table positions, velocity bins, acceleration bins
KNOTS = 6                         # cost rows: knots first - 1 .. last


def _schedules(first: int, state: tuple[int, int], at_rest: bool):
    """Every sequence of states (i_k, d_k), k = first .. last, within the lattice's bounds, and its
    costs' (row, e + a, i) at each knot it pays for."""
    i0, d0 = state
    for moves in itertools.product(range(-W, W + 1), repeat=KNOTS - 2):   # d_{k+1} for k = first .. last - 1
        states, paid = [(i0, d0)], [(0, A, i0)] if first == 1 else []
        for row, d in enumerate(moves, start=1):
            i, before = states[-1]
            if abs(d - before) > A or not 0 <= i + d < N:
                break
            paid.append((row, d - before + A, i))
            states.append((i + d, d))
        else:
            if at_rest:
                if states[-1][1] != 0:
                    continue
                paid.append((KNOTS - 1, A, states[-1][0]))
            yield states, paid


def _brute_force(cost, first, state, at_rest, committed):
    """The least sum among the schedules whose worst is the least (or at most `committed`, if greater)."""
    found = [(max(cost[p] for p in paid), sum(cost[p] for p in paid), states)
             for states, paid in _schedules(first, state, at_rest)]
    found = [f for f in found if np.isfinite(f[0])]
    worst = max(min(f[0] for f in found), committed)
    return worst, min(f[1] for f in found if f[0] <= worst)


def _cost_of(cost, states, first, at_rest):
    paid = [(0, A, states[0][0])] if first == 1 else []
    paid += [(k + 1, b[1] - s[1] + A, s[0]) for k, (s, b) in enumerate(zip(states[:-1], states[1:]))]
    if at_rest:
        assert states[-1][1] == 0
        paid.append((KNOTS - 1, A, states[-1][0]))
    return max(cost[p] for p in paid), sum(cost[p] for p in paid)


@pytest.mark.parametrize("seed", range(24))
def test_the_lattice_finds_the_least_worst_then_the_least_sum_of_every_schedule(seed):
    rng = np.random.default_rng(seed)
    cost = rng.uniform(1.0, 3.0, (KNOTS, 2 * A + 1, N)).astype(COST_DTYPE)   # cost[row, e + a, i]
    cost[rng.random(cost.shape) < 0.15] = np.inf                             # poses out of reach
    first = 1 if seed % 2 else 7
    at_rest = seed % 3 != 0
    state = (int(rng.integers(1, N - 1)), 0 if first == 1 else int(rng.integers(-1, 2)))
    committed = -np.inf if seed % 4 < 2 else float(rng.choice(cost[np.isfinite(cost)]))
    lattice = _Lattice(N, W, A)
    fine = np.full((KNOTS, 6 * (N - 1) + 2 * A + 1), np.nan, dtype=COST_DTYPE)
    for e in range(2 * A + 1):
        fine[:, e + 6 * np.arange(N)] = cost[:, e, :]               # the lattice reads (i, e) at 6 i + e + a
    try:
        expected = _brute_force(cost, first, state, at_rest, committed)
    except ValueError:                                              # no schedule at all
        with pytest.raises(ValueError, match="no table schedule"):
            lattice.window(fine, first, state, committed, at_rest)
        return
    worst, states = lattice.window(fine, first, state, committed, at_rest)
    assert worst == expected[0]
    assert states[0] == state and len(states) == KNOTS - 1
    got_worst, got_sum = _cost_of(cost, states, first, at_rest)
    assert got_worst <= worst
    assert got_sum == pytest.approx(expected[1], rel=1e-6)
    for (i, d), (j, e) in zip(states[:-1], states[1:]):            # the lattice's bounds
        assert e == j - i and abs(e) <= W and abs(e - d) <= A and 0 <= j < N


def test_a_lattice_solves_a_window_after_a_longer_one_as_a_new_lattice_would():
    """Its totals are kept from one solve to the next: a start the longer window left in them is not one."""
    rng = np.random.default_rng(7)
    long = rng.uniform(1.0, 3.0, (KNOTS + 3, 6 * (N - 1) + 2 * A + 1)).astype(COST_DTYPE)
    short = rng.uniform(1.0, 3.0, (KNOTS, 6 * (N - 1) + 2 * A + 1)).astype(COST_DTYPE)
    short[1, 6 * 3:6 * 3 + 2 * A + 1] = np.inf            # nothing goes on from position 3 at the first knot
    used = _Lattice(N, W, A)
    used.window(long, 9, (2, 0), -np.inf, at_rest=False)
    for lattice in (_Lattice(N, W, A), used):
        with pytest.raises(ValueError, match="no table schedule"):
            lattice.window(short, 9, (3, 1), -np.inf, at_rest=True)
