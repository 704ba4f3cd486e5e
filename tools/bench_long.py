#!/usr/bin/env python3
"""Benchmark: `check` of long jobs, wall time and peak resident memory, each in its own process.

Circle jobs (the paper's circle, turned again and again) of 10 s, 10 min, 30 min, 1 h and 8 h
at the 1 ms cycle with `optimal` and `global`, and a G-code program of 200,000 lines (a
polygon of 1 mm sides around the same circle, lines that the look-ahead can neither merge
nor blend away). Each case runs `orthoglide check` in a subprocess of its own: its peak memory
with the planner it forks, the two together (proportional set size, sampled), and the largest
process's own peak resident set (ru_maxrss); the 10 s job is the baseline in the same run.
The goals (issue 13): under 300 MB at every length, the 1 h job checked in under 20 s, the
200,000 lines in under 30 s. Prints what it measures, also where it falls short, and a
case the limits on input refuse (past 8 h) as refused. Asserts nothing.
With --run-seconds S, each job is then run on the embedded default (local bus, simulated
drives in a process of their own): the time from the command to the first SYNC in its
bus.log, and the peak resident memory of the run's processes together over S seconds of
motion, after which it is stopped as Ctrl-C stops it.
Usage: tools/bench_long.py [--lengths 10s,10min,1h,8h] [--strategies optimal,global] [--gcode-lines N]
                           [--run-seconds S]
"""

from __future__ import annotations

import argparse
import math
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from orthoglide.data import shipped

LENGTHS = {"10s": 10.0, "10min": 600.0, "30min": 1800.0, "1h": 3600.0, "8h": 8 * 3600.0}
TURN_SECONDS = 10.0           # the paper's circle: one turn in 10 s
MAX_TURNS = 100               # a circle entry turns at most this many times
GOALS = {"memory MB": 300.0, "1h s": 20.0, "gcode s": 30.0}
CHECK_SAMPLE = 0.5            # s between two samples of a check's memory (a sample reads all of /proc: not free)


def circle_job(directory: Path, seconds: float, strategy: str) -> Path:
    """The paper's circle for `seconds`, as entries of at most MAX_TURNS turns each."""
    turns = seconds / TURN_SECONDS
    entries = []
    while turns > 1e-9:
        n = min(turns, MAX_TURNS)
        entries.append(f"  - circle: {{centre: [0.1, 0.55], diameter: 0.8, turns: {n:g}, "
                       f"duration: {n * TURN_SECONDS:g}}}")
        turns -= n
    path = directory / f"circle-{seconds:g}-{strategy}.yaml"
    path.write_text(f"machine: {shipped('machine.yaml')}\nstrategy: {strategy}\npath:\n" + "\n".join(entries) + "\n")
    return path


def gcode_job(directory: Path, lines: int) -> Path:
    """A polygon of 1 mm sides around the paper's circle, `lines` G1 moves in all, at 0.1 m/s."""
    radius, centre = 400.0, (100.0, 550.0)
    sides = int(2 * math.pi * radius)                          # 1 mm each
    body = ["%", "G17 G21 G90", f"G0 X{centre[0] + radius:.4f} Y{centre[1]:.4f}", "F15000"]
    for i in range(1, lines + 1):
        angle = 2 * math.pi * i / sides
        body.append(f"G1 X{centre[0] + radius * math.cos(angle):.4f} Y{centre[1] + radius * math.sin(angle):.4f}")
    body.append("%")
    program = directory / "long.ngc"
    program.write_text("\n".join(body) + "\n")
    job = directory / "long-gcode.yaml"
    job.write_text(f"machine: {shipped('machine.yaml')}\nstrategy: optimal\ngcode: {{file: {program.name}}}\n")
    return job


def measure(job: Path) -> tuple[float, float, float, int, str]:
    """(wall s, peak MB of its processes together, peak resident MB of the largest, exit status,
    last line) of `orthoglide check JOB` in a child (the only child of this process: ru_maxrss
    of the children is the largest's peak); the check forks a planner, so the processes
    together are sampled every `CHECK_SAMPLE`, each shared page counted once (`session_pss_mb`)."""
    start = time.perf_counter()
    check = subprocess.Popen([sys.executable, "-m", "orthoglide", "check", str(job)], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, start_new_session=True)
    together = 0.0
    while check.poll() is None:
        together = max(together, session_pss_mb(check.pid))
        time.sleep(CHECK_SAMPLE)
    wall = time.perf_counter() - start
    largest = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss    # KiB
    out = check.stdout.read().strip().splitlines()
    last = out[-1] if out else ""
    if check.returncode != 0:
        last = next((line.strip() for line in out if "error" in line or line.strip().startswith("- ")), last)
    return wall, together, largest / 1024.0, check.returncode, last


