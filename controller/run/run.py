"""Running a job on the machine: validate it whole, bring the drives up, stream, bring them down.

The order is the safety argument:
  1. every pre-run check (`orthoglide.run.checks`, the list `orthoglide check` prints)
     passes from the machine's home pose before any bus is opened;
  2. the drives are reset and configured (nothing enabled), their actual positions read;
  3. the checks run again from those positions (only the approach move differs), and
     the targets they validated, in counts, are the ones the loop sends;
  4. only then are the drives enabled and the servo loop started;
  5. whatever happens, the drives are disabled and the run log is closed.

With the `virtual` bus, three simulated drives run in this process on the same channel,
so a new user sees the whole job run with nothing attached; with `socketcan`, the drives
are whatever answers on the channel: real ones, or `orthoglide sim-drives`.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import signal
import sys
import threading
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import can
import numpy as np

from orthoglide.config.job import Job
from orthoglide.config.machine import Machine
from orthoglide.drivers import cia402 as ds
from orthoglide.drivers import homing
from orthoglide.drivers.drive import DriveError, DriveGroup
from orthoglide.drivers.sim_drive import SimulatedDrives
from orthoglide.drivers.busload import BusLoadError
from orthoglide.run.checks import bus_load, bus_load_fact, check_job, tool_event_cycles
from orthoglide.servo.clock import realtime_restore, realtime_setup
from orthoglide.servo.loop import AxisChecks, LoopResult, Outcome, ServoLoop, StopRequest
from orthoglide.servo.runlog import RunLog
from orthoglide.servo.state import CycleRecords, Watch
from orthoglide.stream import setpoints as sp
from orthoglide.stream.stop import controlled_stop
from orthoglide.stream.validate import decode, encode

log = logging.getLogger(__name__)

HOLD_CYCLES = 20              # cycles the final position is held before the drives are disabled
PROGRESS_PERIOD = 0.25        # s between two calls of the progress callback
LATE_THRESHOLD = 0.1          # of a cycle: a release later than this is late (as the cycle clock counts)


class RunRefused(Exception):
    """The job was refused before any drive was enabled (exit status 2)."""


class RunFailed(Exception):
    """The run stopped on a fault, or the drives could not be brought up (exit status 1)."""


@dataclass(frozen=True)
class RunResult:
    loop: LoopResult
    stream: sp.Setpoints
    log_dir: Path
    stop_signal: int | None = None      # the signal that asked for the stop, if one did


Progress = Callable[[int, int, np.ndarray, int, int], None]   # (cycles, total, worst error m, late, missed)


def home_counts_of(machine: Machine, pose: np.ndarray | None = None) -> list[int]:
    """Drive counts of a pose (default: the machine's home): where simulated drives power up."""
    pose = machine.home if pose is None else pose
    if pose is None:
        pose = (machine.lower + machine.upper) / 2
    return [int(c) for c in encode(machine, np.asarray(pose, dtype=float)[None])[0]]


def run_job(job: Job, *, interface: str, channel: str, log_dir: str | Path, progress: Progress | None = None,
            realtime: bool = True, simulated: SimulatedDrives | None = None) -> RunResult:
    """Run the job; `RunRefused` before anything moves, `RunFailed` on a fault.

    On the virtual bus the simulated drives are started here, unless the caller passes
    its own started `simulated` drives (tests do, to inject faults). `progress` is called
    from a thread of its own about every `PROGRESS_PERIOD` while the loop runs.
    """
    machine = job.machine
    report = check_job(job, machine.home)                         # 1: before any bus is opened
    if not report.ok:
        raise RunRefused("; ".join(report.problems))
    plan = report.plan

    def from_drives(pose: np.ndarray) -> tuple[sp.Setpoints, np.ndarray]:
        again = check_job(job, pose, plan)                        # 3: from where the drives are
        if not again.ok:
            raise RunRefused("; ".join(again.problems))
        return again.stream, again.validation.targets

    return run_stream(machine, from_drives, interface=interface, channel=channel, log_dir=log_dir,
                      capacity=_capacity(job, plan), summary={"job": str(Path(job.file).resolve())},
                      power_on=machine.home if machine.home is not None else plan.rho[0],
                      progress=progress, realtime=realtime, simulated=simulated)


#: From the drives' actual pose (m): the validated stream and its targets in counts, or `RunRefused`.
StreamFrom = Callable[[np.ndarray], tuple[sp.Setpoints, np.ndarray]]


def run_stream(machine: Machine, stream_from: StreamFrom, *, interface: str, channel: str, log_dir: str | Path,
               capacity: int, summary: dict, power_on: np.ndarray, progress: Progress | None = None,
               realtime: bool = True, simulated: SimulatedDrives | None = None) -> RunResult:
    """Steps 2 to 5 for any stream (a job's, a move's): the drives configured, every axis that
    needs homing referenced, `stream_from` the drives' pose, its first targets those positions,
    then enable, loop, bring down. `summary` starts the run's summary; `capacity` is the log's
    rows; simulated drives on the virtual bus power up at `power_on` (m).
    """
    stop = StopRequest()
    log_dir = Path(log_dir)
    records = CycleRecords(capacity)
    with ExitStack() as stack:
        runlog = RunLog(log_dir, records, on_failure=stop)      # a log that cannot be written stops the job
        arguments = bus_arguments(machine, interface, channel)
        summary = {**summary, "machine": str(Path(machine.file).resolve()), "bus": arguments,
                   "outcome": Outcome.REFUSED.value, "reason": "the run did not start"}
        stack.callback(lambda: runlog.close(summary))
        if interface == "virtual" and simulated is None:
            drives = SimulatedDrives(interface, channel, [d.node_id for d in machine.drives],
                                     positions=home_counts_of(machine, power_on), eds=[d.eds for d in machine.drives])
            drives.start()
            stack.callback(drives.stop)
        bus = runlog.start_capture(open_bus(arguments), channel)     # bus.log from this connection
        stack.callback(bus.shutdown)
        group = drive_group(machine, bus)
        frames = group.frames_per_cycle()                   # the figure `check` gave, from the drives' EDS
        summary["bus_load"] = bus_load_fact(machine, frames)
        try:
            bus_load(machine, frames)
        except BusLoadError as exc:
            raise RunRefused(str(exc)) from None
        stack.enter_context(group)
        try:
            counts = group.configure()                            # 2: nothing enabled yet
        except DriveError as exc:
            summary.update(outcome=Outcome.FAULT.value, reason=str(exc))
            raise RunFailed(str(exc)) from None
        try:
            unreferenced = not_referenced(machine, group)
        except DriveError as exc:
            summary.update(outcome=Outcome.FAULT.value, reason=str(exc))
            _stop_all(group)
            raise RunFailed(str(exc)) from None
        pose = decode(machine, counts[None])[0]
        summary["start_pose"] = pose
        try:
            if unreferenced:
                raise RunRefused(f"{', '.join(unreferenced)} not referenced: home "
                                 f"{'it' if len(unreferenced) == 1 else 'them'} first (orthoglide home "
                                 f"{' '.join(unreferenced)})")
            stream, targets = stream_from(pose)                   # 3: from where the drives are
            if np.any(targets[0] != counts):
                raise RunRefused(f"first targets {targets[0].tolist()} differ from "
                                 f"the drives' positions {counts.tolist()}")
        except RunRefused as exc:
            summary.update(reason=f"refused from the drives' positions: {exc}")
            group.bring_down()
            raise RunRefused(f"from the drives' positions: {exc}") from None
        runlog.write_setpoints(stream.t, stream.position, targets)
        summary["tool_events"] = _tool_events(stream)             # logged only: no outputs are wired yet
        runlog.start()                                            # feedback flushed as it comes
        loop = ServoLoop(group, _held(targets),
                         machine.motion.cycle_time, _axis_checks(machine), records, stop,
                         lambda row: stop_targets(machine, stream, row))
        stack.enter_context(_signals(stop))
        try:
            group.enable(counts)                                  # 4
        except DriveError as exc:
            summary.update(outcome=Outcome.FAULT.value, reason=str(exc))
            raise RunFailed(str(exc)) from None
        try:
            with _realtime(realtime), _reporting(progress, records, len(targets) + HOLD_CYCLES, machine):
                result = loop.run()                               # a fault inside is its result
        except BaseException as exc:                              # around it: stop all the same
            reason = f"{type(exc).__name__} around the servo loop: {exc}"
            log.exception("%s", reason)
            summary.update(outcome=Outcome.FAULT.value, reason=reason, cycles=records.done)
            _stop_all(group)
            raise RunFailed(reason) from exc
        try:
            group.bring_down()                                    # 5
        except DriveError as exc:
            log.error("bring-down: %s", exc)
        if runlog.failure is not None:                            # stopped by the log's failure: a fault
            result = dataclasses.replace(result, outcome=Outcome.FAULT)
        summary.update(outcome=result.outcome.value, reason=result.reason, cycles=result.cycles,
                       stop_cycle=result.stop_cycle, path_start_cycle=stream.path_start,
                       stream_cycles=len(stream.position), time_scale=stream.time_scale,
                       worst_following_error_m=result.worst_following_error, timing=result.timing,
                       faults=[str(f) for f in group.faults.log], send_retries=group.send_retries)
    if result.outcome is Outcome.FAULT:
        raise RunFailed(result.reason)
    return RunResult(result, stream, log_dir, stop.signal)


def drive_group(machine: Machine, bus: can.BusABC, watchdog: bool = True) -> DriveGroup:
    """The machine's drives on `bus`, as the machine file configures them (without `watchdog`:
    no controller heartbeat, for what only reads and resets and may end at any time)."""
    return DriveGroup(bus, [d.node_id for d in machine.drives], cycle_time=machine.motion.cycle_time,
                      heartbeat_period=machine.bus.heartbeat_period,
                      following_error_windows=[int(round(d.following_error * d.counts_per_meter))
                                               for d in machine.drives],
                      eds=[d.eds for d in machine.drives], nmt_reset=machine.bus.nmt_reset,
                      controller_node_id=machine.bus.controller_node_id if watchdog else None,
                      controller_heartbeat_period=machine.bus.controller_heartbeat_period)


def not_referenced(machine: Machine, group: DriveGroup) -> list[str]:
    """The joints that need homing and whose drive does not say it is referenced, in the homing
    order (of configured, disabled drives, left in CSP)."""
    names = [d.name for d in machine.drives]
    return [name for name in machine.homing_order
            if not homing.attained(group.drives[names.index(name)], restore=ds.MODE_CYCLIC_SYNCHRONOUS_POSITION)]


def _tool_events(stream: sp.Setpoints) -> list[dict]:
    """The job's tool events at their cycles, for the summary and events.log."""
    events = []
    for cycle, at, event in tool_event_cycles(stream):
        log.info("tool event at cycle %d (t = %.3f s): %s%s", cycle, at, event.kind,
                 "" if event.value is None else f" {event.value:g}")
        events.append({"cycle": cycle, "t": at, "kind": event.kind, "value": event.value, "line": event.line})
    return events


def bus_arguments(machine: Machine, interface: str, channel: str | int) -> dict:
    """What `can.Bus` is opened with: the machine file's bitrate, and its `options` when the
    interface is the machine file's own (another interface, from --bus, gets none)."""
    options = machine.bus.options if interface == machine.bus.interface else {}
    return {"interface": interface, "channel": channel, "bitrate": machine.bus.bitrate, **options}


def open_bus(arguments: dict) -> can.BusABC:
    """`can.Bus(**arguments)`; an argument the interface refuses is a `can.CanInitializationError`."""
    try:
        return can.Bus(**arguments)
    except (TypeError, ValueError) as exc:
        raise can.CanInitializationError(f"{exc}") from None


def stop_targets(machine: Machine, stream: sp.Setpoints, row: int) -> np.ndarray:
    """The controlled stop from the state of stream row `row` (clamped to the stream), then a hold: counts."""
    last = min(max(row, 0), len(stream.position) - 1)
    ramp = controlled_stop(machine, stream.position[last], stream.velocity[last], stream.acceleration[last])
    log.info("controlled stop from stream row %d: %d cycles of ramp", last, len(ramp))
    return _held(encode(machine, ramp))


def _held(counts: np.ndarray) -> np.ndarray:
    """Targets followed by their last row `HOLD_CYCLES` more times: the drives settle before they are disabled."""
    return np.concatenate([counts, np.repeat(counts[-1:], HOLD_CYCLES, axis=0)])


def _axis_checks(machine: Machine) -> AxisChecks:
    return AxisChecks(tuple(j.name for j in machine.joints), np.array([d.counts_per_meter for d in machine.drives]),
                      np.array([d.following_error for d in machine.drives]), machine.bus.feedback_timeout_cycles,
                      np.array([d.fatal_status_mask for d in machine.drives], np.uint16))


def _stop_all(group: DriveGroup) -> None:
    """Quick stop, then disable, every drive that still answers; whatever fails is logged."""
    for step in (group.quick_stop, group.bring_down):
        try:
            step()
        except Exception as exc:
            log.error("%s: %s", step.__name__, exc)


def _capacity(job: Job, plan) -> int:
    """Log rows for the longest the run can take: the path, an approach and a stop."""
    cycle = job.machine.motion.cycle_time
    return int((plan.t[-1] * sp.MAX_TIME_SCALE + 60.0) / cycle)


@contextmanager
def _realtime(wanted: bool):
    """SCHED_FIFO and locked memory if `wanted`, the GIL handed over quickly, no collector pauses."""
    status = realtime_setup() if wanted else None
    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.0002)       # bus threads get the GIL back within 0.2 ms
    gc.collect()
    gc.disable()                        # no collector pause in the middle of the job
    try:
        yield
    finally:
        gc.enable()
        sys.setswitchinterval(interval)
        if status is not None:
            realtime_restore(status)


@contextmanager
def _reporting(progress: Progress | None, records: CycleRecords, total: int, machine: Machine):
    """Call `progress` from a thread of its own while the loop runs, reading what it published."""
    if progress is None:
        yield
        return
    done = threading.Event()
    watch = Watch(records, LATE_THRESHOLD * machine.motion.cycle_time * 1e6)

    def report() -> None:
        while not done.wait(PROGRESS_PERIOD):
            watch.update()
            progress(watch.cycles, total, watch.worst, watch.late, watch.missed)

    thread = threading.Thread(target=report, name="progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()


class _signals:
    """SIGINT and SIGTERM ask the loop for a controlled stop instead of raising."""

    def __init__(self, stop: StopRequest):
        self.stop = stop
        self.previous = {}

    def __enter__(self):
        for signum, name in ((signal.SIGINT, "interrupted (SIGINT)"), (signal.SIGTERM, "terminated (SIGTERM)")):
            self.previous[signum] = signal.signal(signum, lambda *_, n=name, s=signum: self.stop(n, s))
        return self

    def __exit__(self, *exc):
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)
