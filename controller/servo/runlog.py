"""The run log directory: every frame on the bus, the setpoints, the feedback and a summary.

It exists so that a run can be examined afterwards, also (above all) one that failed:
the capture and the feedback are flushed to disk while the job runs, from a writer
thread that reads what the cyclic loop recorded, so the loop itself does no I/O, and
`close` (always reached through `finally`) writes whatever is left and the summary.

Files:
  bus.log        every frame the controller sent or received, candump's log format
                 (`(time) channel id#data`), in the order it sent and received them,
                 stamped with its clock (`CapturedBus`: the controller's own connection,
                 since PCAN-Basic and others allow one per channel);
  setpoints.csv  the validated stream: t, rho1..3 (m) and the targets in counts;
  feedback.csv   one row per released cycle (one SYNC each), in order: its grid cycle and
                 lateness, what was sent and what came back;
  events.log     the controller's log messages for this run;
  summary.json   the outcome and the figures of the run.
"""

from __future__ import annotations

import json
import logging
import struct
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

import can
import numpy as np

from orthoglide.drivers import localbus
from orthoglide.servo.shared import Ring
from orthoglide.servo.state import COLUMNS, CycleRecords

FLUSH_PERIOD = 0.2            # s between writes of the writer thread
CAPTURE_FRAMES = 1 << 15      # frames the capture holds before the writer must have read them (4.7 s at 1 ms)


RUN_LOG_FILES = ("bus.log", "setpoints.csv", "feedback.csv", "events.log", "summary.json")


def new_run_directory(parent: str | Path, name: str) -> Path:
    """A directory of its own for one run: `parent/name`, else `name-2`, `name-3`, ...

    Each is created exclusively (mkdir fails if it exists), so two runs started in the
    same second never share a directory.
    """
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    for n in range(1, 1000):
        candidate = parent / (name if n == 1 else f"{name}-{n}")
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        return candidate
    raise FileExistsError(17, "999 run logs of that name exist", str(parent / name))


def holds_run_log(directory: str | Path) -> bool:
    """True when `directory` holds any file of a run log (which a new run would overwrite)."""
    return any((Path(directory) / name).exists() for name in RUN_LOG_FILES)


class RunLogError(OSError):
    """A file of the run log could not be written: the run must not go on unrecorded."""


#: A frame as the capture records it: when, which way, and SocketCAN's can_frame (the id with
#: its extended, remote and error flags, the dlc, 8 bytes), so that a burst of packed frames
#: is recorded by copying its bytes.
FRAME = np.dtype([("time", "<f8"), ("received", "u1"), ("pad", "u1", 3),
                  ("id", "<u4"), ("dlc", "u1"), ("pad2", "u1", 3), ("data", "u1", 8)])
_CAN_FRAME_AT = FRAME.fields["id"][1]           # where the can_frame starts in a record
_FRAME_RECORD = struct.Struct("<dB3x" + localbus.FRAME.format.lstrip("<"))   # FRAME, byte for byte


