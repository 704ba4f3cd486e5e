#!/usr/bin/env python3
"""Benchmark: path points planned per second by each strategy, on 10,000 points of the paper circle.

Prints figures; asserts nothing (machines here are shared and noisy). The fixed strategy
is the baseline in the same run: it does no search at all, only inverse kinematics. The
last rows time the per-point optimum itself on the same points both ways: the full
global search at every point (`per_point_optimum`, what `optimal` did before) and
tracked along the path (`path_optimum`, what it does now).
The two are timed in turns, best of R each, wall and CPU time.
Usage: tools/bench_planner.py [--points N] [--repeat R]
"""

from __future__ import annotations

import argparse
import sys
import time

from orthoglide.data import shipped
from orthoglide.config.job import STRATEGIES, load_job
from orthoglide.plan import redundancy
from orthoglide.plan.planner import plan_job


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=10_000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    job = load_job(shipped("jobs/paper-circle.yaml"))
    duration = 10.0
    step = duration / args.points                 # about `points` samples over the 10 s job
    print(f"paper circle, {args.points} path points, best of {args.repeat} (one core)")
    print(f"{'strategy':<11} {'seconds':>9} {'points/s':>12}")
    for strategy in STRATEGIES:
        best = float("inf")
        for _ in range(args.repeat):
            start = time.perf_counter()
            plan = plan_job(job, strategy, step=step)
            best = min(best, time.perf_counter() - start)
        print(f"{strategy:<11} {best:9.4f} {len(plan.t) / best:12.0f}")
    xy = plan_job(job, "fixed", step=step).xy
    wall, cpu = {}, {}
    for _ in range(args.repeat):                  # interleaved: a busy spell slows both alike
        for name, search in (("full search", redundancy.per_point_optimum), ("tracked", redundancy.path_optimum)):
            w, c = _timed(lambda: search(job.machine, xy))
            wall[name], cpu[name] = min(wall.get(name, w), w), min(cpu.get(name, c), c)
    for name in wall:
        print(f"{name:<11} {wall[name]:9.4f} {len(xy) / wall[name]:12.0f}   (the per-point optimum alone; "
              f"CPU {cpu[name]:.4f} s)")
    print(f"tracked against the full search: {wall['full search'] / wall['tracked']:.1f}x faster in wall time, "
          f"{cpu['full search'] / cpu['tracked']:.1f}x in CPU time")
    return 0


def _timed(work) -> tuple[float, float]:
    """(wall s, CPU s of this process) of work()."""
    start, start_cpu = time.perf_counter(), time.process_time()
    work()
    return time.perf_counter() - start, time.process_time() - start_cpu


if __name__ == "__main__":
    sys.exit(main())
