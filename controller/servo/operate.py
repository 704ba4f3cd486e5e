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

A program pause (M0, M1 with optional stop on, T M6) is a row of the stream (`pauses`,
from the first pass, validated with that row sent again: `stream.validate`). The loop
stops advancing path time on it and calls `Operator.pause`: the state is `PAUSED`, with
the reason in the status, the drives enabled, the rate kept as it was (no ramp: the
stream stands still there, so leaving it at the same rate is the validated stream);
`resume` continues (ramping to a new override if one was given meanwhile), stop and
estop act as when held. A hold being ramped when the pause comes ends there.
"""

from __future__ import annotations

import enum
import math

import numpy as np

from orthoglide.model.path import PAUSE_KINDS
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
    PAUSED = 7        # at rest on a pause of the program (M0, M1, M6), drives enabled, waiting for resume


class Pause(enum.IntEnum):
    """Why the job is paused."""

    NONE = 0
    PROGRAM = 1       # M0
    OPTIONAL = 2      # M1, with optional stop on
    TOOL_CHANGE = 3   # M6, to the tool of the last T


#: by the tool event's kind (`model.path.PAUSE_KINDS`, the rows `stream.validate` checks)
PAUSE_OF_EVENT = dict(zip(PAUSE_KINDS, (Pause.PROGRAM, Pause.OPTIONAL, Pause.TOOL_CHANGE)))
#: the loop's table of pauses: the stream row it stops on, why, and the tool (M6; NaN otherwise)
PAUSE = np.dtype([("row", "<f8"), ("pause", "u1"), ("tool", "<f8")])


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
                   ("tau", "<f8"), ("rate", "<f8"), ("override", "<f8"), ("pause", "u1"), ("tool", "<f8")])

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
        self.pause = Pause.NONE                      # while PAUSED: why, and the tool of a tool change
        self.tool = math.nan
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
            if state == State.PAUSED:
                self.rate.rest()                    # at rest already, as when held
                self.pause = Pause.NONE
            else:
                self.rate.command(0.0)
            self.state = State.STOPPING
            self.reason, self.signal = reason or "stopped on request", signum
        elif code == Code.HOLD and state != State.PAUSED:
            self.rate.command(0.0)
            self.state = State.HOLDING
        elif code == Code.RESUME and state in (State.HOLDING, State.HELD):
            self.rate.command(self.override)
            self.state = State.RESUMING
        elif code == Code.RESUME and state == State.PAUSED:
            self.rate.command(self.override)
            self.state = State.RESUMING if self.rate.ramping else State.RUNNING
            self.pause = Pause.NONE
        elif code == Code.OVERRIDE:
            self.override = min(max(value, 0.0), self.rate.ceiling)
            if state in (State.RUNNING, State.RESUMING):
                self.rate.command(self.override)

    def paused(self, pause: int, tool: float) -> None:
        """The loop stopped on a pause's row (the stream stands still there): wait for resume. A hold
        being ramped ends there; a stop being ramped ends the job there."""
        state = self.state
        if state == State.STOPPING:
            self.rate.rest()
            return
        if state in (State.RUNNING, State.RESUMING, State.HOLDING, State.HELD):
            if state in (State.HOLDING, State.HELD):
                self.rate.rest()
            self.state = State.PAUSED
            self.pause, self.tool = Pause(pause), tool

    def step(self) -> float:
        """This cycle's rate (0 while paused, the ramp where it was); the state moves on when a ramp has ended."""
        if self.state == State.PAUSED:
            return 0.0
        r = self.rate.step()
        if not self.rate.ramping:
            if self.state == State.HOLDING and r == 0.0:
                self.state = State.HELD
            elif self.state == State.STOPPING and r == 0.0:
                self.state = State.STOPPED
            elif self.state == State.RESUMING:
                self.state = State.RUNNING
        return r


def pause_words(pause: int, tool: float) -> str:
    """A pause's reason as the status shows it: M0, M1, tool change T2."""
    pause = Pause(pause)
    if pause == Pause.TOOL_CHANGE:
        return "tool change" + ("" if math.isnan(tool) else f" T{tool:g}")
    return {Pause.PROGRAM: "M0", Pause.OPTIONAL: "M1", Pause.NONE: ""}[pause]


def pause_table(path_start: int, events, cycles: int, optional_stop: bool) -> np.ndarray:
    """The loop's pauses (`PAUSE` rows, in order) from the first pass's tool events: M0 and M6
    always, M1 if `optional_stop`; none on the stream's last row, where the job ends at rest (a
    job with a pause its stream does not stand still on is refused by `run.checks`)."""
    table = [(path_start + sample, PAUSE_OF_EVENT[event.kind], math.nan if event.value is None else event.value)
             for sample, event in events if event.kind in PAUSE_OF_EVENT
             and path_start + sample < cycles - 1 and (event.kind != "optional_pause" or optional_stop)]
    return np.array(table, PAUSE)


def send_command(slot: Slot, code: Code, value: float = 0.0, reason: str = "", signum: int | None = None) -> int:
    """Write one command (the writer's side); its number, which the servo echoes once it has taken it."""
    record = slot.begin()
    record["code"] = int(code)
    record["value"] = value
    record["signal"] = signum or 0
    record["reason"] = reason.encode("utf-8", "replace")[:REASON_BYTES]
    slot.end()
    return slot.sequence
