"""The control channel: commands and status over the run's Unix socket, from other processes, and its refusals."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import pytest

from orthoglide.cli.main import main
from orthoglide.run.control import (MAX_BACKLOG, MAX_LINE, SOCKET_NAME, CommandQueue, ControlError, ControlServer,
                                    request, slot_status)
from orthoglide.servo.operate import COMMAND, STATUS, Code, Operator, State
from orthoglide.servo.shared import Slot
from orthoglide.stream.rate import Rate

SPAWN = multiprocessing.get_context("spawn")
CEILING = 1.2


class Recorder:
    """A submit that records what it is given, and a status source the test sets."""

    def __init__(self):
        self.submitted: list[tuple[Code, float]] = []
        self.state = {"state": "running", "override": 100.0, "pose": np.array([0.1, 0.55]), "kappa": np.float64(1.1)}

    def submit(self, code, value):
        self.submitted.append((code, value))

    def status(self):
        return dict(self.state)


@pytest.fixture
def served(tmp_path):
    recorder = Recorder()
    server = ControlServer(tmp_path, recorder.submit, recorder.status, ceiling=CEILING)
    yield server, recorder
    server.close()


def _connect(path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(5.0)
    sock.connect(str(path))
    return sock


def _try_to_send(sock: socket.socket, line: bytes) -> None:
    """Send as a refused peer would: the server refuses at accept, writes why and closes,
    so the send may meet a closed connection (EPIPE); the refusal is still there to read."""
    try:
        sock.sendall(line)
    except BrokenPipeError:
        pass


def _ask(sock: socket.socket, line: bytes) -> dict:
    sock.sendall(line)
    return json.loads(sock.makefile("rb").readline())


def _closed(reader) -> bool:
    """The server closed the connection: the end of the stream, or a reset (it closed with our request unread)."""
    try:
        return reader.readline() == b""
    except ConnectionResetError:
        return True


# -- from another process -------------------------------------------------------------------
def _client(directory, requests, answers):
    """Another process: each request on one connection, waiting for its answer before the next."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(10.0)
    sock.connect(os.path.join(directory, SOCKET_NAME))
    reader = sock.makefile("rb")
    for message in requests:
        sock.sendall((json.dumps(message) + "\n").encode())
        answers.put(json.loads(reader.readline()))
    sock.close()


def _servo(operator: Operator, status: Slot, taken: list, until: threading.Event) -> None:
    """The servo's side, as the loop does it: poll the command slot, step the rate, publish the status."""
    record = np.zeros((), STATUS)
    act = operator.act
    operator.act = lambda code, value, *words: (taken.append((Code(code), value)), act(code, value, *words))
    cycle = 0
    while not until.is_set():
        operator.poll()
        record["rate"] = operator.step()
        record["heartbeat"], record["echo"], record["cycle"] = cycle, operator.echo, cycle
        record["state"], record["override"] = int(operator.state), operator.override
        status.write(record)
        cycle += 1
        time.sleep(0.001)


def test_commands_from_another_process_reach_the_servo_in_order_through_one_writer(tmp_path):
    commands, status = Slot(COMMAND), Slot(STATUS)
    operator = Operator(Rate(np.linspace(0.0, 1.0, 20), CEILING), commands)
    read_status = slot_status(status)
    queue = CommandQueue(commands, lambda: read_status()["echo"])
    taken, done = [], threading.Event()
    servo = threading.Thread(target=_servo, args=(operator, status, taken, done))
    servo.start()
    answers = SPAWN.Queue()
    sent = [{"cmd": "hold"}, {"cmd": "override", "value": 50}, {"cmd": "resume"}, {"cmd": "override", "value": 110},
            {"cmd": "stop"}, {"cmd": "status"}]
    try:
        with ControlServer(tmp_path, queue.submit, read_status, ceiling=CEILING):
            client = SPAWN.Process(target=_client, args=(str(tmp_path), sent, answers))
            client.start()
            deadline = time.monotonic() + 30
            while (client.is_alive() or len(taken) < 5) and time.monotonic() < deadline:
                queue.forward()                        # the main thread: the slot's one writer
                time.sleep(0.005)
            client.join(5)
        deadline = time.monotonic() + 10
        while operator.state != State.STOPPED and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        done.set()
        servo.join()
        commands.close()
        status.close()
    assert client.exitcode == 0
    got = [answers.get(timeout=5) for _ in sent]
    assert [a["ok"] for a in got] == [True] * len(sent)
    # every command was taken, none replaced by the next before the servo saw it
    assert taken == [(Code.HOLD, 0.0), (Code.OVERRIDE, 0.5), (Code.RESUME, 0.0), (Code.OVERRIDE, 1.1),
                     (Code.STOP, 0.0)]
    assert operator.state == State.STOPPED and operator.override == 1.1
    assert got[-1]["status"]["state"] in ("running", "resuming", "stopping", "stopped", "holding", "held")


