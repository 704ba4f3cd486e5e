"""The operator's commands as the servo takes them: the command slot, the state and the rate, cycle by cycle.

Any client (the control channel, the keys of `orthoglide run`) writes one command into
the command `Slot` (`COMMAND`: code and value; the slot's sequence number is the
command's number). Once per cycle the servo's `Operator.poll` compares that number with
the last it took, an integer compare when nothing is new; on a new one it copies the
record (the seqlock retries a torn copy on the next cycle, never waits) and acts on it:
hold ramps the rate to 0, resume back to the override, override N to N while running,
stop holds on the path and then ends the job, estop ends it at once with the drives'
quick stop (the loop sends it) and nothing resumes after it. `Operator.step` gives the
cycle's rate and moves the state on when a ramp ends. The state, the last command
number taken (`echo`), tau and the rate go into the status slot (`STATUS`).
"""

from __future__ import annotations

import enum

import numpy as np

from orthoglide.servo.shared import Slot
from orthoglide.stream.rate import Rate


class State(enum.IntEnum):
    RUNNING = 0
    HOLDING = 1       # ramping to rest on the path
    HELD = 2          # at rest on the path, drives enabled
    RESUMING = 3
    STOPPING = 4      # holding on the path, then the job ends
    STOPPED = 5
    ESTOP = 6         # quick stop sent to every drive; the job cannot resume


class Code(enum.IntEnum):
    HOLD = 1
    RESUME = 2
    OVERRIDE = 3      # value: the new override (1.0 = 100 %)
    STOP = 4
    ESTOP = 5
    ABORT = 6         # stop at once, as on a fault (a second Ctrl-C during a stop)


REASON_BYTES = 200
COMMAND = np.dtype([("code", "u1"), ("value", "<f8"), ("signal", "<i4"), ("reason", f"S{REASON_BYTES}")])
STATUS = np.dtype([("heartbeat", "<u8"), ("echo", "<u8"), ("cycle", "<i8"), ("state", "u1"),
                   ("tau", "<f8"), ("rate", "<f8"), ("override", "<f8")])

_ENDED = (State.STOPPED, State.ESTOP)


class Operator:
    """The state and the rate under the operator's commands; `poll` then `step` once per cycle."""

    def __init__(self, rate: Rate, commands: Slot):
        self.rate = rate
        self.commands = commands
        self.state = State.RUNNING
        self.override = 1.0
        self.echo = commands.sequence & ~1         # commands written before the job are not taken
        self.reason = ""                            # why the job stops, in words
        self.signal: int | None = None              # the signal that asked for the stop, if one did
        self.aborted: str | None = None             # an abort: the loop stops at once, as on a fault
        self._record = np.zeros((), COMMAND)

    def poll(self) -> bool:
        """Take a new command if there is one (True if one was taken)."""
        if self.commands.sequence == self.echo:
            return False
        number = self.commands.read(self._record, attempts=1)
        if number < 0:                              # being written: next cycle
            return False
        self.echo = number
        record = self._record
        self.act(int(record["code"]), float(record["value"]), bytes(record["reason"]).decode("utf-8", "replace"),
                 int(record["signal"]) or None)
        return True

    def act(self, code: int, value: float, reason: str = "", signum: int | None = None) -> None:
        state = self.state
        if code == Code.ABORT:
            self.aborted = reason or "aborted"
            return
        if state in _ENDED:
            return
        if code == Code.ESTOP:
            self.state = State.ESTOP
            self.reason = reason or "E-stop"
        elif state == State.STOPPING:
            return                                  # a stop is final; only an estop overrides it
        elif code == Code.STOP:
            self.rate.command(0.0)
            self.state = State.STOPPING
            self.reason, self.signal = reason or "stopped on request", signum
        elif code == Code.HOLD:
            self.rate.command(0.0)
            self.state = State.HOLDING
        elif code == Code.RESUME and state in (State.HOLDING, State.HELD):
            self.rate.command(self.override)
            self.state = State.RESUMING
        elif code == Code.OVERRIDE:
            self.override = min(max(value, 0.0), self.rate.ceiling)
            if state in (State.RUNNING, State.RESUMING):
                self.rate.command(self.override)

    def step(self) -> float:
        """This cycle's rate; the state moves on when a ramp has ended."""
        r = self.rate.step()
        if not self.rate.ramping:
            if self.state == State.HOLDING and r == 0.0:
                self.state = State.HELD
            elif self.state == State.STOPPING and r == 0.0:
                self.state = State.STOPPED
            elif self.state == State.RESUMING:
                self.state = State.RUNNING
        return r


def send_command(slot: Slot, code: Code, value: float = 0.0, reason: str = "", signum: int | None = None) -> int:
    """Write one command (the writer's side); its number, which the servo echoes once it has taken it."""
    record = slot.begin()
    record["code"] = int(code)
    record["value"] = value
    record["signal"] = signum or 0
    record["reason"] = reason.encode("utf-8", "replace")[:REASON_BYTES]
    slot.end()
    return slot.sequence