def session_pss_mb(session: int) -> float:
    """MB resident in every process of a session (the run, its servo process, its simulated
    drives), each shared page counted once across them (proportional set size)."""
    total = 0
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            if int(stat[stat.rindex(")") + 2:].split()[3]) != session:       # field 6: the session id
                continue
            total += next(int(line.split()[1]) for line in (entry / "smaps_rollup").read_text().splitlines()
                          if line.startswith("Pss:"))
        except (OSError, ValueError, StopIteration):
            continue                                                          # gone meanwhile, or a kernel thread
    return total / 1024.0


def measure_run(job: Path, seconds: float) -> tuple[float | None, float, str]:
    """(s from `orthoglide run JOB` to its first SYNC in bus.log, peak MB of its processes, how it
    ended): the run is given `seconds` after its first SYNC, then stopped as Ctrl-C stops it (a
    hold on the path, then disable)."""
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "run"
        start = time.perf_counter()
        run = subprocess.Popen([sys.executable, "-m", "orthoglide", "run", str(job), "--no-realtime", "--log", str(log)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
        first, peak, stop_at = None, 0.0, math.inf
        while run.poll() is None:
            peak = max(peak, session_pss_mb(run.pid))
            if first is None and (log / "bus.log").exists() and " 080#" in (log / "bus.log").read_text():
                first = time.perf_counter() - start
                stop_at = time.perf_counter() + seconds
            if time.perf_counter() > stop_at:
                run.send_signal(signal.SIGINT)
                stop_at = math.inf
            time.sleep(0.1)
        err = run.stderr.read().strip().splitlines()
        return first, peak, f"exit {run.returncode}" + (f": {err[-1][:90]}" if err and run.returncode not in (0, 130) else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lengths", default="10s,10min,1h,8h", help=f"of {', '.join(LENGTHS)}")
    parser.add_argument("--strategies", default="optimal,global")
    parser.add_argument("--gcode-lines", type=int, default=200_000, help="0: no G-code case")
    parser.add_argument("--run-seconds", type=float, default=0.0,
                        help="also run each job on the embedded default: time to the first SYNC and the run's "
                             "peak memory over this many seconds of motion (0: check only)")
    args = parser.parse_args(argv)
    lengths = [name for name in args.lengths.split(",") if name]
    unknown = [name for name in lengths if name not in LENGTHS]
    if unknown:
        parser.error(f"unknown lengths {unknown}; choose from {', '.join(LENGTHS)}")
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        cases = [(f"circle {name} {strategy}", circle_job(directory, LENGTHS[name], strategy))
                 for name in lengths for strategy in args.strategies.split(",")]
        if args.gcode_lines:
            cases.append((f"G-code {args.gcode_lines} lines", gcode_job(directory, args.gcode_lines)))
        print(f"{'case':<28} {'check s':>9} {'peak MB':>9} {'largest':>9}  outcome (peak: the check and its "
              f"planner together; largest: the largest process's own)")
        for name, job in cases:
            # ru_maxrss of the children is the largest child's so far: each case under a parent of its own
            done = subprocess.run([sys.executable, __file__, "--one", str(job)], capture_output=True, text=True)
            wall, peak, largest, status, last = done.stdout.strip().split("\t")
            print(f"{name:<28} {float(wall):9.2f} {float(peak):9.1f} {float(largest):9.1f}  "
                  f"{'OK' if status == '0' else 'refused'}: {last[:110]}", flush=True)
        if args.run_seconds:
            print(f"\n{'case':<28} {'1st SYNC s':>10} {'peak MB':>9}  outcome (run, {args.run_seconds:g} s of motion, "
                  "then Ctrl-C; peak: the run, servo and simulated drives' processes together)")
            for name, job in cases:
                first, peak, ended = measure_run(job, args.run_seconds)
                print(f"{name:<28} {'none' if first is None else f'{first:.2f}':>10} {peak:9.1f}  {ended}", flush=True)
    print(f"goals: peak < {GOALS['memory MB']:g} MB at every length, 1 h checked in < {GOALS['1h s']:g} s, "
          f"its first SYNC within {GOALS['1h s']:g} s of `run`, 200,000 G-code lines in < {GOALS['gcode s']:g} s")
    return 0


def one(job: str) -> int:
    wall, peak, largest, status, last = measure(Path(job))
    print(f"{wall:.3f}\t{peak:.1f}\t{largest:.1f}\t{status}\t{last}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--one":
        sys.exit(one(sys.argv[2]))
    sys.exit(main())