def test_the_queue_writes_the_next_command_only_once_the_servo_has_echoed_the_last():
    commands = Slot(COMMAND)
    try:
        echo = [commands.sequence]
        queue = CommandQueue(commands, lambda: echo[0])
        queue.submit(Code.HOLD)
        queue.submit(Code.OVERRIDE, 0.5)
        assert queue.forward() and commands.record["code"] == Code.HOLD
        assert not queue.forward() and commands.record["code"] == Code.HOLD     # not echoed yet: held back
        echo[0] = commands.sequence
        assert queue.forward() and commands.record["code"] == Code.OVERRIDE and commands.record["value"] == 0.5
        echo[0] = commands.sequence
        assert not queue.forward()                                              # nothing left
    finally:
        commands.close()


# -- answers and refusals -----------------------------------------------------------------------
@pytest.mark.parametrize("line, error", [
    (b"{hold}\n", "bad JSON"),
    (b"\xff\xfe\n", "bad JSON"),
    (b'["hold"]\n', 'one JSON object with a "cmd"'),
    (b'{"cmd": 3}\n', 'one JSON object with a "cmd"'),
    (b'{"cmd": "halt"}\n', "unknown command 'halt'"),
    (b'{"cmd": "hold", "value": 3}\n', "hold: unknown key 'value'"),
    (b'{"cmd": "override"}\n', "override: value must be a number of percent, 0 .. 120, got None"),
    (b'{"cmd": "override", "value": "80"}\n', "got '80'"),
    (b'{"cmd": "override", "value": true}\n', "got True"),
    (b'{"cmd": "override", "value": -1}\n', "got -1"),
    (b'{"cmd": "override", "value": 121}\n', "0 .. 120, got 121"),
    (b'{"cmd": "override", "value": NaN}\n', "got nan"),
    (b'{"cmd": "override", "value": 1e999}\n', "got inf"),
    (b'{"cmd": "status", "rate": 0}\n', "status: rate must be a number of Hz, above 0 and at most 100, got 0"),
    (b'{"cmd": "status", "rate": 101}\n', "got 101"),
])
def test_a_bad_request_is_answered_with_its_error_and_submits_nothing(served, line, error):
    server, recorder = served
    with _connect(server.path) as sock:
        answer = _ask(sock, line)
        assert answer["ok"] is False and error in answer["error"], answer
        assert _ask(sock, b'{"cmd": "resume"}\n') == {"ok": True, "cmd": "resume"}      # the connection goes on
    assert recorder.submitted == [(Code.RESUME, 0.0)]


def test_each_command_submits_its_code_and_the_override_as_a_rate(served):
    server, recorder = served
    with _connect(server.path) as sock:
        for cmd in ("hold", "resume", "stop", "estop"):
            assert _ask(sock, json.dumps({"cmd": cmd}).encode() + b"\n") == {"ok": True, "cmd": cmd}
        assert _ask(sock, b'{"cmd": "override", "value": 80}\n') == {"ok": True, "cmd": "override", "value": 80.0}
        assert _ask(sock, b'{"cmd": "override", "value": 120}\n')["ok"]
    assert recorder.submitted == [(Code.HOLD, 0.0), (Code.RESUME, 0.0), (Code.STOP, 0.0), (Code.ESTOP, 0.0),
                                  (Code.OVERRIDE, 0.8), (Code.OVERRIDE, 1.2)]


def test_a_status_line_carries_numpy_values_as_json(served):
    server, recorder = served
    answer = next(request(server.path.parent, {"cmd": "status"}))
    assert answer == {"ok": True, "status": {"state": "running", "override": 100.0, "pose": [0.1, 0.55],
                                             "kappa": 1.1}}


def test_an_overlong_request_is_refused_and_its_connection_closed(served):
    server, recorder = served
    with _connect(server.path) as sock:
        sock.sendall(b'{"cmd": "hold", "pad": "' + b"x" * MAX_LINE + b'"}\n{"cmd": "hold"}\n')
        reader = sock.makefile("rb")
        assert json.loads(reader.readline()) == {"ok": False, "error": f"a request is at most {MAX_LINE} bytes"}
        assert _closed(reader)                                            # closed, the rest not read
    assert recorder.submitted == []


