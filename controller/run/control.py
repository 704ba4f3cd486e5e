"""The control channel: hold, resume, override, stop, estop and a status stream for a running job.

A Unix stream socket `control.sock` in the run's log directory, served by one thread
of the main process (`ControlServer`). Who may use it is who may open a file of the
run's user: the socket is mode 0600, and each peer's uid (SO_PEERCRED, given by the
kernel, not by the client) must be the run's, so nothing else on the machine can
drive it, with no token to hand out or leak. One JSON object per line each way:

    {"cmd": "hold"}  {"cmd": "resume"}  {"cmd": "stop"}  {"cmd": "estop"}
    {"cmd": "override", "value": 80}        percent, 0 .. the job's ceiling
    {"cmd": "status"}                       one status line
    {"cmd": "status", "rate": 50}           status lines at 50 Hz until the client closes

Answers are `{"ok": true, ...}` or `{"ok": false, "error": "..."}`; a status line is
`{"ok": true, "status": {...}}`. A connection may send commands while it streams.

The server writes nothing into the command slot itself: it hands each command to
`submit(code, value)` (value: the override as a rate, 1.0 = 100 %), the same callable
the keys and the signals use, so that the slot keeps one writer. `CommandQueue` is
that writer: `submit` from any thread, `forward` from the one thread that writes the
slot, one command at a time (the slot holds one: the next is written only once the
servo has echoed the last).

"ok" means the command was accepted and queued; the status shows when the servo has
taken it (its `echo`, its `state`).
"""

from __future__ import annotations

import collections
import errno
import json
import logging
import math
import os
import selectors
import socket
import stat
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from orthoglide.servo.operate import STATUS, Code, State, pause_words, send_command
from orthoglide.servo.shared import Slot

log = logging.getLogger(__name__)

SOCKET_NAME = "control.sock"
#: A request longer than this is refused and its connection closed (no runaway memory).
MAX_LINE = 1024
#: Connections served at once; more are refused.
MAX_CLIENTS = 16
#: Status lines per second a client may ask for.
MAX_STATUS_RATE = 100.0
#: Answers waiting for a client that does not read; past this it is disconnected.
MAX_BACKLOG = 1 << 16
#: sockaddr_un's sun_path, less its terminating NUL.
MAX_SOCKET_PATH = 107

#: A command from any source: the code and its value (the override as a rate, 1.0 = 100 %).
Submit = Callable[[Code, float], None]
#: The run's status now, as JSON-able values (numpy scalars and arrays are converted):
#: at least "state" (a `State` name in lower case) and "override" (percent).
StatusSource = Callable[[], dict]

_SIMPLE = {"hold": Code.HOLD, "resume": Code.RESUME, "stop": Code.STOP, "estop": Code.ESTOP}
_TAKES = {"override": {"value"}, "status": {"rate"}}     # the other commands and their keys
_CREDENTIALS = struct.Struct("3i")       # struct ucred: pid, uid, gid


class ControlError(Exception):
    """The channel cannot be served or reached (one line for the CLI)."""


class CommandQueue:
    """Commands from every source, written into the command slot one at a time by one writer.

    `submit` may be called from any thread (a deque's append is atomic); `forward` only
    from the slot's writer. A command written before the servo took the previous one
    would replace it, so `forward` writes the next only once `echoed()` (the status
    block's echo) has reached the last number written.
    """

    def __init__(self, slot: Slot, echoed: Callable[[], int]):
        self.slot = slot
        self.echoed = echoed
        self._pending: collections.deque[tuple[Code, float, str, int | None]] = collections.deque()
        self._written = slot.sequence

    def submit(self, code: Code, value: float = 0.0, reason: str = "", signum: int | None = None) -> None:
        self._pending.append((Code(code), float(value), reason, signum))

    @property
    def written(self) -> int:
        """The number of the command written last."""
        return self._written

    def forward(self) -> tuple | None:
        """Write the next command if the servo has taken the last one: the command written, or None."""
        if not self._pending or self.echoed() < self._written:
            return None
        command = self._pending.popleft()
        self._written = send_command(self.slot, *command)
        return command


def slot_status(status: Slot) -> StatusSource:
    """The status block as a status source: state, path time, rate, override, echo, heartbeat."""
    record = np.zeros((), STATUS)

    def read() -> dict:
        if status.read(record) < 0:
            raise ControlError("the status block is being rewritten faster than it can be read")
        return {"state": State(int(record["state"])).name.lower(), "cycle": int(record["cycle"]),
                "tau": float(record["tau"]), "rate": float(record["rate"]),
                "override": 100.0 * float(record["override"]), "echo": int(record["echo"]),
                "heartbeat": int(record["heartbeat"]), "pause": pause_words(record["pause"], record["tool"])}

    return read


def socket_path(directory: str | Path) -> Path:
    return Path(directory) / SOCKET_NAME


