"""Running a job on the machine: validate it whole, bring the drives up, stream, bring them down.

The order is the safety argument:
  1. the job is planned and its setpoint stream validated from the machine's home pose,
     and the bus load checked, before any bus is opened;
  2. the drives are reset and configured (nothing enabled), their actual positions read;
  3. the stream is generated and validated again from those positions (only the approach
     move differs), and encoded, every target checked against the joint limits once more;
  4. only then are the drives enabled and the servo loop started;
  5. whatever happens, the drives are disabled and the run log is closed.

With the `virtual` bus, three simulated drives run in this process on the same channel,
so a new user sees the whole job run with nothing attached; with `socketcan`, the drives
are whatever answers on the channel: real ones, or `orthoglide sim-drives`.
"""

from __future__ import annotations

import gc
import logging
import signal
import sys
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from orthoglide.drivers.drive import DriveError, DriveGroup
from orthoglide.drivers.scaling import to_counts, to_meters
from orthoglide.drivers.sim_drive import SimulatedDrives

from orthoglide.stream import setpoints as sp
from orthoglide.config.job import Job
from orthoglide.config.machine import Machine
from orthoglide.plan.planner import PlanError, plan_job
from orthoglide.run.checks import bus_load
from orthoglide.servo.runlog import RunLog
from orthoglide.servo.clock import realtime_restore, realtime_setup
from orthoglide.servo.loop import LoopResult, ServoLoop, StopRequest, joint_counts

log = logging.getLogger(__name__)


class RunRefused(Exception):
    """The job was refused before any drive was enabled (exit status 2)."""


class RunFailed(Exception):
    """The run stopped on a fault, or the drives could not be brought up (exit status 1)."""


@dataclass(frozen=True)
class RunResult:
    loop: LoopResult
    stream: sp.Setpoints
    log_dir: Path


def validated_stream(job: Job, start_pose: np.ndarray | None, plan=None) -> sp.Setpoints:
    """Plan, generate and validate; `RunRefused` with the reason when anything fails."""
    try:
        plan = plan or plan_job(job)
        stream = sp.generate(job, start_pose, plan)
        sp.validate(stream, job.machine)
        joint_counts(job.machine, stream.position)
    except (PlanError, sp.SetpointError, ValueError) as exc:
        raise RunRefused(str(exc)) from None
    return stream


def home_counts_of(machine: Machine, pose: np.ndarray | None = None) -> list[int]:
    """Drive counts of a pose (default: the machine's home): where simulated drives power up."""
    pose = machine.home if pose is None else pose
    if pose is None:
        pose = (machine.lower + machine.upper) / 2
    return [int(to_counts(pose[axis], d.counts_per_meter, d.sign, d.offset))
            for axis, d in enumerate(machine.drives)]


def run_job(job: Job, *, interface: str, channel: str, log_dir: str | Path, progress=None,
            realtime: bool = True, simulated: SimulatedDrives | None = None) -> RunResult:
    """Run the job; `RunRefused` before anything moves, `RunFailed` on a fault.

    On the virtual bus the simulated drives are started here, unless the caller passes
    its own started `simulated` drives (tests do, to inject faults).
    """
    machine = job.machine
    try:
        bus_load(job)
    except ValueError as exc:
        raise RunRefused(str(exc)) from None
    try:
        plan = plan_job(job)
    except PlanError as exc:
        raise RunRefused(str(exc)) from None
    validated_stream(job, machine.home, plan)                    # 1: before any bus is opened
    stop = StopRequest()
    log_dir = Path(log_dir)
    with ExitStack() as stack:
        runlog = RunLog(log_dir, capacity=_capacity(job, plan))
        summary = {"job": job.file, "machine": machine.file, "bus": {"interface": interface, "channel": channel},
                   "outcome": "refused", "reason": "the run did not start"}
        stack.callback(lambda: runlog.close(summary))
        if interface == "virtual" and simulated is None:
            drives = SimulatedDrives(interface, channel, [d.node_id for d in machine.drives],
                                     positions=home_counts_of(machine, machine.home if machine.home is not None else plan.rho[0]))
            drives.start()
            stack.callback(drives.stop)
        runlog.start_capture(interface, channel)
        bus = can.Bus(interface=interface, channel=channel)
        stack.callback(bus.shutdown)
        group = DriveGroup(bus, [d.node_id for d in machine.drives], cycle_time=machine.motion.cycle_time,
                           heartbeat_period=machine.bus.heartbeat_period,
                           following_error_windows=[int(round(d.following_error * d.counts_per_meter))
                                                    for d in machine.drives])
        stack.enter_context(group)
        try:
            counts = group.configure()                            # 2: nothing enabled yet
        except DriveError as exc:
            summary.update(outcome="fault", reason=str(exc))
            raise RunFailed(str(exc)) from None
        pose = np.array([float(to_meters(c, d.counts_per_meter, d.sign, d.offset))
                         for c, d in zip(counts, machine.drives)])
        summary["start_pose"] = pose
        try:
            stream = validated_stream(job, pose, plan)            # 3: from where the drives are
        except RunRefused as exc:
            summary.update(reason=f"refused from the drives' positions: {exc}")
            group.bring_down()
            raise
        loop = ServoLoop(group, machine, stream, runlog, stop, progress)
        targets = loop.targets[:len(stream.position)]
        runlog.write_setpoints(stream.t, stream.position, targets)
        runlog.start()                                            # feedback flushed as it comes
        if np.any(targets[0] != counts):
            # the approach starts at the positions read: the first target must equal them
            raise RunRefused(f"first targets {targets[0].tolist()} differ from the drives' {counts.tolist()}")
        stack.enter_context(_signals(stop))
        try:
            group.enable(counts)                                  # 4
        except DriveError as exc:
            summary.update(outcome="fault", reason=str(exc))
            raise RunFailed(str(exc)) from None
        status = realtime_setup() if realtime else None
        interval = sys.getswitchinterval()
        sys.setswitchinterval(0.0002)       # bus threads get the GIL back within 0.2 ms
        gc.collect()
        gc.disable()                        # no collector pause in the middle of the job
        try:
            result = loop.run()
        finally:
            gc.enable()
            sys.setswitchinterval(interval)
            if status is not None:
                realtime_restore(status)
        try:
            group.bring_down()                                    # 5
        except DriveError as exc:
            log.error("bring-down: %s", exc)
        summary.update(outcome=result.outcome, reason=result.reason, cycles=result.cycles,
                       stop_cycle=result.stop_cycle, path_start_cycle=stream.path_start,
                       stream_cycles=len(stream.position), time_scale=stream.time_scale,
                       worst_following_error_m=result.worst_following_error, timing=result.timing,
                       faults=[str(f) for f in group.faults.log])
    if result.outcome == "fault":
        raise RunFailed(result.reason)
    return RunResult(result, stream, log_dir)


def _capacity(job: Job, plan) -> int:
    """Log rows for the longest the run can take: the path, an approach and a stop."""
    cycle = job.machine.motion.cycle_time
    return int((plan.t[-1] * sp.MAX_TIME_SCALE + 60.0) / cycle)


class _signals:
    """SIGINT and SIGTERM ask the loop for a controlled stop instead of raising."""

    def __init__(self, stop: StopRequest):
        self.stop = stop
        self.previous = {}

    def __enter__(self):
        for signum, name in ((signal.SIGINT, "interrupted (SIGINT)"), (signal.SIGTERM, "terminated (SIGTERM)")):
            self.previous[signum] = signal.signal(signum, lambda *_, n=name: self.stop(n))
        return self

    def __exit__(self, *exc):
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)
