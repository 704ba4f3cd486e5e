#!/usr/bin/env python3
"""Benchmark: setpoints generated per second from a plan, against real time, on the paper job.

Prints figures; asserts nothing. Generation starts from a finished plan (the planner
has its own benchmark) and includes the approach move; validation is timed apart.
Usage: tools/bench_setpoints.py [--repeat R]
"""

from __future__ import annotations

import argparse
import sys
import time

from orthoglide.stream import setpoints
from orthoglide.stream.validate import validate
from orthoglide.data import shipped
from orthoglide.config.job import load_job
from orthoglide.plan.planner import plan_job


def best_of(repeat: int, work) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeat):
        start = time.process_time()
        result = work()
        best = min(best, time.process_time() - start)
    return best, result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)
    job = load_job(shipped("jobs/paper-circle.yaml"))
    plan = plan_job(job)
    seconds, stream = best_of(args.repeat, lambda: setpoints.generate(plan, job.machine, job.machine.home))
    check, _ = best_of(args.repeat, lambda: validate(stream, job.machine))
    motion = stream.t[-1]
    cycles = len(stream.position)
    print(f"paper job ({plan.strategy}), {cycles} cycles of {job.machine.motion.cycle_time * 1e3:g} ms "
          f"= {motion:.3f} s of motion, best of {args.repeat} (CPU time)")
    print(f"generation: {seconds * 1e3:8.2f} ms  {cycles / seconds:10.0f} setpoints/s  "
          f"{motion / seconds:7.0f} x real time")
    print(f"validation: {check * 1e3:8.2f} ms  {cycles / check:10.0f} setpoints/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
