"""Benchmark of the cycle clock against the loop people write first: ``orthoglide bench scheduler``.

It owns the comparison, so that the figures quoted for the CSP loop come from one command
rather than from ad-hoc scripts. In one run it measures, on the same ideal absolute grid and
with the same accounting (`controller.scheduler.CycleClock.mark`):

* ``naive``: ``time.sleep(period)`` after every wake; it drifts, so against the grid its
  lateness saws from 0 to about one period and it misses a deadline every so often;
* ``absolute_sleep``: sleep to each absolute deadline, no busy tail;
* ``project``: `CycleClock` (sleep to deadline - tail, busy-wait the tail) and, with
  ``use_realtime``, as the servo process runs it: pinned to its core (`servo_core`), with
  ``keep_core_awake`` the core kept out of its halting idle states (`core_kept_awake`),
  the tail for the core unless given, SCHED_FIFO and mlockall from `realtime_setup`.

The two baselines run first, under the scheduler the process started with; the project loop
runs last, and the real-time settings are restored (and logged) afterwards. No cycle work is
simulated: the loops measure wake-up timing only.

Run ``orthoglide bench scheduler [--period S] [--cycles N] [--busy-tail S] [--keep-core-awake] [--json]
[--no-realtime]``
(or ``tools/bench_scheduler.py`` from a checkout).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from contextlib import nullcontext
from dataclasses import asdict

from orthoglide.config.limits import MAX_CYCLES
from orthoglide.servo.clock import (CycleClock, CycleStats, busy_tail_for, on_servo_core, realtime_restore,
                                    realtime_setup)

DEFAULT_PRIORITY = 80


def _naive(period: float, cycles: int) -> CycleStats:
    clock = CycleClock(period, cycles, busy_tail_s=0.0)
    now_ns = time.monotonic_ns
    clock.start(now_ns() + clock.period_ns)      # the first sleep(period) aims at cycle 0
    for _ in range(cycles):
        time.sleep(period)
        clock.mark(now_ns())
    return clock.stats()


def _clocked(period: float, cycles: int, busy_tail: float) -> CycleStats:
    clock = CycleClock(period, cycles, busy_tail_s=busy_tail)
    clock.start()
    for _ in range(cycles):
        clock.wait_next()
    return clock.stats()


def _figures(stats: CycleStats) -> dict:
    """Stats as JSON values, microseconds to the nanosecond."""
    return {key: round(value, 3) if isinstance(value, float) else value
            for key, value in asdict(stats).items()}


def bench(period: float = 0.001, cycles: int = 5000, use_realtime: bool = True,
          busy_tail: float | None = None, priority: int = DEFAULT_PRIORITY, keep_core_awake: bool = False) -> dict:
    """Run the baselines and the project loop for ``cycles`` each; figures as a JSON-able dict.
    ``busy_tail`` None: the servo loop's for its core (`busy_tail_for`)."""
    if cycles < 1:
        raise ValueError(f"cycles must be >= 1, got {cycles}")
    late_threshold = CycleClock(period, 1).late_threshold_ns / 1000.0
    naive = _naive(period, cycles)
    absolute = _clocked(period, cycles, 0.0)
    with on_servo_core(keep_core_awake) if use_realtime else nullcontext((None, False)) as (core, awake):
        busy_tail = busy_tail_for(awake, busy_tail)
        status = realtime_setup(priority) if use_realtime else None
        try:
            project = _clocked(period, cycles, busy_tail)
        finally:
            if status is not None:
                realtime_restore(status)
    return {
        "period_s": period,
        "cycles": cycles,
        "busy_tail_s": busy_tail,
        "late_threshold_us": late_threshold,
        "realtime": {
            "requested": use_realtime,
            "core": core,
            "core_kept_awake": awake,
            "sched_fifo": bool(status and status.fifo),
            "priority": status.priority if status else 0,
            "memory_locked": bool(status and status.memory_locked),
        },
        "project": _figures(project),
        "naive": _figures(naive),
        "absolute_sleep": _figures(absolute),
    }


LOOPS = (("project", "cycle clock"), ("absolute_sleep", "sleep to deadline"),
         ("naive", "sleep(period)"))
COLUMNS = (("p50_us", "p50"), ("p90_us", "p90"), ("p99_us", "p99"), ("p99_9_us", "p99.9"),
           ("max_us", "max"))


def format_table(result: dict) -> str:
    """The figures of `bench` as a human-readable table."""
    rt = result["realtime"]
    if not rt["requested"]:
        setup = "real-time not requested"
    else:
        setup = (f"SCHED_FIFO {rt['priority']}" if rt["sched_fifo"] else "SCHED_FIFO refused")
        setup += ", memory locked" if rt["memory_locked"] else ", memory not locked"
        if rt["core"] is not None:
            setup += f", core {rt['core']}" + (" kept awake" if rt["core_kept_awake"] else "")
    lines = [
        f"period {result['period_s'] * 1e3:g} ms, {result['cycles']} cycles per loop, "
        f"busy tail {result['busy_tail_s'] * 1e6:g} us, late > {result['late_threshold_us']:g} us; "
        f"project loop: {setup}",
        f"{'loop':<20}" + "".join(f"{title + ' us':>12}" for _, title in COLUMNS)
        + f"{'late':>8}{'missed':>8}",
    ]
    for key, title in LOOPS:
        row = result[key]
        lines.append(f"{title:<20}" + "".join(f"{row[k]:>12.1f}" for k, _ in COLUMNS)
                     + f"{row['late']:>8}{row['missed']:>8}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="orthoglide bench scheduler",
                                     description="Cycle clock lateness against naive loops.")
    parser.add_argument("--period", type=float, default=0.001, help="cycle period, s")
    parser.add_argument("--cycles", type=int, default=5000, help="cycles per loop")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    parser.add_argument("--busy-tail", type=float, help="s (default: the servo loop's for its core)")
    parser.add_argument("--keep-core-awake", action="store_true",
                        help="keep the project loop's core out of its halting idle states, as the machine file may")
    parser.add_argument("--no-realtime", action="store_true",
                        help="run the project loop unpinned, without SCHED_FIFO and mlockall")
    args = parser.parse_args(argv)
    if not 0 < args.period <= 1.0:
        parser.error(f"--period must be > 0 and <= 1 s, got {args.period:g}")
    if not 1 <= args.cycles <= MAX_CYCLES:
        parser.error(f"--cycles must be 1..{MAX_CYCLES} (MAX_CYCLES), got {args.cycles}")
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.busy_tail is not None and not 0 <= args.busy_tail <= args.period / 2:
        parser.error(f"--busy-tail must be 0..{args.period / 2:g} s (half a period), got {args.busy_tail:g}")
    result = bench(args.period, args.cycles, use_realtime=not args.no_realtime, busy_tail=args.busy_tail,
                   keep_core_awake=args.keep_core_awake)
    print(json.dumps(result) if args.json else format_table(result))
    return 0

