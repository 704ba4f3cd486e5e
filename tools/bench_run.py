#!/usr/bin/env python3
"""Benchmark: the servo loop inside a real run, against the cycle clock alone, in the same run.

Runs, each in a process of its own as a user would: `orthoglide bench scheduler` (the
cycle clock alone, the baseline), then the paper job end to end on the embedded default
(the local bus, the simulated drives in their own process, the servo loop in its own):
plain, with a CPU hog on every core but the servo's, and with a control client polling
the status at 50 Hz (`orthoglide ctl RUN status 50`). Prints, per case, the loop's
lateness p50 / p99 / p99.9 / max, late and missed cycles, and the servo process's CPU
per cycle and share of a core (from the run's summary.json). The clock alone runs as
the job's machine file runs the servo loop (its `servo` settings: the core kept awake or
not, the busy tail); `--keep-core-awake` runs a copy of the job whose machine file keeps
it awake. The goals (issues 18 and 14): p99 and p99.9 within 2x the clock alone, p99
under 10 us, no missed cycle, under 0.3 of a core; the status client costs the loop
under 5 us at p99. Asserts nothing.
Usage: tools/bench_run.py [--job JOB] [--keep-core-awake] [--no-hog] [--no-client]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from orthoglide.config.job import load_job
from orthoglide.config.machine import Servo
from orthoglide.data import shipped

GOALS = {"p99 us": 10.0, "times clock": 2.0, "cores": 0.3, "client us": 5.0}


def orthoglide(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "orthoglide", *args], capture_output=True, text=True, **kw)


def clock_alone(cycles: int, servo: Servo) -> dict:
    """`orthoglide bench scheduler` with the servo loop's settings."""
    options = ["--keep-core-awake"] * servo.keep_core_awake
    if servo.busy_tail is not None:
        options += ["--busy-tail", repr(servo.busy_tail)]
    done = orthoglide("bench", "scheduler", "--cycles", str(cycles), "--json", *options, check=True)
    figures = json.loads(done.stdout)
    return figures["project"]


def hog(core: int) -> None:
    os.sched_setaffinity(0, {core})
    while True:
        pass


def run(job: str, log: Path, client: bool) -> dict:
    """The job end to end; with `client`, `orthoglide ctl LOG status 50` while it runs."""
    command = subprocess.Popen([sys.executable, "-m", "orthoglide", "run", job, "--log", str(log)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    watcher = None
    if client:
        end = time.monotonic() + 60
        while not (log / "control.sock").exists() and command.poll() is None and time.monotonic() < end:
            time.sleep(0.05)
        watcher = subprocess.Popen([sys.executable, "-m", "orthoglide", "ctl", str(log), "status", "50"],
                                   stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    _, err = command.communicate(timeout=600)
    lines = 0
    if watcher is not None:
        watcher.terminate()
        lines = watcher.communicate()[0].count("\n")
    if command.returncode != 0:
        raise SystemExit(f"orthoglide run failed ({command.returncode}): {err.strip().splitlines()[-1:]}")
    summary = json.loads((log / "summary.json").read_text())
    figures = dict(summary["timing"], **{k: summary["servo"][k] for k in ("cpu_per_cycle_us", "cores", "process",
                                                                            "core_kept_awake", "busy_tail_us")})
    figures["status lines"] = lines
    return figures


def awake_copy(job: str, directory: Path) -> str:
    """A copy of the job whose machine file keeps the servo's core awake."""
    machine = Path(load_job(job).machine.file)
    text = yaml.safe_load(machine.read_text())
    text.setdefault("servo", {})["keep_core_awake"] = True
    (directory / "machine.yaml").write_text(yaml.safe_dump(text))
    job_text = yaml.safe_load(Path(job).read_text())
    job_text["machine"] = "machine.yaml"
    copy = directory / Path(job).name
    copy.write_text(yaml.safe_dump(job_text))
    return str(copy)


def row(name: str, f: dict) -> str:
    cpu = f"{f['cpu_per_cycle_us']:9.1f} {f['cores']:6.3f}" if "cores" in f else f"{'-':>9} {'-':>6}"
    return (f"{name:34} {f['p50_us']:8.2f} {f['p99_us']:8.2f} {f['p99_9_us']:9.2f} {f['max_us']:9.1f} "
            f"{f['late']:6d} {f['missed']:7d} {cpu} {f.get('spin_us', float('nan')):6.1f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--job", default=str(shipped("jobs/paper-circle.yaml")))
    parser.add_argument("--keep-core-awake", action="store_true", help="the job's machine file with servo.keep_core_awake")
    parser.add_argument("--no-hog", action="store_true")
    parser.add_argument("--no-client", action="store_true")
    args = parser.parse_args()
    cores = sorted(os.sched_getaffinity(0))
    cases = []
    with tempfile.TemporaryDirectory() as tmp:
        if args.keep_core_awake:
            args.job = awake_copy(args.job, Path(tmp))
        servo = load_job(args.job).machine.servo
        base = clock_alone(10_000, servo)
        cases.append(("clock alone (baseline)", base))
        cases.append(("run", run(args.job, Path(tmp) / "run", client=False)))
        if not args.no_client:
            cases.append(("run, status client at 50 Hz", run(args.job, Path(tmp) / "client", client=True)))
        if not args.no_hog and len(cores) > 1:
            hogs = [multiprocessing.Process(target=hog, args=(c,), daemon=True) for c in cores[:-1]]
            for h in hogs:
                h.start()
            try:
                cases.append(("clock alone, CPU hog", clock_alone(10_000, servo)))
                cases.append(("run, CPU hog on the other cores", run(args.job, Path(tmp) / "hog", client=False)))
            finally:
                for h in hogs:
                    h.kill()
    print(f"{'case':34} {'p50 us':>8} {'p99 us':>8} {'p99.9 us':>9} {'max us':>9} {'late':>6} {'missed':>7} "
          f"{'cpu/cycle':>9} {'cores':>6} {'spin':>6}")
    for name, figures in cases:
        print(row(name, figures))
    plain = dict(cases)["run"]
    print(f"\nrun against the clock alone: p99 {plain['p99_us'] / base['p99_us']:.1f}x, "
          f"p99.9 {plain['p99_9_us'] / base['p99_9_us']:.1f}x (goal within {GOALS['times clock']:g}x)")
    print(f"goals: p99 < {GOALS['p99 us']:g} us, 0 missed, < {GOALS['cores']:g} of a core; "
          f"the servo loop {'in a process of its own' if plain['process'] else 'in a thread'}, its core "
          f"{'kept awake' if plain['core_kept_awake'] else 'left its idle states'}, busy tail "
          f"{plain['busy_tail_us']:g} us")
    if "run, status client at 50 Hz" in dict(cases):
        client = dict(cases)["run, status client at 50 Hz"]
        print(f"status client: {client['status lines']} lines; p99 {client['p99_us'] - plain['p99_us']:+.2f} us "
              f"against the plain run (goal under {GOALS['client us']:g} us)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
