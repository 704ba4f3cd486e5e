"""Work shared with a forked child: halves of a list (the loop's results in order, the loop's exception), and items made ahead."""

import multiprocessing
import os

import pytest

from orthoglide.plan.forked import made_ahead, map_in_halves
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


def test_items_made_ahead_in_a_child_come_in_order():
    made_in = []
    for item, pid in made_ahead(lambda: ((i, os.getpid()) for i in range(50)), 2, name="maker", child=True):
        made_in.append(pid)
        assert item == len(made_in) - 1
        assert [p.name for p in multiprocessing.active_children()] in (["maker"], [])
    assert set(made_in) != {os.getpid()} and len(set(made_in)) == 1
    assert multiprocessing.active_children() == []


def test_an_exception_of_the_maker_is_raised_at_the_same_item():
    def make():
        yield from range(3)
        raise PlanError("the fourth item")

    taken = []
    with pytest.raises(PlanError, match="the fourth item"):
        for item in made_ahead(make, 2, child=True):
            taken.append(item)
    assert taken == [0, 1, 2]
    assert multiprocessing.active_children() == []


def test_a_maker_that_dies_is_an_error_not_a_hang():
    def make():
        yield 1
        os._exit(3)

    with pytest.raises(RuntimeError, match="ahead process ended .exit code 3"):
        list(made_ahead(make, 2, child=True))


def test_leaving_the_loop_early_ends_the_maker():
    items = made_ahead(lambda: iter(range(10 ** 9)), 2, child=True)
    assert next(items) == 0 and len(multiprocessing.active_children()) == 1
    items.close()
    assert multiprocessing.active_children() == []
