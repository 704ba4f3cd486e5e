"""The keys of `orthoglide run` on a pseudo-terminal: what each key submits, and the terminal put back."""

from __future__ import annotations

import os
import pty
import termios
import threading
import time

import numpy as np
import pytest

from orthoglide.run.keys import ESCAPE_WAIT, Keys
from orthoglide.servo.operate import Code

CEILING = 1.04


class Operator:
    """What the keys see and do: a status the test sets, the commands they submit."""

    def __init__(self):
        self.state = {"state": "running", "override": 100.0}
        self.submitted: list[tuple[Code, float]] = []

    def submit(self, code, value):
        self.submitted.append((code, value))

    def status(self):
        return dict(self.state)

    def wait_for(self, count: int, timeout: float = 5.0) -> list:
        deadline = time.monotonic() + timeout
        while len(self.submitted) < count and time.monotonic() < deadline:
            time.sleep(0.005)
        return self.submitted


@pytest.fixture
def terminal():
    master, slave = pty.openpty()
    yield master, slave
    for fd in (master, slave):
        try:
            os.close(fd)
        except OSError:
            pass


def _keys(slave, operator):
    return Keys(slave, operator.submit, operator.status, ceiling=CEILING)


def test_the_terminal_is_in_cbreak_mode_while_the_keys_are_read_and_put_back_after(terminal):
    master, slave = terminal
    before = termios.tcgetattr(slave)
    assert before[3] & termios.ICANON and before[3] & termios.ECHO
    with _keys(slave, Operator()):
        during = termios.tcgetattr(slave)
        assert not during[3] & (termios.ICANON | termios.ECHO)
        assert during[3] & termios.ISIG                           # Ctrl-C still raises SIGINT
    assert termios.tcgetattr(slave) == before


def test_the_terminal_is_put_back_when_the_run_fails(terminal):
    master, slave = terminal
    before = termios.tcgetattr(slave)
    threads = set(threading.enumerate())
    with pytest.raises(RuntimeError, match="the run failed"):
        with _keys(slave, Operator()):
            raise RuntimeError("the run failed")
    assert termios.tcgetattr(slave) == before
    assert set(threading.enumerate()) == threads


@pytest.mark.parametrize("state, key, submitted", [
    ("running", b" ", (Code.HOLD, 0.0)),
    ("held", b" ", (Code.RESUME, 0.0)),
    ("holding", b" ", (Code.RESUME, 0.0)),
    ("paused", b" ", (Code.RESUME, 0.0)),
    ("resuming", b" ", (Code.HOLD, 0.0)),
    ("running", b"-", (Code.OVERRIDE, 0.9)),
    ("running", b"q", (Code.STOP, 0.0)),
    ("held", b"Q", (Code.STOP, 0.0)),
    ("running", b"\x1b", (Code.STOP, 0.0)),
])
def test_each_key_submits_its_command(terminal, state, key, submitted):
    master, slave = terminal
    operator = Operator()
    operator.state["state"] = state
    with _keys(slave, operator):
        os.write(master, key)
        assert operator.wait_for(1) == [submitted]
        time.sleep(2 * ESCAPE_WAIT)
    assert operator.submitted == [submitted]


def test_plus_and_minus_step_the_override_from_where_it_is_within_0_and_the_ceiling():
    operator = Operator()
    keys = Keys(-1, operator.submit, operator.status, ceiling=CEILING)   # its keys pressed, no terminal read
    keys.press(ord("+"))                                          # 100 -> 104, the ceiling
    operator.state["override"] = 104.0
    keys.press(ord("="))                                          # at the ceiling: nothing to send
    operator.state["override"] = 50.0                             # changed by `orthoglide ctl` meanwhile
    keys.press(ord("="))
    operator.state["override"] = 5.0
    keys.press(ord("-"))
    operator.state["override"] = 0.0
    keys.press(ord("-"))                                          # at 0: nothing to send
    assert operator.submitted == [(Code.OVERRIDE, pytest.approx(1.04)), (Code.OVERRIDE, pytest.approx(0.6)),
                                  (Code.OVERRIDE, 0.0)]


def test_escape_sequences_and_other_keys_submit_nothing(terminal):
    master, slave = terminal
    operator = Operator()
    with _keys(slave, operator):
        for sequence in (b"\x1b[A", b"\x1bOP", b"x", b"\n", b"\x1b[15~"):
            os.write(master, sequence)
            time.sleep(2 * ESCAPE_WAIT)
        os.write(master, b"\x1b")                                  # an Esc alone, last: the stop
        assert operator.wait_for(1) == [(Code.STOP, 0.0)]


def test_several_keys_at_once_are_each_taken(terminal):
    master, slave = terminal
    operator = Operator()
    with _keys(slave, operator):
        os.write(master, b" -q")
        assert operator.wait_for(3) == [(Code.HOLD, 0.0), (Code.OVERRIDE, 0.9), (Code.STOP, 0.0)]


def test_a_terminal_that_goes_away_ends_the_thread_and_nothing_is_left(terminal):
    master, slave = terminal
    threads = set(threading.enumerate())
    with _keys(slave, Operator()):
        os.close(master)                                          # the terminal is gone: reading fails
        deadline = time.monotonic() + 5
        while any(t.name == "keys" for t in threading.enumerate()) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not any(t.name == "keys" for t in threading.enumerate())
    assert set(threading.enumerate()) == threads


def test_orthoglide_run_takes_its_terminals_keys(job_files, tmp_path):
    """`orthoglide run` in a terminal (a pty): space holds the job on the path, q stops it,
    exit 130 as for Ctrl-C; the run log shows the hold and the stop."""
    import json
    import subprocess
    import sys
    import time

    from conftest import PAPER_JOB_TEXT

    job = job_files(PAPER_JOB_TEXT)
    master, slave = pty.openpty()
    log = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "orthoglide", "run", str(job), "--no-realtime", "--log", str(log)],
                           stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    os.close(slave)
    try:
        feedback = log / "feedback.csv"
        end = time.monotonic() + 60
        while time.monotonic() < end and not (feedback.exists() and feedback.read_text().count("\n") > 1500):
            time.sleep(0.05)
        os.write(master, b" ")                          # hold
        time.sleep(3.0)
        os.write(master, b"q")                          # stop (held already: at once)
        out, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
        os.close(master)
    assert run.returncode == 130, err
    assert out.startswith("stopped"), out
    states = np.genfromtxt(feedback, delimiter=",", names=True)["state"]
    assert (states == 2).sum() > 100                    # held on the path for a while (State.HELD)
    summary = json.loads((log / "summary.json").read_text())
    assert summary["outcome"] == "stopped" and summary["stop_cycle"] < summary["stream_cycles"]
