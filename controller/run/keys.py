"""Single keys in the terminal of `orthoglide run`, as the operator's commands.

    space   hold, or resume when held (or holding) or paused
    + -     override up or down by 10 % (of 100 %), within 0 .. the job's ceiling (= is +)
    Esc q   stop: hold on the path, then the drives are disabled

A thread reads the terminal in cbreak mode (keys come one by one, unechoed; Ctrl-C
still raises SIGINT, which `run` turns into the same stop) and only calls `submit`,
the callable the control channel uses, so the command slot keeps its one writer.
The terminal's modes are put back when the `Keys` context ends, however it ends.
An escape sequence (an arrow or function key) starts with Esc too: an Esc followed
by more bytes within `ESCAPE_WAIT` is that, and ignored.
"""

from __future__ import annotations

import logging
import os
import select
import termios
import threading
import tty

from orthoglide.run.control import StatusSource, Submit
from orthoglide.servo.operate import Code

log = logging.getLogger(__name__)

ESC = 0x1B
#: How long after an Esc the rest of an escape sequence may come (s).
ESCAPE_WAIT = 0.05
#: What + and - change the override by (percent).
OVERRIDE_STEP = 10.0

_HELD = ("holding", "held", "paused")


class Keys:
    """Keys of the terminal `fd` as commands, while the context lasts.

    submit: where commands go; status: the run's status (its "state" and "override",
    percent), to know what space and + / - mean now; ceiling: the job's largest
    override as a rate (1.04 = 104 %).
    """

    def __init__(self, fd: int, submit: Submit, status: StatusSource, *, ceiling: float):
        self.fd = fd
        self.submit = submit
        self.status = status
        self.ceiling = float(ceiling)
        self._saved = None
        self._wake_read = self._wake_write = -1
        self._thread: threading.Thread | None = None

    def __enter__(self) -> Keys:
        self._saved = termios.tcgetattr(self.fd)
        self._wake_read, self._wake_write = os.pipe()
        try:
            tty.setcbreak(self.fd, termios.TCSANOW)
            self._thread = threading.Thread(target=self._read, name="keys", daemon=True)
            self._thread.start()
        except BaseException:
            self._restore()
            raise
        return self

    def __exit__(self, *exc) -> None:
        try:
            if self._thread is not None:
                os.write(self._wake_write, b"x")
                self._thread.join()
        finally:
            self._restore()

    def _restore(self) -> None:
        try:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
        except termios.error as exc:                        # a terminal that is gone has nothing to restore
            log.warning("keys: the terminal's modes cannot be put back (%s)", exc)
        finally:
            for fd in (self._wake_read, self._wake_write):
                if fd >= 0:
                    os.close(fd)
            self._wake_read = self._wake_write = -1

    def _read(self) -> None:
        try:
            while True:
                ready, _, _ = select.select([self.fd, self._wake_read], [], [])
                if self._wake_read in ready:
                    return
                data = os.read(self.fd, 64)
                if not data:
                    return                                  # end of input: no more keys
                escape = data.find(ESC)
                for key in data if escape < 0 else data[:escape]:
                    self.press(key)
                if escape >= 0 and escape == len(data) - 1:
                    if select.select([self.fd], [], [], ESCAPE_WAIT)[0]:
                        os.read(self.fd, 64)                # the rest of an escape sequence
                    else:
                        self.press(ESC)
        except OSError as exc:
            log.warning("keys: the terminal cannot be read any more (%s); use orthoglide ctl", exc)
        except Exception:
            log.exception("keys: reading the terminal failed; use orthoglide ctl")

    def press(self, key: int) -> None:
        """Act on one key (a byte)."""
        char = chr(key)
        if char == " ":
            held = self.status()["state"] in _HELD
            self.submit(Code.RESUME if held else Code.HOLD, 0.0)
        elif char in "+=-":
            now = float(self.status()["override"])
            step = OVERRIDE_STEP if char != "-" else -OVERRIDE_STEP
            value = min(max(now + step, 0.0), 100.0 * self.ceiling)
            if value != now:
                self.submit(Code.OVERRIDE, value / 100.0)
        elif key == ESC or char in "qQ":
            self.submit(Code.STOP, 0.0)
