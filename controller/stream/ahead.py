"""The plan's windows made in a second process, ahead of whoever follows them.

A check spends about half its time planning a window (the per-point optimum, inverse
kinematics) and half following it (Ruckig, encoding, validation), and the plan of the
next window never waits for the stream of this one. So the first pass plans in a child
process (`forked.made_ahead`), forked with the schedule already built, while it follows
in its own. A queue of `DEPTH` windows keeps memory bounded by the window, not by the job;
the windows are the in-process ones to the bit (a test).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Iterator

from orthoglide.plan.forked import made_ahead
from orthoglide.plan.planner import Schedule
from orthoglide.stream.chunks import CHUNK_SECONDS, Window, windows

DEPTH = 2                  # windows planned ahead of the one being followed


def windows_ahead(schedule: Schedule, seconds: float = CHUNK_SECONDS, *,
                  child: bool | None = None) -> Iterator[Window]:
    """`chunks.windows(schedule, seconds)`, planned in a child process (`child`; None: where a
    fork is safe, no other thread running here); `PlanError` at the same window."""
    def made():                # without what this process has already (the whole path, its events: sized by the job)
        for window in windows(schedule, seconds):
            yield replace(window, plan=replace(window.plan, notes=(), events=(), blended=None))

    for window in made_ahead(made, DEPTH, name="planner", child=child):
        yield replace(window, plan=replace(window.plan, notes=schedule.notes, events=schedule.events,
                                           blended=schedule.blended))
