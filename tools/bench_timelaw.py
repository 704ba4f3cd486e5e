#!/usr/bin/env python3
"""The time law on CAM-like programs: planned duration against length / feed, and the blends.

For a 0.2 m circle as 360, 1000 and 5000 chords at F3000 and for 20,000 collinear G1 over
100 mm, prints the planned duration against the ideal length / feed (the goal: within 5 %
where the limits allow the feed), the blends' deviation from the programmed path against
the tolerance, and how long reading, blending and timing took; then the same for programs
of 25,000 to 200,000 lines, to show the cost is proportional to the length. The baseline,
in the same run, is the same program with every corner an exact stop (G61), where it is
short enough to time in a few seconds. Last, the joints' own limits in the time law: the CAM
pocket (`config/jobs/cam-pocket.yaml`) with `optimal` and `global` checked as `check` does, with
the time law's joint bounds (`orthoglide.plan.joint_caps`) and, as the baseline in the same run,
without them (the law of the tool's limits alone; the setpoint stage then slows the whole job).

    .venv/bin/python tools/bench_timelaw.py [--machine config/machine.yaml]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import resource
import time

import numpy as np

from orthoglide.config.gcode import read_gcode
from orthoglide.config.machine import load_machine
from orthoglide.data import shipped
from orthoglide.model.path import Path
from orthoglide.model.profile import PathLimits
from orthoglide.config.job import load_job
from orthoglide.plan import planner
from orthoglide.plan.blend import blend_path
from orthoglide.plan.timelaw import build_time_law
from orthoglide.run.checks import checked_stream


def circle_program(chords: int, feed_mm_min: float, mode: str = "") -> str:
    angles = np.linspace(0.0, 2 * math.pi, chords + 1)
    lines = [f"G21 G90 {mode}", "G0 X100 Y0"]
    lines += [f"G1 X{100 * math.cos(a):.4f} Y{100 * math.sin(a):.4f} F{feed_mm_min:g}" for a in angles[1:]]
    return "\n".join(lines) + "\nM2\n"


def collinear_program(count: int, length_mm: float, feed_mm_min: float, mode: str = "") -> str:
    lines = [f"G21 G90 {mode}", "G0 X0 Y0", f"F{feed_mm_min:g}"]
    lines += [f"G1 X{length_mm * (i + 1) / count:.6f}" for i in range(count)]
    return "\n".join(lines) + "\nM2\n"


def wavy_program(count: int, feed_mm_min: float) -> str:
    """0.5 mm lines, each turning by 11 degrees: every vertex a blend, nothing to merge."""
    lines = ["G21 G90", "G0 X0 Y0", f"F{feed_mm_min:g}"]
    lines += [f"G1 X{0.5 * (i + 1):.3f} Y{(i % 2) * 0.1:.3f}" for i in range(count)]
    return "\n".join(lines) + "\nM2\n"


def measure(text: str, machine) -> dict:
    limits = PathLimits(machine.motion.max_path_acceleration, machine.motion.max_path_jerk)
    began = time.perf_counter()
    segments = read_gcode(text, None)
    read = time.perf_counter()
    path = Path(segments)
    blended = blend_path(path, machine.motion.blend)
    law = build_time_law(blended.path, limits, stops=blended.stops, holds=blended.holds)
    done = time.perf_counter()
    ideal = sum(seg.length / seg.feed for seg in segments)
    return {"lines": len(segments), "duration": law.duration, "ideal": ideal, "deviation": blended.deviation,
            "blends": blended.blends, "merged": blended.merged, "stops": blended.exact_stops,
            "read": read - began, "plan": done - read}


def row(name: str, m: dict) -> str:
    return (f"{name:34s} {m['lines']:7d} {m['duration']:9.3f} {m['ideal']:8.3f} "
            f"{100 * (m['duration'] / m['ideal'] - 1):+8.2f} % {m['deviation'] * 1e6:7.2f} {m['blends']:6d} "
            f"{m['merged']:7d} {m['stops']:5d} {m['read']:6.2f} {m['plan']:6.2f}")


def joint_bounds_figures(job_file: str, strategy: str, bounded: bool) -> str:
    """`check`'s first pass of the job: time scale, stretch against the law of the tool's limits
    alone, the path's duration and the time it took; `bounded` False plans without the joints' bounds."""
    job = dataclasses.replace(load_job(job_file), strategy=strategy)
    real = planner._bounded_law
    if not bounded:
        planner._bounded_law = lambda *args: None
    try:
        began = time.perf_counter()
        check, _ = checked_stream(job, job.machine.home)
        took = time.perf_counter() - began
    finally:
        planner._bounded_law = real
    ideal = planner.timed_path(job)[1].duration
    path = check.path_duration
    return (f"{strategy:8s} {'joint bounds' if bounded else 'whole-job slow-down':20s} time scale {check.time_scale:6.4f}  "
            f"path {path:7.3f} s, {100 * (path / ideal - 1):+6.2f} % against the tool's law ({ideal:.3f} s)  {took:5.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--machine", default=str(shipped("machine.yaml")))
    args = parser.parse_args()
    machine = load_machine(args.machine)
    print(f"machine {args.machine}: blend tolerance {machine.motion.blend_tolerance * 1e6:g} um, "
          f"path a {machine.motion.max_path_acceleration:g} m/s^2, j {machine.motion.max_path_jerk:g} m/s^3")
    print(f"{'program':34s} {'moves':>7s} {'planned':>9s} {'L/F':>8s} {'vs L/F':>10s} {'dev um':>7s} "
          f"{'blends':>6s} {'merged':>7s} {'stops':>5s} {'read s':>6s} {'plan s':>6s}")
    for chords in (360, 1000, 5000):
        print(row(f"circle 0.2 m, {chords} chords, F3000", measure(circle_program(chords, 3000), machine)))
    print(row("20000 collinear G1 over 100 mm", measure(collinear_program(20000, 100.0, 3000), machine)))
    print("baseline, every corner an exact stop (G61):")
    print(row("circle 0.2 m, 360 chords, F3000, G61", measure(circle_program(360, 3000, "G61"), machine)))
    print(row("2000 collinear G1 over 10 mm, G61", measure(collinear_program(2000, 10.0, 3000, "G61"), machine)))
    print("cost against length (a blend at every vertex; a circle of chords, mostly merged):")
    for count in (25_000, 50_000, 100_000, 200_000):
        print(row(f"wavy 0.5 mm lines, {count}, F6000", measure(wavy_program(count, 6000), machine)))
    for count in (25_000, 50_000, 100_000, 200_000):
        print(row(f"circle 0.2 m, {count} chords", measure(circle_program(count, 3000), machine)))
    print("the joints' own limits, config/jobs/cam-pocket.yaml (baseline: the whole-job slow-down):")
    for strategy in ("optimal", "global"):
        for bounded in (False, True):
            print(joint_bounds_figures(str(shipped("jobs/cam-pocket.yaml")), strategy, bounded))
    print(f"peak memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
