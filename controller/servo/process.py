"""The servo side of a run: the one connection to the bus, from bring-up to bring-down.

`serve` opens the bus, configures the drives, reports their positions, and waits for
the main process's verdict on the job from those positions; on "go" it enables them,
runs the `ServoLoop` on the setpoint ring, and brings them down, whatever happened. It
runs in a process of its own (`ServoProcess`: spawned, so it carries none of the
planner's memory; pinned to the last core, which the main process keeps out of its
halting idle states while it runs; SCHED_FIFO and locked memory), where in the
cyclic phase no other Python thread shares its interpreter. With python-can's
`virtual` bus, whose frames do not leave a process, it runs in a thread of the main
process instead (`ServoThread`), with the same code and the same shared memory.

Between the two sides: a pipe for the few messages of the run's phases (and, from a
process, its log records), and the shared memory of `state`, `feed`, `commands` and the
frame ring of `runlog.CapturedBus`, which the loop reads and writes without waiting.
Whatever the servo side meets, it leaves every drive it reached quick-stopped or
disabled; if it dies, the main process brings the drives down over a new connection.
"""

from __future__ import annotations

import gc
import logging
import multiprocessing
import os
import select
import signal
import sys
import threading
import time
from dataclasses import dataclass

import can
import numpy as np

from orthoglide.config.machine import Machine, quick_stop_counts
from orthoglide.drivers.outputs import event_writes
from orthoglide.drivers import cia402 as ds
from orthoglide.drivers import homing
from orthoglide.drivers.drive import DriveError, DriveGroup
from orthoglide.drivers.lifetime import die_with
from orthoglide.servo.clock import BUSY_TAIL_S, lock_memory, realtime_restore, realtime_setup, unlock_memory
from orthoglide.servo.feed import SETPOINT, SetpointFeed
from orthoglide.servo.loop import AxisChecks, ServoLoop, StopRequest
from orthoglide.servo.operate import COMMAND, STATUS, Operator
from orthoglide.servo.runlog import FRAME, CapturedBus
from orthoglide.servo.shared import Ring, Slot
from orthoglide.servo.state import CycleRecords
from orthoglide.stream.rate import Rate, unit_ramp
from orthoglide.stream.stop import controlled_stop, held
from orthoglide.stream.validate import decode, encode

log = logging.getLogger(__name__)

SWITCH_INTERVAL = 0.0002      # s: a thread holding the GIL hands it to the loop within 0.2 ms


@dataclass(frozen=True)
class ServoSpec:
    """Everything the servo side needs, by value or by shared-memory name (picklable)."""

    machine: Machine
    bus: dict                       # can.Bus(**bus)
    checks: AxisChecks
    records: tuple[str, int]        # name, capacity
    frames: tuple[str, int]
    setpoints: tuple[str, int]
    commands: str
    status: str
    realtime: bool
    core: int | None = None         # the core the servo process is pinned to (None: not pinned)
    busy_tail_s: float = BUSY_TAIL_S    # the cycle clock's, for the core's idle states (`core_kept_awake`)


def drive_group(machine: Machine, bus: can.BusABC, watchdog: bool = True) -> DriveGroup:
    """The machine's drives on `bus`, as the machine file configures them (without `watchdog`:
    no controller heartbeat, for what only reads and resets and may end at any time)."""
    return DriveGroup(bus, [d.node_id for d in machine.drives], cycle_time=machine.motion.cycle_time,
                      heartbeat_period=machine.bus.heartbeat_period,
                      following_error_windows=[int(round(d.following_error * d.counts_per_meter))
                                               for d in machine.drives],
                      eds=[d.eds for d in machine.drives], nmt_reset=machine.bus.nmt_reset,
                      controller_node_id=machine.bus.controller_node_id if watchdog else None,
                      controller_heartbeat_period=machine.bus.controller_heartbeat_period,
                      quick_stop_decelerations=[quick_stop_counts(d) for d in machine.drives],
                      outputs=[o.output for o in machine.outputs])


def output_table(machine: Machine, events) -> list[tuple[int, tuple[can.Message, ...]]]:
    """(stream row, writes) of the tool events (row, kind) that switch a wired output, in order."""
    writes = event_writes([o.output for o in machine.outputs], [kind for _, kind in events])
    return [(row, frames) for (row, _), frames in zip(events, writes) if frames]


