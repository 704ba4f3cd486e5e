"""Running a job on the machine: validate it whole, bring the drives up, stream, bring them down.

The order is the safety argument:
  1. every pre-run check (`orthoglide.run.checks`, the list `orthoglide check` prints)
     passes from the machine's home pose before any bus is opened;
  2. the drives are reset and configured (nothing enabled), their actual positions read;
  3. the checks run again from those positions (only the approach move differs), and
     the targets they validated, in counts, are the ones the loop sends;
  4. only then are the drives enabled and the servo loop started;
  5. whatever happens, the drives are disabled and the run log is closed.

The servo side (bring-up, the loop, bring-down) owns the bus in a process of its own
(`orthoglide.servo.process`); this process plans, validates, produces the setpoints,
writes the run log and forwards stop requests. With the machine file's
`simulated_drives`, three simulated drives answer on the bus from a process of their
own, so a new user sees the whole job run with nothing attached; otherwise the drives
are whatever answers on the channel: real ones, or `orthoglide sim-drives`. With
python-can's `virtual` bus (whose frames stay in one process) the servo side and the
simulated drives run in threads of this process.
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import threading
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import can
import numpy as np

from orthoglide.config.job import Job
from orthoglide.config.machine import Machine
from orthoglide.drivers import localbus
from orthoglide.drivers.busload import BusLoadError
from orthoglide.drivers.outputs import event_writes, output_write_words
from orthoglide.drivers.sim_drive import SimulatedDrives, SimulatedDrivesProcess
from orthoglide.run.checks import StreamCheck, bus_load, bus_load_fact, check_job, tool_event_cycles
from orthoglide.run.producer import Producer, ProducerError
from orthoglide.run.control import CommandQueue, ControlError, ControlServer, slot_status
from orthoglide.run.keys import Keys
from orthoglide.servo.clock import busy_tail_for, core_kept_awake, servo_core
from orthoglide.servo.feed import SETPOINT
from orthoglide.servo.operate import COMMAND, PAUSE, STATUS, Code, pause_table, pause_words
from orthoglide.servo.loop import AxisChecks, LoopResult, Outcome
from orthoglide.servo.process import (ServoProcess, ServoSpec, ServoThread, drive_group,
                                      open_bus, stop_all)
from orthoglide.servo.runlog import CAPTURE_FRAMES, FRAME, RunLog
from orthoglide.servo.shared import Ring, Slot
from orthoglide.servo.state import CycleRecords, Watch
from orthoglide.stream import setpoints as sp
from orthoglide.stream.rate import RateLimits, rate_limits, stream_peaks
from orthoglide.stream.validate import decode, encode

log = logging.getLogger(__name__)

#: The interfaces a fresh process knows (python-can's own and those of installed packages'
#: entry points), less `virtual`, whose frames stay in one process: the servo side runs
#: in a process of its own on these, and in a thread of this one on any other (such as an
#: interface the program registered at run time, which a spawned process would not know).
CROSS_PROCESS = frozenset(can.interfaces.BACKENDS) - {"virtual"}

PROGRESS_PERIOD = 0.25        # s between two calls of the progress callback
STATE_RING_SECONDS = 10.0     # of cycles the state ring holds: how far the run log's writer may lag
SETPOINT_RING_SECONDS = 5.0   # of cycles the producer keeps ahead of the loop (a chunk takes < 1 s to make)
RECEIVE_POLL = 0.005          # s: how often the main thread forwards requests while it waits
FINISH_TIMEOUT = 10.0         # s the servo side has to end after the run before it is killed
LATE_THRESHOLD = 0.1          # of a cycle: a release later than this is late (as the cycle clock counts)


class RunRefused(Exception):
    """The job was refused before any drive was enabled (exit status 2)."""


class RunFailed(Exception):
    """The run stopped on a fault, or the drives could not be brought up (exit status 1)."""


@dataclass(frozen=True)
class RunResult:
    loop: LoopResult
    check: StreamCheck | None           # a job's: what was validated and sent (the rows are in setpoints.csv)
    log_dir: Path
    stop_signal: int | None = None      # the signal that asked for the stop, if one did
    stream: sp.Setpoints | None = None  # a move's, whole


Progress = Callable[[int, int, np.ndarray, int, int], None]   # (cycles, total, worst error m, late, missed)


def home_counts_of(machine: Machine, pose: np.ndarray | None = None) -> list[int]:
    """Drive counts of a pose (default: the machine's home): where simulated drives power up."""
    pose = machine.home if pose is None else pose
    if pose is None:
        pose = (machine.lower + machine.upper) / 2
    return [int(c) for c in encode(machine, np.asarray(pose, dtype=float)[None])[0]]


def run_job(job: Job, *, interface: str, channel: str, log_dir: str | Path, progress: Progress | None = None,
            realtime: bool = True, simulated: SimulatedDrives | None = None, keys: int | None = None,
            optional_stop: bool = False) -> RunResult:
    """Run the job; `RunRefused` before anything moves, `RunFailed` on a fault.

    Step 1 here, steps 2 to 5 in `run_stream`, with the job's stream checked again from
    where the drives are and regenerated chunk by chunk by the `Producer`. The job pauses
    at its M0 and M6, and at its M1 if `optional_stop` or the job's `optional_stop`.
    """
    machine = job.machine
    # home as drives standing there report it (whole counts): where they usually are
    home = None if machine.home is None else decode(machine, np.array([home_counts_of(machine)]))[0]
    report = check_job(job, home)                                 # 1: before any bus is opened
    if not report.ok:
        raise RunRefused("; ".join(report.problems))

    def prepare(pose: np.ndarray, ring: Ring, write, stop) -> Prepared:
        # 3: from where the drives are; at home to the count that is the check already made
        # (the same job from the same pose: the same stream, bit for bit)
        again = report if home is not None and np.array_equal(pose, home) else check_job(job, pose)
        if not again.ok:
            raise RunRefused("; ".join(again.problems))
        check = again.check
        pauses = pause_table(check.path_start, check.events, check.cycles, optional_stop or job.optional_stop)
        facts = {"tool_events": _tool_events(check, machine), "path_start_cycle": check.path_start,
                 "stream_cycles": check.cycles, "time_scale": check.time_scale,
                 "pauses": [{"row": int(p["row"]), "reason": pause_words(p["pause"], p["tool"])} for p in pauses]}
        return Prepared(check.first_targets, Producer.of_job(ring, job, pose, check, write, stop), again.rate,
                        facts, check=check, pauses=pauses,
                        events=tuple((cycle, event.kind) for cycle, _, event in tool_event_cycles(check)))

    start = machine.home if machine.home is not None else report.check.first_pose
    return run_stream(machine, prepare, interface=interface, channel=channel, log_dir=log_dir,
                      summary={"job": str(Path(job.file).resolve())}, power_on=start, progress=progress,
                      realtime=realtime, simulated=simulated, keys=keys)


@dataclass
class Prepared:
    """What `run_stream` streams, made once the drives' pose is known: validated whole, produced in a window."""

    first_targets: np.ndarray          # (axes,) counts: must be where the drives are
    producer: Producer
    rate: RateLimits                   # what hold, resume and override may do on it
    facts: dict                        # for the run's summary
    check: StreamCheck | None = None
    stream: sp.Setpoints | None = None
    pauses: np.ndarray = field(default_factory=lambda: np.zeros(0, PAUSE))   # where the loop waits for resume
    events: tuple[tuple[int, str], ...] = ()   # (stream row, kind) of the tool events, for the wired outputs


#: From the drives' actual pose (m), the ring to fill, where the rows are recorded and how
#: to ask for a stop: what to stream, or `RunRefused`.
Prepare = Callable[[np.ndarray, Ring, Callable, Callable], Prepared]


def prepared_stream(stream: sp.Setpoints, targets: np.ndarray, ring: Ring, write, stop, machine: Machine) -> Prepared:
    """A short stream validated whole (a move) as what `run_stream` streams."""
    rate = rate_limits(stream_peaks(stream.position, stream.cycle_time), machine)
    return Prepared(targets[0], Producer.of_stream(ring, stream, targets, write, stop), rate,
                    {"stream_cycles": len(targets)}, stream=stream)


def run_stream(machine: Machine, prepare: Prepare, *, interface: str, channel: str, log_dir: str | Path,
               summary: dict, power_on: np.ndarray, progress: Progress | None = None, realtime: bool = True,
               simulated: SimulatedDrives | None = None, keys: int | None = None) -> RunResult:
    """Steps 2 to 5 for any stream (a job's, a move's): the drives configured, every axis that
    needs homing referenced, `prepare` from the drives' pose, its first targets those positions,
    then enable, loop, bring down. `summary` starts the run's summary; simulated drives power
    up at `power_on` (m).

    The servo side (`orthoglide.servo.process`) owns the bus: in a process of its own,
    or, on the `virtual` bus, in a thread of this one. On the virtual bus the simulated
    drives are started here, unless the caller passes its own started `simulated`
    drives (tests do, to inject faults); with `bus.simulated_drives` on a bus that
    crosses processes, they run in a process of their own. `progress` is called from a
    thread of its own about every `PROGRESS_PERIOD` while the loop runs. While it runs, the
    control channel (`control.sock` in the log directory) takes hold, resume, override,
    stop and E-stop, and so do the keys of the terminal `keys` (a file descriptor) if given.
    """
    log_dir = Path(log_dir)
    arguments = bus_arguments(machine, interface, channel)
    summary = {**summary, "machine": str(Path(machine.file).resolve()), "bus": arguments,
               "outcome": Outcome.REFUSED.value, "reason": "the run did not start"}
    cycle = machine.motion.cycle_time
    with ExitStack() as stack:
        shared = stack.enter_context(_Shared(_capacity(cycle), int(SETPOINT_RING_SECONDS / cycle)))
        requests = _Requests(shared)
        runlog = RunLog(log_dir, shared.records, on_failure=requests)   # a log that cannot be written stops the job
        runlog.capture(shared.frames, channel)
        stack.callback(lambda: runlog.close(summary))
        if interface == "virtual" and simulated is None:
            drives = SimulatedDrives(interface, channel, [d.node_id for d in machine.drives],
                                     positions=home_counts_of(machine, power_on), eds=[d.eds for d in machine.drives])
            drives.start()
            stack.callback(drives.stop)
        elif simulated_here(machine, interface, channel):
            stack.enter_context(SimulatedDrivesProcess(interface, channel, [d.node_id for d in machine.drives],
                                                       positions=home_counts_of(machine, power_on),
                                                       eds=[str(d.eds) for d in machine.drives]))
        in_process = interface in CROSS_PROCESS and simulated is None
        core = servo_core() if in_process else None
        # the core stays awake until the servo process is done (`_finish` runs first)
        awake = (core is not None and realtime and machine.servo.keep_core_awake
                 and stack.enter_context(core_kept_awake(core)))
        spec = ServoSpec(machine, arguments, _axis_checks(machine), *shared.names, realtime=realtime, core=core,
                         busy_tail_s=busy_tail_for(awake, machine.servo.busy_tail))
        servo = (ServoProcess if in_process else ServoThread)(spec)
        stack.callback(_finish, servo, machine, arguments, summary)
        kind, *said = _receive(servo)
        if kind == "unreachable":
            raise can.CanInitializationError(said[0])
        if kind == "frames":
            summary["bus_load"] = bus_load_fact(machine, said[0])    # the figure `check` gave, from the drives' EDS
            try:
                bus_load(machine, said[0])
            except BusLoadError as exc:
                servo.conn.send(("refuse",))
                raise RunRefused(str(exc)) from None
            kind, *said = _receive(servo)
        if kind != "configured":                                    # 2: nothing enabled yet
            _failed(summary, kind, said)
        counts, unreferenced = said
        pose = decode(machine, counts[None])[0]
        summary["start_pose"] = pose
        runlog.open_setpoints()
        try:
            if unreferenced:
                raise RunRefused(f"{', '.join(unreferenced)} not referenced: home "
                                 f"{'it' if len(unreferenced) == 1 else 'them'} first (orthoglide home "
                                 f"{' '.join(unreferenced)})")
            prepared = prepare(pose, shared.setpoints, runlog.write_setpoints, requests)   # 3: from the drives' pose
            if np.any(prepared.first_targets != counts):
                raise RunRefused(f"first targets {prepared.first_targets.tolist()} differ from "
                                 f"the drives' positions {counts.tolist()}")
            summary.update(prepared.facts)
            runlog.start()                                        # feedback flushed as it comes
            stack.enter_context(prepared.producer)                # the ring filled before the loop starts
        except (RunRefused, ProducerError) as exc:
            summary.update(reason=f"refused from the drives' positions: {exc}")
            servo.conn.send(("refuse",))
            raise RunRefused(f"from the drives' positions: {exc}") from None
        servo.conn.send(("go", prepared.producer.total, prepared.rate, prepared.pauses,   # 4: enable and stream
                         prepared.events))
        with _signals(requests), _reporting(progress, shared.records, prepared.producer.total, machine), \
                _operating(log_dir, requests, shared, prepared.rate.ceiling, keys):
            kind, *said = _receive(servo, requests)
        if kind != "result":
            _failed(summary, kind, said)
        result, faults, retries, cpu = said
        if runlog.failure is not None:                            # stopped by the log's failure: a fault
            result = dataclasses.replace(result, outcome=Outcome.FAULT)
        summary.update(outcome=result.outcome.value, reason=result.reason, cycles=result.cycles,
                       stop_cycle=result.stop_cycle, worst_following_error_m=result.worst_following_error,
                       timing=result.timing, faults=faults, send_retries=retries,
                       servo={"process": in_process, "core": core, "core_kept_awake": awake,
                              "busy_tail_us": spec.busy_tail_s * 1e6, "cpu_s": cpu,
                              "cpu_per_cycle_us": cpu / max(result.cycles, 1) * 1e6,
                              "cores": cpu / max(result.cycles * cycle, 1e-9)})
        for pause, taken in zip(summary.get("pauses", ()), result.paused_at):
            pause["paused_at_cycle"] = int(taken) if taken >= 0 else None
            if taken >= 0:
                log.info("paused at cycle %d (stream row %d): %s", taken, pause["row"], pause["reason"])
    if result.outcome is Outcome.FAULT:
        raise RunFailed(result.reason)
    return RunResult(result, prepared.check, log_dir, requests.signal, prepared.stream)


def _failed(summary: dict, kind: str, said: list) -> None:
    """The servo side failed (its reason) or died: the run is a fault."""
    reason = said[0] if kind == "failed" else "the servo process died"
    summary.update(outcome=Outcome.FAULT.value, reason=reason)
    raise RunFailed(reason)


def _receive(servo, requests: _Requests | None = None) -> tuple:
    """The servo side's next message; its log records are logged here meanwhile, and requests forwarded."""
    while True:
        if servo.conn.poll(RECEIVE_POLL):
            try:
                message = servo.conn.recv()
            except (EOFError, OSError):
                return ("died",)
            if message[0] == "log":
                record = logging.makeLogRecord(message[1])
                logging.getLogger(record.name).handle(record)
                continue
            return message
        if requests is not None:
            requests.forward()
        if not servo.alive() and not servo.conn.poll(0):
            return ("died",)


def _finish(servo, machine: Machine, arguments: dict, summary: dict) -> None:
    """After the run, or whatever ended it: the servo side is done, or told to be, or its drives rescued."""
    if servo.alive():
        try:
            servo.conn.send(("refuse",))          # it may be waiting for the verdict
        except OSError:
            pass
        servo.join(FINISH_TIMEOUT)
    if servo.alive() or servo.exitcode not in (None, 0):
        reason = (f"the servo process ended with exit code {servo.exitcode}" if not servo.alive()
                  else "the servo side did not end")
        log.error("%s: bringing the drives down over a new connection", reason)
        summary.update(outcome=Outcome.FAULT.value, reason=summary.get("reason") if
                       summary.get("outcome") == Outcome.FAULT.value else reason)
        servo.kill()
        _rescue(machine, arguments)


def _rescue(machine: Machine, arguments: dict) -> None:
    """Quick stop and disable every drive over a new connection (the servo side's died with it)."""
    try:
        bus = open_bus(arguments)
    except can.CanError as exc:
        log.error("cannot reach the drives to stop them: %s", exc)
        return
    try:
        with drive_group(machine, bus) as group:
            stop_all(group)
    finally:
        bus.shutdown()


class _Shared:
    """The run's shared memory, created before the servo side starts and freed after it ended."""

    def __init__(self, records: int, setpoints: int):
        self.records = CycleRecords(records)
        self.frames = Ring(FRAME, CAPTURE_FRAMES)
        self.setpoints = Ring(SETPOINT, setpoints)
        self.commands = Slot(COMMAND)
        self.status = Slot(STATUS)

    @property
    def names(self) -> tuple:
        return ((self.records.name, self.records.capacity), (self.frames.name, self.frames.capacity),
                (self.setpoints.name, self.setpoints.capacity), self.commands.name, self.status.name)

    def __enter__(self) -> _Shared:
        return self

    def __exit__(self, *exc) -> None:
        for block in (self.frames, self.setpoints, self.commands, self.status):
            block.close()
        self.records.close()


class _Requests:
    """Every command for the servo, from any thread, written into the command slot by the main thread.

    Signal handlers, the run log's thread, the producer, the control channel and the keys
    only append (`__call__` for a stop, `submit` for any command); `forward`, from the main
    thread, writes them into the slot one at a time (`CommandQueue`: the next once the
    servo echoed the last). The first stop holds on the path and ends the job; a second
    signal during it is an abort, as on a fault.
    """

    def __init__(self, shared: _Shared):
        status = np.zeros((), STATUS)

        def echoed() -> int:
            return int(status["echo"]) if shared.status.read(status) >= 0 else -1
        self.queue = CommandQueue(shared.commands, echoed)
        self.first: str | None = None
        self.signal: int | None = None
        self._stops: list[tuple[str, int | None]] = []

    def __call__(self, reason: str, signum: int | None = None) -> None:
        self._stops.append((reason, signum))

    def submit(self, code: Code, value: float = 0.0) -> None:
        self.queue.submit(code, value)

    def forward(self) -> None:
        while self._stops:
            reason, signum = self._stops.pop(0)
            if self.first is None:
                self.first, self.signal = reason, signum
                self.queue.submit(Code.STOP, 0.0, reason, signum)
            elif signum is not None:
                self.queue.submit(Code.ABORT, 0.0, f"{reason} again during the controlled stop ({self.first})")
        written = self.queue.forward()
        if written is not None:
            log.info("command to the servo: %s %g (number %d)", written[0].name.lower(), written[1],
                     self.queue.written)


@contextmanager
def _operating(log_dir: Path, requests: _Requests, shared: _Shared, ceiling: float, keys: int | None):
    """The control channel, and the terminal's keys if given, for as long as the loop runs."""
    status = slot_status(shared.status)
    with ExitStack() as stack:
        try:
            stack.enter_context(ControlServer(log_dir, requests.submit, status, ceiling=ceiling))
        except ControlError as exc:
            log.warning("no control channel: %s", exc)
        if keys is not None:
            stack.enter_context(Keys(keys, requests.submit, status, ceiling=ceiling))
        yield


def _tool_events(check: StreamCheck, machine: Machine) -> list[dict]:
    """The job's tool events at their cycles and the output writes they make, for the summary and events.log."""
    events = []
    timed = tool_event_cycles(check)
    for (cycle, at, event), frames in zip(timed, event_writes([o.output for o in machine.outputs],
                                                              [event.kind for _, _, event in timed])):
        writes = [output_write_words(msg) for msg in frames]
        log.info("tool event at cycle %d (t = %.3f s): %s%s%s", cycle, at, event.kind,
                 "" if event.value is None else f" {event.value:g}", "".join(f"; {w}" for w in writes))
        events.append({"cycle": cycle, "t": at, "kind": event.kind, "value": event.value, "line": event.line,
                       "outputs": writes})
    return events


def simulated_here(machine: Machine, interface: str, channel: str) -> bool:
    """Whether this run starts simulated drives in a process of their own: the machine file asks
    for them (`bus.simulated_drives`) on the local bus, its own interface (on any other the
    drives are whatever answers: real ones, or `orthoglide sim-drives`), and nothing is on the
    channel yet (an `orthoglide sim-drives --bus local` keeps its drives, and their positions,
    between commands)."""
    return (interface == "local" == machine.bus.interface and machine.bus.simulated_drives
            and not localbus.occupied(str(channel)))


def bus_arguments(machine: Machine, interface: str, channel: str | int) -> dict:
    """What `can.Bus` is opened with: the machine file's bitrate, and its `options` when the
    interface is the machine file's own (another interface, from --bus, gets none)."""
    options = machine.bus.options if interface == machine.bus.interface else {}
    return {"interface": interface, "channel": channel, "bitrate": machine.bus.bitrate, **options}


def _axis_checks(machine: Machine) -> AxisChecks:
    return AxisChecks(tuple(j.name for j in machine.joints), np.array([d.counts_per_meter for d in machine.drives]),
                      np.array([d.following_error for d in machine.drives]), machine.bus.feedback_timeout_cycles,
                      np.array([d.fatal_status_mask for d in machine.drives], np.uint16))


def _capacity(cycle: float) -> int:
    """Rows of the state ring: the run log's writer may fall this far behind before the job stops."""
    return int(STATE_RING_SECONDS / cycle)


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

    def __init__(self, stop: _Requests):
        self.stop = stop
        self.previous = {}

    def __enter__(self):
        for signum, name in ((signal.SIGINT, "interrupted (SIGINT)"), (signal.SIGTERM, "terminated (SIGTERM)")):
            self.previous[signum] = signal.signal(signum, lambda *_, n=name, s=signum: self.stop(n, s))
        return self

    def __exit__(self, *exc):
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)
