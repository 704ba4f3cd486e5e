"""A bench of separate processes on one bus: simulated drives (one process per drive) and
`orthoglide` commands, as on a real machine's cable, and a capture of every frame."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

NODES = (1, 2, 3)


def orthoglide(*args: str) -> list[str]:
    return [sys.executable, "-m", "orthoglide", *args]


def start_controller(*args: str) -> subprocess.Popen:
    """An `orthoglide` command in a session of its own (see `kill_controller`)."""
    return subprocess.Popen(orthoglide(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def kill_controller(process: subprocess.Popen) -> None:
    """SIGKILL to every process of a controller from `start_controller`, its main process and
    its servo process, so that none of it stops a drive. (SIGKILL to the main process alone
    leaves the servo process to stop the drives itself.)"""
    os.killpg(process.pid, signal.SIGKILL)
    process.wait(30)


def wait_for_motion(run_dir: Path, cycles: int, timeout: float = 120.0) -> None:
    """Until the run's feedback log has `cycles` rows (it is flushed while the job runs)."""
    end = time.monotonic() + timeout
    feedback = run_dir / "feedback.csv"
    while time.monotonic() < end:
        if feedback.exists() and feedback.read_text().count("\n") > cycles:
            return
        time.sleep(0.05)
    raise AssertionError(f"the run did not reach cycle {cycles}")


class Capture(threading.Thread):
    """Every frame on the bus into a candump-format file, from a connection of its own opened
    before anything else (a thread of the test's process: one interpreter fewer to start)."""

    def __init__(self, path: Path, interface: str, channel: str):
        super().__init__(name="capture", daemon=True)
        self._bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False)
        self._writer = can.CanutilsLogWriter(str(path), channel=channel)
        self._running = True
        self.start()

    def run(self) -> None:
        while self._running:
            msg = self._bus.recv(0.1)
            if msg is not None:
                self._writer.on_message_received(msg)

    def stop(self) -> None:
        """Everything the bus still holds, then the file closed."""
        self._running = False
        self.join()
        while (msg := self._bus.recv(0)) is not None:
            self._writer.on_message_received(msg)
        self._writer.stop()
        self._bus.shutdown()


class Bench:
    """The processes of one test: simulated drives, one process per drive, and a capture."""

    def __init__(self, directory: Path, machine_file: Path, interface: str, channel: str):
        self.directory = directory
        self.capture = directory / "capture.log"
        self.interface, self.channel = interface, channel
        self.processes: dict[str, subprocess.Popen] = {}
        self._capture = Capture(self.capture, interface, channel)
        for node in NODES:
            self._start(f"drive{node}", orthoglide("sim-drives", "--bus", interface, "--channel", channel,
                                                    "--nodes", str(node), "--machine", str(machine_file)))
        self._wait_for_boot()

    def _start(self, name: str, command: list[str]) -> None:
        out = open(self.directory / f"{name}.out", "w")
        self.processes[name] = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT)

    def _wait_for_boot(self, timeout: float = 300.0) -> None:
        """Until every drive process has said something on the bus (boot-up or heartbeat)."""
        heard: set[int] = set()
        end = time.monotonic() + timeout
        with can.Bus(interface=self.interface, channel=self.channel) as bus:
            while heard != set(NODES) and time.monotonic() < end:
                msg = bus.recv(0.5)
                if msg is not None and msg.arbitration_id - 0x700 in NODES:
                    heard.add(msg.arbitration_id - 0x700)
        if heard != set(NODES):
            raise AssertionError(f"the simulated drives did not come up on {self.channel}: " +
                                 " | ".join((self.directory / f"drive{n}.out").read_text()[-300:] for n in NODES))

    def stop(self) -> None:
        """The drives stopped (SIGINT), then the capture: it has every frame up to here."""
        for process in self.processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        for process in self.processes.values():
            try:
                process.wait(30)
            except subprocess.TimeoutExpired:
                process.kill()
        if self._capture.is_alive():
            self._capture.stop()