def not_referenced(machine: Machine, group: DriveGroup) -> list[str]:
    """The joints that need homing and whose drive does not say it is referenced, in the homing
    order (of configured, disabled drives, left in CSP)."""
    names = [d.name for d in machine.drives]
    return [name for name in machine.homing_order
            if not homing.attained(group.drives[names.index(name)], restore=ds.MODE_CYCLIC_SYNCHRONOUS_POSITION)]


def open_bus(arguments: dict) -> can.BusABC:
    """`can.Bus(**arguments)`; an argument the interface refuses is a `can.CanInitializationError`."""
    try:
        return can.Bus(**arguments)
    except (TypeError, ValueError) as exc:
        raise can.CanInitializationError(f"{exc}") from None


def stop_all(group: DriveGroup) -> None:
    """Quick stop, then disable, every drive that still answers; whatever fails is logged."""
    for step in (group.quick_stop, group.bring_down):
        try:
            step()
        except Exception as exc:
            log.error("%s: %s", step.__name__, exc)


def serve(spec: ServoSpec, conn, stop: StopRequest) -> None:
    """The servo side of one run (see the module's docstring); every outcome goes to `conn`."""
    machine = spec.machine
    records = CycleRecords(spec.records[1], spec.records[0])
    frames = Ring.attach(spec.frames[0], FRAME, spec.frames[1])
    ring = Ring.attach(spec.setpoints[0], SETPOINT, spec.setpoints[1])
    commands = Slot.attach(spec.commands, COMMAND)
    status = Slot.attach(spec.status, STATUS)
    # before the heartbeat starts: mlockall holds up the process's other threads while it faults everything in
    locked = spec.realtime and lock_memory()
    bus = group = None
    try:
        try:
            bus = CapturedBus(open_bus(spec.bus), frames)
        except (OSError, can.CanError) as exc:
            conn.send(("unreachable", getattr(exc, "strerror", None) or str(exc)))
            return
        group = drive_group(machine, bus)
        conn.send(("frames", group.frames_per_cycle()))
        with group:
            try:
                counts = group.configure()
                unreferenced = not_referenced(machine, group)
            except DriveError as exc:
                stop_all(group)
                conn.send(("failed", str(exc)))
                return
            conn.send(("configured", counts, unreferenced))
            verdict = conn.recv()
            if verdict[0] != "go":
                group.bring_down()
                return
            total, rate, pauses, events = verdict[1:]    # the validated job's rows, its rate, pauses, tool events
            try:
                group.enable(counts)
            except DriveError as exc:
                conn.send(("failed", str(exc)))
                return
            cycle = machine.motion.cycle_time
            operator = Operator(Rate(unit_ramp(rate, cycle), rate.ceiling), commands)
            per_row = cycle * np.array([d.counts_per_meter * d.sign for d in machine.drives])
            loop = ServoLoop(group, SetpointFeed(ring, total), cycle, spec.checks, records, stop,
                             lambda *state: stop_targets(machine, *state), operator, status, per_row,
                             machine.quick_stop_time, pauses, output_table(machine, events), spec.busy_tail_s)
            with _realtime(spec.realtime):
                cpu = time.process_time()
                result = loop.run()                              # a fault inside is its result
                cpu = time.process_time() - cpu                  # of this process: the loop's alone, in its own
            try:
                group.bring_down()
            except DriveError as exc:
                log.error("bring-down: %s", exc)
            try:
                conn.send(("result", result, [str(f) for f in group.faults.log], group.send_retries, cpu))
            except OSError:                                      # the main process died: the stop was ours
                log.warning("the run ended %s (%s) with the main process gone", result.outcome, result.reason)
    except BaseException as exc:
        reason = f"{type(exc).__name__} in the servo: {exc}"
        log.exception("%s", reason)
        if group is not None:
            stop_all(group)
        try:
            conn.send(("failed", reason))
        except OSError:
            pass
    finally:
        if bus is not None:
            bus.shutdown()
        for block in (frames, ring, commands, status):
            block.close()
        records.close()
        if locked:
            unlock_memory()


def stop_targets(machine: Machine, targets: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray) -> np.ndarray:
    """The joint-space stop from the targets sent last (counts) and the stream's velocity and
    acceleration there, then a hold: counts."""
    ramp = controlled_stop(machine, decode(machine, np.asarray(targets)[None])[0], velocity, acceleration)
    log.info("controlled stop: %d cycles of ramp", len(ramp))
    return held(encode(machine, ramp))


