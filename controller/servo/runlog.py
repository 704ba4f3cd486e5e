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


class BusCapture(can.CanutilsLogWriter):
    """candump-format capture that flushes at most `FLUSH_PERIOD` after each frame."""

    def __init__(self, path: Path, channel: str):
        super().__init__(str(path), channel=channel)
        self._flushed = time.monotonic()

    def on_message_received(self, msg: can.Message) -> None:
        super().on_message_received(msg)
        now = time.monotonic()
        if now - self._flushed > FLUSH_PERIOD:
            self.file.flush()
            self._flushed = now


class RunLog:
    """One run's directory; the loop's `records` are drained into feedback.csv by a thread."""

    def __init__(self, directory: str | Path, records: CycleRecords):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.records = records
        self._written = 0
        self._feedback = open(self.directory / "feedback.csv", "w")
        self._feedback.write(",".join(COLUMNS) + "\n")
        self._stop = threading.Event()
        self._writer = threading.Thread(target=self._drain_forever, name="runlog", daemon=True)
        self._events = logging.FileHandler(self.directory / "events.log")
        self._events.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        logging.getLogger().addHandler(self._events)
        if logging.getLogger().level > logging.INFO:
            logging.getLogger().setLevel(logging.INFO)
        self._capture: tuple[can.BusABC, can.Notifier, BusCapture] | None = None

    def start_capture(self, interface: str, channel: str) -> None:
        """Capture every frame on the bus from a connection of its own."""
        bus = can.Bus(interface=interface, channel=channel)
        writer = BusCapture(self.directory / "bus.log", channel)
        self._capture = (bus, can.Notifier(bus, [writer], timeout=0.05), writer)

    def write_setpoints(self, t: np.ndarray, position: np.ndarray, counts: np.ndarray) -> None:
        with open(self.directory / "setpoints.csv", "w") as f:
            f.write("t,rho1,rho2,rho3,counts1,counts2,counts3\n")
            np.savetxt(f, np.column_stack([t, position, counts]), delimiter=",",
                       fmt=["%.6f"] + ["%.12g"] * 3 + ["%d"] * 3)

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
        while not self._stop.wait(FLUSH_PERIOD):
            self._drain()

    def close(self, summary: dict) -> None:
        """Write what is left, the summary, and stop capturing; safe to call once, always."""
        self._stop.set()
        if self._writer.is_alive():
            self._writer.join()
        self._drain()
        self._feedback.close()
        if self._capture is not None:
            bus, notifier, writer = self._capture
            time.sleep(0.05)                # the last frames on their way to the capture
            notifier.stop()
            writer.stop()
            bus.shutdown()
        with open(self.directory / "summary.json", "w") as f:
            json.dump(summary, f, indent=2, default=_plain)
            f.write("\n")
        logging.getLogger().removeHandler(self._events)
        self._events.close()


def _plain(value):
    """JSON for numpy values and dataclasses in the summary."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if hasattr(value, "__dataclass_fields__"):
        return {k: getattr(value, k) for k in value.__dataclass_fields__}
    return str(value)