def test_a_request_without_its_newline_grows_no_buffer_past_the_limit(served):
    server, recorder = served
    with _connect(server.path) as sock:
        sock.sendall(b"x" * (4 * MAX_LINE))
        assert json.loads(sock.makefile("rb").readline())["error"] == f"a request is at most {MAX_LINE} bytes"


# -- who may connect ---------------------------------------------------------------------------
def test_the_socket_is_the_run_users_alone(served):
    server, _ = served
    mode = os.stat(server.path).st_mode
    assert stat.S_ISSOCK(mode) and stat.S_IMODE(mode) == 0o600
    assert os.stat(server.path).st_uid == os.getuid()


def test_a_peer_of_another_user_is_refused_by_its_kernel_credentials(tmp_path):
    """The peer's uid comes from SO_PEERCRED: this process's own, refused by a server that serves another user."""
    recorder = Recorder()
    with ControlServer(tmp_path, recorder.submit, recorder.status, ceiling=CEILING, uid=os.getuid() + 1) as server:
        with _connect(server.path) as sock:
            _try_to_send(sock, b'{"cmd": "hold"}\n')
            reader = sock.makefile("rb")
            answer = json.loads(reader.readline())
            assert answer == {"ok": False, "error": f"refused: the peer's user {os.getuid()} is not the run's "
                                                    f"user {os.getuid() + 1}"}
            assert _closed(reader)
    assert recorder.submitted == []


OTHER_USER = 65534                                                   # nobody


def _as_other_user(path, answers):
    """Another process that becomes another user, then tries the socket."""
    os.setgroups([])
    os.setgid(OTHER_USER)
    os.setuid(OTHER_USER)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(10.0)
    try:
        sock.connect(path)
    except PermissionError:
        answers.put("EACCES")
        return
    _try_to_send(sock, b'{"cmd": "estop"}\n')
    answers.put(sock.makefile("rb").readline().decode())


@pytest.mark.skipif(os.geteuid() != 0, reason="becoming another user needs root")
@pytest.mark.parametrize("opened", [False, True], ids=["mode-0600", "mode-opened-to-all"])
def test_another_user_cannot_connect_and_a_socket_opened_to_all_still_refuses_it(opened):
    """As root: a child process of user nobody. The file mode stops it; with the mode opened up
    (0666, as a wrong umask or chmod would), the peer check still refuses it."""
    recorder = Recorder()
    directory = tempfile.mkdtemp()
    os.chmod(directory, 0o711)                                      # nobody may reach the socket's name
    try:
        with ControlServer(directory, recorder.submit, recorder.status, ceiling=CEILING) as server:
            if opened:
                os.chmod(server.path, 0o666)
            answers = SPAWN.Queue()
            child = SPAWN.Process(target=_as_other_user, args=(str(server.path), answers))
            child.start()
            child.join(30)
            said = answers.get(timeout=5)
    finally:
        os.rmdir(directory)
    assert child.exitcode == 0
    if opened:
        assert json.loads(said) == {"ok": False, "error": f"refused: the peer's user {OTHER_USER} is not the "
                                                          f"run's user {os.getuid()}"}
    else:
        assert said == "EACCES"
    assert recorder.submitted == []


# -- the status stream -------------------------------------------------------------------------
def test_status_streams_at_the_asked_rate(served):
    server, _ = served
    lines, start = 0, None
    for answer in request(server.path.parent, {"cmd": "status", "rate": 50}):
        if "status" not in answer:
            assert answer == {"ok": True, "cmd": "status", "rate": 50}
            continue
        start = time.monotonic() if start is None else start
        lines += 1
        if time.monotonic() - start >= 2.0:
            break
    elapsed = time.monotonic() - start
    assert lines <= 50 * elapsed + 2            # never faster than asked
    assert lines >= 0.7 * 50 * elapsed          # and close to it on a loaded machine


def test_a_client_that_does_not_read_its_stream_is_disconnected_and_others_are_served(tmp_path):
    recorder = Recorder()
    recorder.state["padding"] = "x" * 20000
    with ControlServer(tmp_path, recorder.submit, recorder.status, ceiling=CEILING) as server:
        with _connect(server.path) as idle:
            idle.sendall(b'{"cmd": "status", "rate": 100}\n')
            time.sleep(3.0)                       # ~300 lines of 20 kB: far past the kernel's buffer and the backlog
            assert next(request(tmp_path, {"cmd": "hold"})) == {"ok": True, "cmd": "hold"}
            idle.settimeout(5.0)
            received = 0
            try:
                while chunk := idle.recv(1 << 16):
                    received += len(chunk)
            except ConnectionResetError:
                pass
            assert received < 300 * 20000 and received > MAX_BACKLOG / 2     # some lines, then the end