class _realtime:
    """SCHED_FIFO if wanted (`serve` locked the memory before), the GIL handed over quickly
    (where other threads share it: the `ServoThread`), and no collector pause in the middle of the job."""

    def __init__(self, wanted: bool):
        self.wanted = wanted

    def __enter__(self):
        self.status = realtime_setup(memory=False) if self.wanted else None
        self.interval = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL)
        gc.collect()
        gc.disable()

    def __exit__(self, *exc):
        gc.enable()
        sys.setswitchinterval(self.interval)
        if self.status is not None:
            realtime_restore(self.status)


# ------------------------------------------------------------------- the two ways to run it
class ServoThread:
    """`serve` in a thread of this process: for the `virtual` bus, whose frames stay in the process."""

    def __init__(self, spec: ServoSpec):
        self.conn, theirs = multiprocessing.Pipe()
        self.stop = StopRequest()
        self._thread = threading.Thread(target=serve, args=(spec, theirs, self.stop), name="servo", daemon=True)
        self._thread.start()

    def alive(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def kill(self) -> None:
        """A thread cannot be killed: the drives are brought down over another connection."""

    exitcode = None


class ServoProcess:
    """`serve` in a process of its own, pinned to `spec.core` (`servo_core`) if set."""

    def __init__(self, spec: ServoSpec):
        context = multiprocessing.get_context("spawn")
        self.conn, theirs = context.Pipe()
        self._process = context.Process(target=_main, args=(spec, theirs, os.getpid()), name="orthoglide-servo",
                                        daemon=True)
        self._process.start()
        theirs.close()

    def alive(self) -> bool:
        return self._process.is_alive()

    def join(self, timeout: float | None = None) -> None:
        self._process.join(timeout)

    def kill(self) -> None:
        if self._process.is_alive():
            self._process.kill()
            self._process.join()

    @property
    def exitcode(self) -> int | None:
        return self._process.exitcode


def _main(spec: ServoSpec, conn, parent: int) -> None:
    """The servo process: log records go to the main process, signals are the main process's to give."""
    lock = threading.Lock()
    root = logging.getLogger()
    root.handlers[:] = [_PipeHandler(conn, lock)]
    root.setLevel(logging.INFO)
    stop = StopRequest()
    signal.signal(signal.SIGINT, signal.SIG_IGN)       # Ctrl-C reaches the main process, which says stop
    # SIGTERM: the kernel's word that the main process died (PR_SET_PDEATHSIG, which comes again
    # each time the orphan passes to another of the dying process's threads), or a service
    # manager's: the stop on the path, once; Ctrl-C and its repeats reach the main process
    signal.signal(signal.SIGTERM, lambda *_: stop.once("SIGTERM: the main process died or the system is stopping",
                                                       signal.SIGTERM))
    die_with(parent)
    if spec.core is not None:
        os.sched_setaffinity(0, {spec.core})
    serve(spec, _LockedConnection(conn, lock), stop)


class _LockedConnection:
    """The pipe shared by `serve` and the log handler (canopen logs from its own thread)."""

    def __init__(self, conn, lock: threading.Lock):
        self._conn, self._lock = conn, lock

    def send(self, message) -> None:
        with self._lock:
            self._conn.send(message)

    def recv(self):
        return self._conn.recv()


class _PipeHandler(logging.Handler):
    """Log records to the main process; once it is gone, its warnings and errors to stderr,
    as far as that never blocks."""

    def __init__(self, conn, lock: threading.Lock):
        super().__init__()
        self._conn, self._lock = conn, lock
        self._main_gone = False

    def emit(self, record: logging.LogRecord) -> None:
        exc_text = logging.Formatter().formatException(record.exc_info) if record.exc_info else None
        if not self._main_gone:
            state = {"name": record.name, "levelno": record.levelno, "levelname": record.levelname,
                     "msg": record.getMessage(), "args": None, "created": record.created, "msecs": record.msecs,
                     "exc_text": exc_text}
            try:
                with self._lock:
                    self._conn.send(("log", state))
                return
            except OSError:
                self._main_gone = True
        if record.levelno >= logging.WARNING:
            _to_stderr(f"orthoglide servo: {record.levelname.lower()}: {record.getMessage()}\n")


def _to_stderr(line: str) -> None:
    """One line to stderr if it can take it now: a pipe nobody reads must not stop the servo."""
    data = line.encode(errors="replace")[: select.PIPE_BUF]
    try:
        if select.select([], [2], [], 0)[1]:
            os.write(2, data)
    except OSError:
        pass
