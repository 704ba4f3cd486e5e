"""The run log directory: every frame on the bus, the setpoints, the feedback and a summary.

It exists so that a run can be examined afterwards, also (above all) one that failed:
the capture and the feedback are flushed to disk while the job runs, from a writer
thread that reads what the cyclic loop recorded, so the loop itself does no I/O, and
`close` (always reached through `finally`) writes whatever is left and the summary.

Files:
  bus.log        every frame, candump's log format (`(time) channel id#data`), via
                 python-can's CanutilsLogWriter on a second connection to the bus;
  setpoints.csv  the validated stream: t, rho1..3 (m) and the targets in counts;
  feedback.csv   one row per released cycle (one SYNC each), in order: its grid cycle and
                 lateness, what was sent and what came back;
  events.log     the controller's log messages for this run;
  summary.json   the outcome and the figures of the run.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Callable

import can
import numpy as np

from orthoglide.servo.state import COLUMNS, CycleRecords

FLUSH_PERIOD = 0.2            # s between writes of the writer thread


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


class BusCapture(can.CanutilsLogWriter):
    """candump-format capture that flushes at most `FLUSH_PERIOD` after each frame.

    A write that fails (a full disk) is reported once to `failed` and the capture stops.
    """

    def __init__(self, path: Path, channel: str, failed: Callable[[str], None]):
        super().__init__(str(path), channel=channel)
        self._flushed = time.monotonic()
        self._failed = failed
        self._broken = False

    def on_message_received(self, msg: can.Message) -> None:
        if self._broken:
            return
        try:
            super().on_message_received(msg)
            now = time.monotonic()
            if now - self._flushed > FLUSH_PERIOD:
                self.file.flush()
                self._flushed = now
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
        self._capture: tuple[can.BusABC, can.Notifier, BusCapture] | None = None

    def start_capture(self, interface: str, channel: str) -> None:
        """Capture every frame on the bus from a connection of its own."""
        bus = can.Bus(interface=interface, channel=channel)
        writer = BusCapture(self.directory / "bus.log", channel, self._fail)
        self._capture = (bus, can.Notifier(bus, [writer], timeout=0.05), writer)

    def write_setpoints(self, t: np.ndarray, position: np.ndarray, counts: np.ndarray) -> None:
        """setpoints.csv, before the run starts; `RunLogError` (the run must not start) if it cannot be."""
        try:
            with open(self.directory / "setpoints.csv", "w") as f:
                f.write("t,rho1,rho2,rho3,counts1,counts2,counts3\n")
                np.savetxt(f, np.column_stack([t, position, counts]), delimiter=",",
                           fmt=["%.6f"] + ["%.12g"] * 3 + ["%d"] * 3)
        except OSError as exc:
            self._fail(f"setpoints.csv: {exc.strerror or exc}")
            raise RunLogError(f"{self.directory}: {self.failure}") from None

    def start(self) -> None:
        self._writer.start()

    def _drain(self) -> None:
        done = self.records.done
        if done > self._written:
            rows = self.records.rows[self._written:done]
            np.savetxt(self._feedback, rows, delimiter=",",
                       fmt=["%.0f", "%.1f"] + ["%.0f"] * 9 + ["%.9f"] * 3)
            self._feedback.flush()
            self._written = done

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
        try:
            self._feedback.close()
        except OSError as exc:
            self._fail(f"feedback.csv: {exc.strerror or exc}")
        if self._capture is not None:
            bus, notifier, writer = self._capture
            time.sleep(0.05)                # the last frames on their way to the capture
            try:
                notifier.stop()             # stops the capture's writer too, closing bus.log
            except OSError as exc:
                self._fail(f"bus.log: {exc.strerror or exc}")
            bus.shutdown()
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