class _Client:
    """One connection: what it has sent and not yet ended with a newline, what waits to be sent to it."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.received = bytearray()
        self.sending = bytearray()
        self.period: float | None = None        # s between status lines, when it streams
        self.due = 0.0
        self.closing = False                    # close once `sending` is out


class ControlServer:
    """The control channel of a run, served by a thread of its own until `close`.

    directory: the run's log directory (the socket is `directory/control.sock`);
    submit: where commands go (`Submit`); status: what status lines say (`StatusSource`);
    ceiling: the job's largest override as a rate (1.04 = 104 %), beyond which an
    override is refused; uid: the user allowed to connect (default: this process's).
    """

    def __init__(self, directory: str | Path, submit: Submit, status: StatusSource, *, ceiling: float,
                 uid: int | None = None):
        self.path = socket_path(directory)
        self.submit = submit
        self.status = status
        self.ceiling = float(ceiling)
        self.uid = os.getuid() if uid is None else uid
        self._listener = self._listen()
        self._inode = os.stat(self.path).st_ino
        self._wake, self._woken = socket.socketpair()
        self._selector = selectors.DefaultSelector()
        self._clients: dict[socket.socket, _Client] = {}
        self._stopping = False
        self._thread = threading.Thread(target=self._serve, name="control", daemon=True)
        self._thread.start()
        log.info("control channel on %s", self.path)

    def __enter__(self) -> ControlServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop serving: the thread ends, every connection is closed, the socket file removed."""
        if self._stopping:
            return
        self._stopping = True
        try:
            self._wake.send(b"x")
        except OSError:                  # the thread has ended already (and logged why)
            pass
        self._thread.join()
        self._wake.close()
        try:
            if os.stat(self.path).st_ino == self._inode:      # ours, not a later run's
                os.unlink(self.path)
        except FileNotFoundError:
            pass

    # -- setting up ----------------------------------------------------------------------
    def _listen(self) -> socket.socket:
        path = self.path
        if len(os.fsencode(path)) > MAX_SOCKET_PATH:
            raise ControlError(f"{path}: the control socket's path is longer than {MAX_SOCKET_PATH} bytes; "
                               "give the run log a shorter directory")
        if path.exists() or path.is_symlink():
            self._remove_stale(path)
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            listener.bind(str(path))
            os.chmod(path, 0o600)          # before listen: until then every connect is refused
            listener.listen(MAX_CLIENTS)
        except OSError as exc:
            listener.close()
            raise ControlError(f"{path}: cannot serve the control channel: {exc.strerror or exc}") from None
        listener.setblocking(False)
        return listener

    @staticmethod
    def _remove_stale(path: Path) -> None:
        """A socket left by a run that died is removed; one that answers, or any other file, is refused."""
        if not stat.S_ISSOCK(os.lstat(path).st_mode):
            raise ControlError(f"{path}: exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(path))
        except ConnectionRefusedError:
            os.unlink(path)
            return
        except OSError as exc:
            raise ControlError(f"{path}: exists and cannot be checked: {exc.strerror or exc}") from None
        finally:
            probe.close()
        raise ControlError(f"{path}: another run is serving it")

    # -- the thread ----------------------------------------------------------------------
    def _serve(self) -> None:
        selector = self._selector
        selector.register(self._listener, selectors.EVENT_READ)
        selector.register(self._woken, selectors.EVENT_READ)
        try:
            while not self._stopping:
                for key, events in selector.select(self._timeout()):
                    if key.fileobj is self._listener:
                        self._accept()
                    elif key.fileobj is not self._woken:
                        client = self._clients.get(key.fileobj)
                        if client is not None and events & selectors.EVENT_READ:
                            self._receive(client)
                        if client is not None and events & selectors.EVENT_WRITE:
                            self._flush(client)
                self._stream()
        except Exception:
            log.exception("the control channel failed; it no longer serves")
        finally:
            for client in list(self._clients.values()):
                self._drop(client)
            selector.close()
            self._listener.close()
            self._woken.close()

    def _timeout(self) -> float | None:
        dues = [c.due for c in self._clients.values() if c.period is not None]
        return max(0.0, min(dues) - time.monotonic()) if dues else None

    def _accept(self) -> None:
        try:
            sock, _ = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        pid, uid, _ = _CREDENTIALS.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                          _CREDENTIALS.size))
        refusal = None
        if uid != self.uid:
            refusal = f"refused: the peer's user {uid} is not the run's user {self.uid}"
            log.warning("control channel: process %d of user %d refused", pid, uid)
        elif len(self._clients) >= MAX_CLIENTS:
            refusal = f"refused: {MAX_CLIENTS} clients are connected already"
        if refusal is not None:
            try:
                sock.send(_line({"ok": False, "error": refusal}))
            except OSError:
                pass
            sock.close()
            return
        sock.setblocking(False)
        client = _Client(sock)
        self._clients[sock] = client
        self._selector.register(sock, selectors.EVENT_READ)

    def _receive(self, client: _Client) -> None:
        try:
            data = client.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(client)
            return
        client.received += data
        while client.sock in self._clients and not client.closing:
            end = client.received.find(b"\n")
            if end > MAX_LINE or (end < 0 and len(client.received) > MAX_LINE):
                client.received.clear()
                client.closing = True
                self._send(client, {"ok": False, "error": f"a request is at most {MAX_LINE} bytes"})
                return
            if end < 0:
                return
            line = bytes(client.received[:end])
            del client.received[:end + 1]
            if line.strip():
                self._send(client, self.answer(line, client))

    def _stream(self) -> None:
        now = time.monotonic()
        for client in list(self._clients.values()):
            if client.period is None or now < client.due:
                continue
            client.due = client.due + client.period if now < client.due + client.period else now + client.period
            self._send(client, self._status_line())

    def _status_line(self) -> dict:
        try:
            return {"ok": True, "status": self.status()}
        except Exception as exc:
            log.exception("control channel: the status source failed")
            return {"ok": False, "error": f"status: {exc}"}

    def _send(self, client: _Client, answer: dict) -> None:
        if client.sock not in self._clients:
            return
        client.sending += _line(answer)
        if len(client.sending) > MAX_BACKLOG:
            log.warning("control channel: a client that does not read its answers is disconnected")
            self._drop(client)
            return
        self._flush(client)

    def _flush(self, client: _Client) -> None:
        try:
            sent = client.sock.send(client.sending) if client.sending else 0
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._drop(client)
            return
        del client.sending[:sent]
        if client.closing and not client.sending:
            self._drop(client)
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.sending else 0)
        self._selector.modify(client.sock, events)

    def _drop(self, client: _Client) -> None:
        if self._clients.pop(client.sock, None) is not None:
            self._selector.unregister(client.sock)
        client.sock.close()

    # -- requests ------------------------------------------------------------------------
    def answer(self, line: bytes, client: _Client | None = None) -> dict:
        """The answer to one request line (acting on it: a command is submitted, a stream started)."""
        try:
            request = json.loads(line)
        except (UnicodeDecodeError, ValueError) as exc:
            return {"ok": False, "error": f"bad JSON: {exc}"}
        if not isinstance(request, dict) or not isinstance(request.get("cmd"), str):
            return {"ok": False, "error": 'a request is one JSON object with a "cmd", e.g. {"cmd": "hold"}'}
        cmd = request["cmd"]
        if cmd not in _SIMPLE and cmd not in _TAKES:
            return {"ok": False, "error": f"unknown command {cmd!r}: hold, resume, override, stop, estop or status"}
        extra = sorted(set(request) - {"cmd"} - _TAKES.get(cmd, set()))
        if extra:
            return {"ok": False, "error": f"{cmd}: unknown key {extra[0]!r}"}
        if cmd in _SIMPLE:
            self.submit(_SIMPLE[cmd], 0.0)
            return {"ok": True, "cmd": cmd}
        if cmd == "override":
            top = 100.0 * self.ceiling
            value = _number(request.get("value"))
            if value is None or not 0.0 <= value <= top:
                return {"ok": False, "error": f"override: value must be a number of percent, 0 .. {top:g}, "
                                              f"got {request.get('value')!r}"}
            self.submit(Code.OVERRIDE, value / 100.0)
            return {"ok": True, "cmd": cmd, "value": value}
        if "rate" not in request:
            return self._status_line()
        rate = _number(request["rate"])
        if rate is None or not 0.0 < rate <= MAX_STATUS_RATE:
            return {"ok": False, "error": f"status: rate must be a number of Hz, above 0 and at most "
                                          f"{MAX_STATUS_RATE:g}, got {request['rate']!r}"}
        if client is not None:
            client.period = 1.0 / rate
            client.due = time.monotonic()
        return {"ok": True, "cmd": cmd, "rate": rate}


def _number(value) -> float | None:
    """A finite JSON number as a float; None for anything else (booleans included)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON")


def _line(answer: dict) -> bytes:
    return (json.dumps(answer, default=_plain, allow_nan=False) + "\n").encode()


def request(directory: str | Path, message: dict, timeout: float | None = 5.0) -> Iterator[dict]:
    """Send one request to the run whose log is in `directory`; its answers as they come, until it closes.

    A command has one answer; a status stream goes on until the caller stops iterating.
    `ControlError` when no run serves the directory or the answers stop for `timeout` s.
    """
    path = socket_path(directory)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.settimeout(timeout)
        try:
            sock.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError):
            raise ControlError(f"{path}: no run is serving it") from None
        except OSError as exc:
            raise ControlError(f"{path}: {exc.strerror or exc}") from None
        sock.sendall(_line(message))
        reader = sock.makefile("rb")
        while True:
            try:
                line = reader.readline(MAX_BACKLOG)
            except TimeoutError:
                raise ControlError(f"{path}: no answer in {timeout:g} s") from None
            except OSError as exc:
                if exc.errno in (errno.ECONNRESET, errno.EPIPE):
                    return
                raise
            if not line:
                return
            yield json.loads(line)
    finally:
        sock.close()