# -- its life ------------------------------------------------------------------------------------
def test_close_ends_the_thread_closes_connections_and_removes_the_socket(tmp_path):
    recorder = Recorder()
    before = set(threading.enumerate())
    server = ControlServer(tmp_path, recorder.submit, recorder.status, ceiling=CEILING)
    streaming = _connect(server.path)
    streaming.sendall(b'{"cmd": "status", "rate": 20}\n')
    assert json.loads(streaming.makefile("rb").readline())["ok"]
    server.close()
    assert set(threading.enumerate()) == before
    assert not (tmp_path / SOCKET_NAME).exists()
    streaming.settimeout(5.0)
    reader = streaming.makefile("rb")
    while not _closed(reader):                  # what was under way, then the end
        pass
    streaming.close()
    server.close()                               # twice is harmless


def test_a_stale_socket_is_replaced_and_a_live_one_or_another_file_refused(tmp_path):
    recorder = Recorder()
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(tmp_path / SOCKET_NAME))
    stale.close()                                # a run that died: the file stays, nobody listens
    with ControlServer(tmp_path, recorder.submit, recorder.status, ceiling=CEILING):
        assert next(request(tmp_path, {"cmd": "hold"}))["ok"]
        with pytest.raises(ControlError, match="another run is serving it"):
            ControlServer(tmp_path, recorder.submit, recorder.status, ceiling=CEILING)
        assert next(request(tmp_path, {"cmd": "resume"}))["ok"]       # the live one is untouched
    other = tmp_path / "other"
    other.mkdir()
    (other / SOCKET_NAME).write_text("a file")
    with pytest.raises(ControlError, match="exists and is not a socket"):
        ControlServer(other, recorder.submit, recorder.status, ceiling=CEILING)
    deep = tmp_path / ("d" * 120)
    deep.mkdir()
    with pytest.raises(ControlError, match="longer than 107 bytes"):
        ControlServer(deep, recorder.submit, recorder.status, ceiling=CEILING)


# -- orthoglide ctl ------------------------------------------------------------------------------
def test_ctl_sends_a_command_and_prints_its_answer(served, capsys):
    server, recorder = served
    assert main(["ctl", str(server.path.parent), "override", "80"]) == 0
    assert json.loads(capsys.readouterr().out) == {"ok": True, "cmd": "override", "value": 80.0}
    assert main(["ctl", str(server.path.parent), "hold"]) == 0
    assert recorder.submitted == [(Code.OVERRIDE, 0.8), (Code.HOLD, 0.0)]


@pytest.mark.parametrize("argv, error", [
    (["override", "500"], "override: value must be a number of percent, 0 .. 120, got 500.0"),
    (["override"], "ctl override: give the override in percent"),
    (["hold", "3"], "ctl hold: takes no value"),
    (["override", "nan"], "ctl override: nan is not a number"),
    (["status", "--count", "0"], "ctl --count 0: give at least 1 line"),
])
def test_ctl_refusals_are_one_line_and_exit_2(served, capsys, argv, error):
    server, recorder = served
    assert main(["ctl", str(server.path.parent)] + argv) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith("error: ") and error in captured.err
    assert captured.err.count("\n") == 1
    assert recorder.submitted == []


def test_ctl_without_a_run_says_so(tmp_path, capsys):
    assert main(["ctl", str(tmp_path), "hold"]) == 2
    assert capsys.readouterr().err == f"error: {tmp_path / SOCKET_NAME}: no run is serving it\n"


def test_ctl_status_prints_count_lines(served, capsys):
    server, _ = served
    assert main(["ctl", str(server.path.parent), "status", "40", "--count", "3"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert lines[0] == {"ok": True, "cmd": "status", "rate": 40.0}
    assert [line["status"]["state"] for line in lines[1:]] == ["running"] * 3


def test_ctl_status_runs_until_ctrl_c_in_another_process(served):
    server, _ = served
    ctl = subprocess.Popen([sys.executable, "-m", "orthoglide", "ctl", str(server.path.parent), "status", "20"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert json.loads(ctl.stdout.readline())["ok"]                # the answer, then status lines
        for _ in range(3):
            assert json.loads(ctl.stdout.readline())["status"]["state"] == "running"
        ctl.send_signal(signal.SIGINT)
        assert ctl.wait(10) == 130
        assert ctl.stderr.read() == ""
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait()
