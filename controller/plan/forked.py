"""The plan's work shared with a forked child on a second core: halves of a list, or a stream made ahead.

A check plans alone before anything else can start (the joints' bounds, `global`'s
table), then plans and follows window by window. Each of these has work that needs
nothing of the work beside it: blocks of the bounds' nodes, the costs of `global`'s next
window, the plan of the next window. A child forked with the inputs already built does
that part meanwhile, so on two cores the slower of the two sets the time instead of the
sum. The child runs the same code on the same inputs, so its results are the in-process
ones to the bit; it dies with its parent and leaves Ctrl-C to it. Where a fork is not safe
(the process already runs threads of its own), everything is done in-process.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import traceback
from typing import Callable, Iterable, Iterator, Sequence, TypeVar

from orthoglide.drivers.lifetime import fork_is_safe, forked_worker

Item, Result = TypeVar("Item"), TypeVar("Result")
POLL = 1.0                 # s between two looks at whether a child making items ahead still lives


def map_in_halves(function: Callable[[Item], Result], items: Sequence[Item], *,
                  child: bool | None = None) -> list[Result]:
    """[function(item) for item in items], the second half in a forked child (`child`; None: where
    a fork is safe); the first exception in the items' order is raised, as in a loop."""
    if child is None:
        child = fork_is_safe()
    if not child or len(items) < 2:
        return [function(item) for item in items]
    half = len(items) // 2
    context = multiprocessing.get_context("fork")
    ours, theirs = context.Pipe(duplex=False)
    helper = context.Process(target=_do, args=(function, items[half:], theirs, os.getpid()), name="halves",
                             daemon=True)
    helper.start()
    theirs.close()
    try:
        mine = [function(item) for item in items[:half]]
        try:
            kind, value = ours.recv()
        except EOFError:
            raise RuntimeError(f"the helper process ended (exit code {helper.exitcode}) before its half") from None
        if kind == "raised":
            raise value
        if kind == "failed":
            raise RuntimeError(f"the helper process failed:\n{value}")
        return mine + value
    finally:
        helper.kill()
        helper.join()
        ours.close()


def _do(function, items, send, parent: int) -> None:
    forked_worker(parent)
    try:
        send.send(("done", [function(item) for item in items]))
    except BaseException as exc:                       # noqa: BLE001 - the parent raises it
        send.send(_raised(exc))
    send.close()


def made_ahead(make: Callable[[], Iterable[Item]], depth: int, *, name: str = "ahead",
               child: bool | None = None) -> Iterator[Item]:
    """The items of `make()`, made in a forked child (`child`; None: where a fork is safe) at most
    `depth` ahead of the one taken; an exception of `make`'s at the same item. Leaving the loop
    early ends the child at once."""
    if child is None:
        child = fork_is_safe()
    if not child:
        yield from make()
        return
    context = multiprocessing.get_context("fork")
    made = context.Queue(depth)
    maker = context.Process(target=_make, args=(make, made, os.getpid()), name=name, daemon=True)
    maker.start()
    try:
        while True:
            try:
                kind, value = made.get(timeout=POLL)
            except queue.Empty:
                if not maker.is_alive():
                    raise RuntimeError(f"the {name} process ended (exit code {maker.exitcode}) "
                                       f"before its last item") from None
                continue
            if kind == "item":
                yield value
            elif kind == "end":
                return
            elif kind == "raised":
                raise value
            else:
                raise RuntimeError(f"the {name} process failed:\n{value}")
    finally:
        maker.kill()
        maker.join()
        made.close()


def _make(make, made, parent: int) -> None:
    forked_worker(parent)
    try:
        for item in make():
            made.put(("item", item))
        made.put(("end", None))
    except BaseException as exc:                       # noqa: BLE001 - the parent raises it
        made.put(_raised(exc))
    made.close()
    made.join_thread()


def _raised(exc: BaseException) -> tuple[str, object]:
    """What a child sends of its exception: the exception itself, or its trace where it does not pickle."""
    try:
        multiprocessing.reduction.ForkingPickler.dumps(exc)
    except Exception:                                  # noqa: BLE001 - any failure to pickle
        return "failed", "".join(traceback.format_exception(exc))
    return "raised", exc
