"""The plan's windows made in a second process, ahead of whoever follows them.

A check spends about half its time planning a window (the per-point optimum, inverse
kinematics) and half following it (Ruckig, encoding, validation), and the plan of the
next window never waits for the stream of this one. So the first pass plans in a child
process, forked with the schedule already built, while it follows in its own: on two
cores, the slower half sets the time instead of the sum. A queue of `DEPTH` windows keeps
memory bounded by the window, not by the job. The child runs the same code on the same
inputs, so its windows are the in-process ones to the bit (a test); where a fork is not
safe (the process already runs threads of its own), the windows are made in-process.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import traceback
from dataclasses import replace
from typing import Iterator

from orthoglide.drivers.lifetime import fork_is_safe, forked_worker
from orthoglide.plan.planner import PlanError, Schedule
from orthoglide.stream.chunks import CHUNK_SECONDS, Window, windows

DEPTH = 2                  # windows planned ahead of the one being followed
POLL = 1.0                 # s between two looks at whether the child still lives


def windows_ahead(schedule: Schedule, seconds: float = CHUNK_SECONDS, *,
                  child: bool | None = None) -> Iterator[Window]:
    """`chunks.windows(schedule, seconds)`, planned in a child process (`child`; None: where a
    fork is safe, no other thread running here); `PlanError` at the same window."""
    if child is None:
        child = fork_is_safe()
    if not child:
        yield from windows(schedule, seconds)
        return
    context = multiprocessing.get_context("fork")
    made = context.Queue(DEPTH)
    planner = context.Process(target=_plan, args=(schedule, seconds, made, os.getpid()), name="planner", daemon=True)
    planner.start()
    try:
        while True:
            try:
                kind, item = made.get(timeout=POLL)
            except queue.Empty:
                if not planner.is_alive():
                    raise RuntimeError(f"the planning process ended (exit code {planner.exitcode}) "
                                       f"before the plan was made") from None
                continue
            if kind == "end":
                return
            if kind == "refused":
                raise PlanError(item)
            if kind == "failed":
                raise RuntimeError(f"the planning process failed:\n{item}")
            yield replace(item, plan=replace(item.plan, notes=schedule.notes, events=schedule.events,
                                             blended=schedule.blended))
    finally:
        planner.kill()
        planner.join()
        made.close()


def _plan(schedule: Schedule, seconds: float, made, parent: int) -> None:
    """The child: every window in order, without what the parent already has (the whole
    path and its events, sized by the job), then "end"; or why it could not."""
    forked_worker(parent)
    try:
        for window in windows(schedule, seconds):
            made.put(("window", replace(window, plan=replace(window.plan, notes=(), events=(), blended=None))))
        made.put(("end", None))
    except PlanError as exc:
        made.put(("refused", str(exc)))
    except BaseException:                              # noqa: BLE001 - the parent raises it, with the trace
        made.put(("failed", traceback.format_exc()))
    made.close()
    made.join_thread()
