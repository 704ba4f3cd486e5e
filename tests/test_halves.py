"""Work shared with a forked child, half each: the loop's results, in order, and the loop's exception."""

import multiprocessing
import os

import pytest

from orthoglide.plan.halves import map_in_halves
from orthoglide.plan.planner import PlanError


def test_the_second_half_is_done_in_a_child_and_the_results_come_in_order():
    results = map_in_halves(lambda i: (i * i, os.getpid()), range(7), child=True)
    assert [r for r, _ in results] == [i * i for i in range(7)]
    pids = [pid for _, pid in results]
    assert pids[:3] == [os.getpid()] * 3 and len(set(pids[3:])) == 1 and pids[3] != os.getpid()
    assert multiprocessing.active_children() == []


@pytest.mark.parametrize("bad", [1, 5])
def test_the_first_exception_in_the_items_order_is_raised_whichever_half_raises_it(bad):
    def work(i):
        if i >= bad:
            raise PlanError(f"item {i}")
        return i

    with pytest.raises(PlanError, match=f"item {bad}$"):
        map_in_halves(work, range(7), child=True)
    assert multiprocessing.active_children() == []


def test_a_child_that_dies_is_an_error_not_a_hang():
    with pytest.raises(RuntimeError, match="ended"):
        map_in_halves(lambda i: os._exit(3) if i == 6 else i, range(7), child=True)