class CapturedBus(can.BusABC):
    """The controller's bus connection, recording every frame it sends and receives for bus.log.

    The capture cannot open a connection of its own (PCAN-Basic allows one per channel,
    and python-can does not echo a connection's own frames to it): this wraps the one
    connection the controller has. A frame is recorded once the bus took it (`send`) or
    handed it over (`recv`), in that order, into `frames`, a shared-memory ring of
    `FRAME` records: nothing is kept per frame, so the cyclic sends stay free of
    allocation, and the run log's writer in the main process reads the ring
    (`FrameReader`); frames it was too slow to read before the ring came round are a
    failure of the run log. Sends and receives of bring-up come from two threads (the
    caller's, canopen's notifier): a lock keeps the ring's one-writer rule, and is held
    across a send, so that a reply the notifier receives meanwhile is recorded after it.
    Where the wrapped bus sends bursts (`send_burst`), so does the capture, recording every
    frame of a burst, in order; where it carries packed frames (`send_frames`, `read_frames`),
    so does the capture, recording a packet's frames with one copy, stamped with one time.
    """

    def __init__(self, bus: can.BusABC, frames: Ring):
        self.bus = bus
        self.channel_info = bus.channel_info
        self._frames = frames
        self._lock = threading.Lock()
        if hasattr(bus, "send_burst"):       # offered only where the bus has it: others send frame by frame
            self.send_burst = self._send_burst
        if hasattr(bus, "send_frames"):
            self.send_frames, self.read_frames = self._send_frames, self._read_frames
        # the ring's records by field, filled in place: a packet's frames with one copy of their bytes
        records = frames.records
        self._ring_frames = records.view(np.uint8).reshape(frames.capacity, FRAME.itemsize)[
            :, _CAN_FRAME_AT:_CAN_FRAME_AT + localbus.FRAME_BYTES]
        self._ring_time, self._ring_received = records["time"], records["received"]
        self._received_into = self._received_frames = None    # the buffer `read_frames` fills, and as (n, 16) bytes
        super().__init__(channel=bus.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        with self._lock:                # a reply received meanwhile is recorded after this frame, not before
            stamp = time.time()
            self.bus.send(msg, timeout)
            self._put(msg, stamp, 0)

    def _send_burst(self, messages: Sequence[can.Message], timeout: float | None = None) -> None:
        with self._lock:
            stamp = time.time()
            self.bus.send_burst(messages, timeout)
            for msg in messages:
                self._put(msg, stamp, 0)

    def _send_frames(self, packet: np.ndarray) -> None:
        """packet: (n, 16) uint8, n can_frames."""
        with self._lock:
            stamp = time.time()
            self.bus.send_frames(packet)
            self._put_frames(packet, stamp, 0)

    def _read_frames(self, out) -> int:
        with self._lock:
            count = self.bus.read_frames(out)
            if count:
                if out is not self._received_into:                # the caller's buffer, viewed once
                    self._received_into = out
                    self._received_frames = np.frombuffer(out, np.uint8).reshape(-1, localbus.FRAME_BYTES)
                self._put_frames(self._received_frames[:count], time.time(), 1)
            return count

    def _put_frames(self, packet: np.ndarray, stamp: float, received: int) -> None:
        """The packet's frames into the ring's next slots, in place: their bytes, stamp and direction."""
        ring, capacity = self._frames, self._frames.capacity
        count = len(packet)
        for first in range(0, count, capacity):            # a packet longer than the ring: its last frames count
            part = packet[first:first + capacity]
            head = ring.reserve(len(part))
            start = head % capacity
            end = min(start + len(part), capacity)
            self._fill(start, end, part[:end - start], stamp, received)
            self._fill(0, len(part) - (end - start), part[end - start:], stamp, received)
            ring.publish(head + len(part))

    def _fill(self, start: int, end: int, frames: np.ndarray, stamp: float, received: int) -> None:
        if end > start:
            self._ring_frames[start:end] = frames
            self._ring_time[start:end] = stamp
            self._ring_received[start:end] = received

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self.bus.recv(timeout)
        if msg is not None:
            self._record(msg, time.time(), 1)
        return msg, True

    def _record(self, msg: can.Message, stamp: float, received: int) -> None:
        with self._lock:
            self._put(msg, stamp, received)

    def _put(self, msg: can.Message, stamp: float, received: int) -> None:
        data = bytes(msg.data[:8])              # CAN FD: the first 8 bytes (the controller sends none)
        cob = (msg.arbitration_id | localbus.EFF * msg.is_extended_id | localbus.RTR * msg.is_remote_frame
               | localbus.ERR * msg.is_error_frame)
        # dlc: the data's length (a reused message may carry a stale one)
        self._frames.pack_one(_FRAME_RECORD, stamp, received, cob, len(data), data)

    def shutdown(self) -> None:
        super().shutdown()              # stops the periodic tasks (the heartbeat) first
        self.bus.shutdown()

    @property
    def state(self) -> can.BusState:
        return self.bus.state


class FrameReader:
    """The run log's side of the frame ring: the frames recorded since the last call, as messages."""

    def __init__(self, frames: Ring, batch: int = 4096):
        self._frames = frames
        self._position = 0
        self._out = np.zeros(batch, FRAME)

    def take(self) -> tuple[list[can.Message], int]:
        """The frames recorded since the last call, and how many were lost (overwritten unread)."""
        messages, lost = [], 0
        while True:
            count, missed = self._frames.read(self._position, self._out)
            lost += missed
            self._position += missed + count
            taken = self._out[:count]
            messages += [can.Message(timestamp=float(t), arbitration_id=int(cob) & 0x1FFFFFFF,
                                     is_extended_id=bool(cob & localbus.EFF), is_remote_frame=bool(cob & localbus.RTR),
                                     is_error_frame=bool(cob & localbus.ERR), is_rx=bool(rx),
                                     dlc=min(int(dlc), 8), data=bytes(data[:dlc]), check=False)
                         for t, rx, cob, dlc, data in zip(taken["time"], taken["received"], taken["id"],
                                                           taken["dlc"], taken["data"])]
            if count < len(self._out) and not missed:
                return messages, lost


class BusCapture(can.CanutilsLogWriter):
    """candump-format bus.log, written in batches by the run log's writer thread.

    A write that fails (a full disk) is reported once to `failed` and the capture stops.
    """

    def __init__(self, path: Path, channel: str, failed: Callable[[str], None]):
        super().__init__(str(path), channel=channel)
        self._failed = failed
        self._broken = False

    def write_batch(self, messages: list[can.Message]) -> None:
        if self._broken or not messages:
            return
        try:
            for msg in messages:
                self.on_message_received(msg)
            self.file.flush()
        except OSError as exc:
            self._broken = True
            self._failed(f"bus.log: {exc.strerror or exc}")


class _EventsHandler(logging.FileHandler):
    """events.log; a record that cannot be written is a failure of the run log, not a stderr trace."""

    def __init__(self, path: Path, failed: Callable[[str], None]):
        super().__init__(path)
        self._failed = failed

    def handleError(self, record: logging.LogRecord) -> None:
        self._failed("events.log: a record could not be written")


class RunLog:
    """One run's directory; the loop's `records` are drained into feedback.csv by a thread.

    A file that cannot be written while the job runs (a full disk, a lost mount) is a
    failure of the run: `failure` says which and why, and `on_failure(reason)` is called
    once, from whichever thread met it, so that the run stops instead of going on with
    nothing recorded. `close` names what it could not write.
    """

    def __init__(self, directory: str | Path, records: CycleRecords,
                 on_failure: Callable[[str], None] = lambda reason: None):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.records = records
        self.failure: str | None = None
        self._on_failure = on_failure
        self._feedback_broken = False
        self._written = 0
        self._feedback = open(self.directory / "feedback.csv", "w")
        self._feedback.write(",".join(COLUMNS) + "\n")
        self._stop = threading.Event()
        self._writer = threading.Thread(target=self._drain_forever, name="runlog", daemon=True)
        self._events = _EventsHandler(self.directory / "events.log", self._fail)
        self._events.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        logging.getLogger().addHandler(self._events)
        if logging.getLogger().level > logging.INFO:
            logging.getLogger().setLevel(logging.INFO)
        self._capture: tuple[FrameReader, BusCapture] | None = None
        self._setpoints = None

    def capture(self, frames: Ring, channel: str | int) -> None:
        """bus.log (of `channel`) from the frame ring that the controller's `CapturedBus` fills."""
        self._capture = (FrameReader(frames), BusCapture(self.directory / "bus.log", str(channel), self._fail))

    def open_setpoints(self) -> None:
        """setpoints.csv, before the run starts; `RunLogError` (the run must not start) if it cannot be."""
        try:
            self._setpoints = open(self.directory / "setpoints.csv", "w")
            self._setpoints.write("t,rho1,rho2,rho3,counts1,counts2,counts3\n")
            self._setpoints.flush()
        except OSError as exc:
            self._fail(f"setpoints.csv: {exc.strerror or exc}")
            raise RunLogError(f"{self.directory}: {self.failure}") from None

    def write_setpoints(self, t: np.ndarray, position: np.ndarray, counts: np.ndarray) -> None:
        """Rows of the validated stream, as the producer makes them; a failure stops the job."""
        if self._setpoints is None:
            return
        try:
            np.savetxt(self._setpoints, np.column_stack([t, position, counts]), delimiter=",",
                       fmt=["%.6f"] + ["%.12g"] * 3 + ["%d"] * 3)
            self._setpoints.flush()
        except OSError as exc:
            self._setpoints = None
            self._fail(f"setpoints.csv: {exc.strerror or exc}")

    def start(self) -> None:
        self._writer.start()

    def _drain_capture(self) -> None:
        if self._capture is not None:
            reader, writer = self._capture
            messages, lost = reader.take()
            if lost:
                self._fail(f"bus.log: {lost} frames lost, the writer fell {CAPTURE_FRAMES} frames behind")
            writer.write_batch(messages)

    def _drain(self) -> None:
        self._drain_capture()
        done = self.records.done
        if done > self._written:
            rows = self.records.read(self._written, done)
            np.savetxt(self._feedback, rows, delimiter=",",
                       fmt=["%.0f", "%.1f"] + ["%.0f"] * 9 + ["%.9f"] * 3 + ["%.6f", "%.6f", "%.0f"])
            self._feedback.flush()
            self._written = self.records.taken = done

    def _drain_forever(self) -> None:
        try:
            while not self._stop.wait(FLUSH_PERIOD):
                self._drain()
        except OSError as exc:
            self._feedback_broken = True
            self._fail(f"feedback.csv: {exc.strerror or exc}")

    def _fail(self, reason: str) -> None:
        if self.failure is None:
            self.failure = reason
            self._on_failure(f"the run log cannot be written ({reason})")

    def close(self, summary: dict) -> None:
        """Write what is left, the summary, and stop capturing; always reached, once.

        Raises `RunLogError` naming what could not be written, after closing everything.
        """
        self._stop.set()
        if self._writer.is_alive():
            self._writer.join()
        if not self._feedback_broken:
            try:
                self._drain()
            except OSError as exc:
                self._fail(f"feedback.csv: {exc.strerror or exc}")
        for name, file in (("feedback.csv", self._feedback), ("setpoints.csv", self._setpoints)):
            try:
                if file is not None:
                    file.close()
            except OSError as exc:
                self._fail(f"{name}: {exc.strerror or exc}")
        if self._capture is not None:
            self._drain_capture()
            try:
                self._capture[1].stop()     # closes bus.log
            except OSError as exc:
                self._fail(f"bus.log: {exc.strerror or exc}")
        logging.getLogger().removeHandler(self._events)
        self._events.close()
        if self.failure is not None:
            summary = {**summary, "run_log_failure": self.failure}
        try:
            with open(self.directory / "summary.json", "w") as f:
                json.dump(summary, f, indent=2, default=_plain)
                f.write("\n")
        except OSError as exc:
            raise RunLogError(f"{self.directory / 'summary.json'}: not written: {exc.strerror or exc}"
                              + (f"; before it, {self.failure}" if self.failure else "")) from None
        if self.failure is not None:
            raise RunLogError(f"{self.directory}: the run log is incomplete: {self.failure}")


def _plain(value):
    """JSON for numpy values and dataclasses in the summary."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if hasattr(value, "__dataclass_fields__"):
        return {k: getattr(value, k) for k in value.__dataclass_fields__}
    return str(value)
