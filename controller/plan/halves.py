"""Independent pieces of the plan's work, half of them done in a forked child meanwhile.

The joints' bounds along a long path are blocks of nodes that need nothing of each other,
computed before anything else of the job can start: on two cores, half the blocks go to a
child process forked for them (it has the path and the strategy already), while this one
does the other half. The child runs the same code on the same inputs, so the results are
the in-process ones to the bit; where a fork is not safe (the process already runs threads
of its own), all are done here.
"""

from __future__ import annotations

import multiprocessing
import os
import traceback
from typing import Callable, Sequence, TypeVar

from orthoglide.drivers.lifetime import fork_is_safe, forked_worker

Item, Result = TypeVar("Item"), TypeVar("Result")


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
        try:
            send.send(("raised", exc))
        except Exception:                              # noqa: BLE001 - an exception that does not pickle
            send.send(("failed", traceback.format_exc()))
    send.close()
