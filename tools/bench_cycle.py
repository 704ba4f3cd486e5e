#!/usr/bin/env python3
"""Benchmark: the servo cycle's own CPU, repeatably: N cycles of the real loop on the real local bus.

The servo loop as a run builds it (`ServoLoop`, the shipped machine's `DriveGroup` on a
captured local bus, the state ring, the status and command slots, gc off) streams a ramp
to the simulated drives, which answer from a process of their own; the loop runs in this
process with the cycle clock's busy tail off (default), so that the process's CPU over the
loop (user + system, `time.process_time`, as the run's summary measures the servo process)
is the cycle's work plus the clock's sleeping. As in a run, the loop is pinned to the
servo's core (`servo_core`), and with `--keep-core-awake` that core is kept out of its
halting idle states (`core_kept_awake`), as the machine file may ask. The baseline, in the same run before each
loop: the clock alone with the same tail for as many cycles (CPU of this thread). Prints,
per run and as mean and spread over the runs: CPU per cycle of the loop, of the clock
alone, and their difference, the cycle's own Python and system calls. Asserts nothing.
Run it under `py-spy record -r 2000 -f raw -o FILE -- ...` for the cycle function by function.
Usage: tools/bench_cycle.py [--cycles N] [--runs R] [--busy-tail S] [--keep-core-awake]
"""

from __future__ import annotations

import argparse
import gc
import os
import statistics
import sys
import tempfile
import time
import uuid

import numpy as np

from orthoglide.config.machine import load_machine
from orthoglide.data import shipped
from orthoglide.drivers.sim_drive import SimulatedDrivesProcess
from orthoglide.servo.clock import CycleClock, on_servo_core
from orthoglide.servo.feed import SETPOINT, SetpointFeed
from orthoglide.servo.loop import AxisChecks, Outcome, ServoLoop, StopRequest
from orthoglide.servo.operate import COMMAND, STATUS, Operator
from orthoglide.servo.process import drive_group, open_bus
from orthoglide.servo.runlog import CAPTURE_FRAMES, FRAME, CapturedBus
from orthoglide.servo.shared import Ring, Slot
from orthoglide.servo.state import CycleRecords
from orthoglide.stream.rate import Rate

SLOPE = 100          # counts per cycle of the ramp: 1 mm/s at the shipped 1e8 counts/m


def clock_alone(cycle: float, cycles: int, tail: float) -> float:
    """CPU per cycle (us) of the clock alone, this thread's."""
    clock = CycleClock(cycle, capacity=cycles, busy_tail_s=tail)
    cpu = time.thread_time()
    clock.start()
    for _ in range(cycles):
        clock.wait_next()
    return (time.thread_time() - cpu) / cycles * 1e6


def loop_once(machine, channel: str, cycles: int, tail: float) -> float:
    """CPU per cycle (us) of this process over `cycles` cycles of the servo loop."""
    cycle = machine.motion.cycle_time
    frames = Ring(FRAME, CAPTURE_FRAMES)
    ring = Ring(SETPOINT, cycles)
    records = CycleRecords(cycles + 100)
    commands, status = Slot(COMMAND), Slot(STATUS)
    bus = CapturedBus(open_bus({"interface": "local", "channel": channel}), frames)
    try:
        with drive_group(machine, bus) as group:
            counts = group.bring_up()
            try:
                rows = np.zeros(cycles, SETPOINT)
                rows["targets"] = counts[None, :] + SLOPE * np.arange(cycles)[:, None]
                rows["velocity"] = SLOPE / cycle / np.array([d.counts_per_meter for d in machine.drives])
                ring.write(rows)
                checks = AxisChecks(tuple(j.name for j in machine.joints),
                                    np.array([d.counts_per_meter for d in machine.drives]),
                                    np.array([d.following_error for d in machine.drives]),
                                    machine.bus.feedback_timeout_cycles,
                                    np.array([d.fatal_status_mask for d in machine.drives], np.uint16))
                loop = ServoLoop(group, SetpointFeed(ring, cycles), cycle, checks, records, StopRequest(),
                                 lambda targets, *_: np.asarray(targets)[None].copy(),
                                 Operator(Rate(np.array([0.0, 1.0]), 1.0), commands), status, busy_tail_s=tail)
                gc.collect()
                gc.disable()
                try:
                    cpu = time.process_time()
                    result = loop.run()
                    cpu = time.process_time() - cpu
                finally:
                    gc.enable()
                if result.outcome is not Outcome.COMPLETED:
                    raise SystemExit(f"the loop ended {result.outcome}: {result.reason}")
                return cpu / result.cycles * 1e6
            finally:
                group.bring_down()
    finally:
        bus.shutdown()
        for block in (frames, ring, commands, status):
            block.close()
        records.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=5000)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--busy-tail", type=float, default=0.0, help="s (default 0: the cycle's work alone)")
    parser.add_argument("--keep-core-awake", action="store_true", help="keep the loop's core out of its halting idle states")
    args = parser.parse_args()
    machine = load_machine(shipped("machine.yaml"))
    os.environ.setdefault("XDG_RUNTIME_DIR", tempfile.mkdtemp())
    channel = f"bench-{uuid.uuid4().hex[:12]}"
    cycle = machine.motion.cycle_time
    loops, clocks = [], []
    # the drives' process started first, so that it keeps every core
    with SimulatedDrivesProcess("local", channel, [d.node_id for d in machine.drives]), \
            on_servo_core(args.keep_core_awake) as (core, awake):
        for run in range(args.runs):
            clocks.append(clock_alone(cycle, args.cycles, args.busy_tail))
            loops.append(loop_once(machine, channel, args.cycles, args.busy_tail))
            print(f"run {run + 1}: loop {loops[-1]:7.1f} us/cycle, clock alone {clocks[-1]:6.1f}, "
                  f"the cycle's own {loops[-1] - clocks[-1]:7.1f}", flush=True)
    own = [a - b for a, b in zip(loops, clocks)]
    spread = (lambda xs: f"{min(xs):.1f}-{max(xs):.1f}")
    where = "unpinned" if core is None else f"core {core}" + (" kept awake" if awake else ", halting when idle")
    print(f"\n{args.runs} runs of {args.cycles} cycles, {where}, busy tail {args.busy_tail * 1e6:g} us: "
          f"loop mean {statistics.mean(loops):.1f} us/cycle ({spread(loops)}), clock alone "
          f"{statistics.mean(clocks):.1f} ({spread(clocks)}), the cycle's own {statistics.mean(own):.1f} "
          f"({spread(own)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
