"""A run whose log cannot be written stops, says why in one line, and keeps what it could write.

The failure is real, not simulated: the run is a child process whose files may not grow
past a size (RLIMIT_FSIZE, as a full disk or a quota would stop them), so the bus capture
fails part-way through the job.
"""

import json
import resource
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import PAPER_JOB

FILE_LIMIT = 1_500_000          # bytes: the capture reaches it some 4 s into the 10 s paper job


def limit_file_size():
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)          # a write past the limit fails with EFBIG instead
    resource.setrlimit(resource.RLIMIT_FSIZE, (FILE_LIMIT, FILE_LIMIT))


def test_a_run_log_that_cannot_be_written_stops_the_job_with_one_line(tmp_path):
    run = subprocess.run([sys.executable, "-m", "orthoglide", "run", str(PAPER_JOB), "--no-realtime",
                          "--log", str(tmp_path / "run")], preexec_fn=limit_file_size,
                         capture_output=True, text=True, timeout=120)
    errors = [line for line in run.stderr.splitlines() if line.startswith("error:")]
    assert run.returncode == 1, run.stderr
    assert len(errors) == 1 and "the run log is incomplete: bus.log: File too large" in errors[0]
    assert "Traceback" not in run.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["outcome"] == "fault" and "bus.log" in summary["run_log_failure"]
    # stopped part-way (a controlled stop), not run to its end with nothing recorded
    assert summary["stop_cycle"] < summary["stream_cycles"] - 1000
    assert (tmp_path / "run" / "bus.log").stat().st_size == FILE_LIMIT
    feedback = np.genfromtxt(tmp_path / "run" / "feedback.csv", delimiter=",", skip_header=1)
    assert len(feedback) == summary["cycles"]                   # the feedback is whole up to the stop


def test_a_reply_received_before_the_send_returns_is_recorded_after_the_request():
    """A drive may answer before the bus's send returns (virtual bus, a busy host): the
    capture, recording from two threads, must still put the request first in bus.log."""
    import queue

    import can

    from orthoglide.drivers import frames
    from orthoglide.servo.runlog import FRAME, CapturedBus, FrameReader
    from orthoglide.servo.shared import Ring

    class AnsweringBus(can.BusABC):
        """Answers every frame at once, and returns from send only 50 ms later."""
        def __init__(self):
            self.answers = queue.Queue()
            super().__init__(channel="answering")

        def send(self, msg, timeout=None):
            self.answers.put(frames.message(0x700 + msg.data[1], b"\x00"))
            time.sleep(0.05)                  # the receiver, unhindered, records the answer meanwhile

        def _recv_internal(self, timeout):
            try:
                return self.answers.get(timeout=timeout), False
            except queue.Empty:
                return None, False

    ring = Ring(FRAME, 64)
    bus = CapturedBus(AnsweringBus(), ring)
    receiver = threading.Thread(target=lambda: [bus.recv(1.0) for _ in range(3)])
    receiver.start()
    for node in (1, 2, 3):
        bus.send(frames.message(0x000, bytes([0x82, node])))
    receiver.join()
    messages, _ = FrameReader(ring).take()
    order = [(m.arbitration_id, bytes(m.data)) for m in messages]
    assert len(order) == 6
    for node in (1, 2, 3):                    # each answer after its request (the requests may come first)
        assert order.index((0x000, bytes([0x82, node]))) < order.index((0x700 + node, b"\x00")), order
    bus.shutdown()


def test_the_capture_records_both_directions_in_order_and_keeps_nothing_per_frame(tmp_path):
    """CapturedBus on the controller's own virtual connection: what it sent and what it
    received, in order, directions marked; 20,000 sends leave no block allocated; a
    writer that falls a whole ring behind is a failure of the run log, not silence."""
    import can

    from orthoglide.drivers import frames
    from orthoglide.servo.runlog import FRAME, CapturedBus, FrameReader, RunLog, RunLogError
    from orthoglide.servo.shared import Ring
    from orthoglide.servo.state import CycleRecords

    failures = []
    runlog = RunLog(tmp_path, CycleRecords(1), on_failure=failures.append)
    ring = Ring(FRAME, 1 << 12)
    runlog.capture(ring, "capture-test")
    peer = can.Bus(interface="virtual", channel="capture-test")
    bus = CapturedBus(can.Bus(interface="virtual", channel="capture-test"), ring)
    reader = FrameReader(ring)
    sync = frames.sync_message()
    rpdo = frames.message(0x201, bytes(range(6)))
    bus.send(rpdo)
    peer.send(frames.message(0x181, b"\x37\x12\x01\x02\x03\x04"))
    assert bus.recv(1.0).arbitration_id == 0x181
    bus.send(sync)
    messages, lost = reader.take()
    assert lost == 0
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in messages] == [
        (0x201, bytes(range(6)), False), (0x181, b"\x37\x12\x01\x02\x03\x04", True), (0x080, b"", False)]
    peer.shutdown()                           # no receiver whose queue would grow
    for _ in range(1000):                     # warm up whatever python-can caches
        bus.send(rpdo)
    before = sys.getallocatedblocks()
    for _ in range(20_000):
        bus.send(rpdo)
    assert sys.getallocatedblocks() - before < 100          # nothing kept per frame (20,000 sent)
    for _ in range(ring.capacity):            # the ring comes round before the writer takes it
        bus.send(sync)
    bus.shutdown()
    with pytest.raises(RunLogError, match=r"bus.log: \d+ frames lost"):
        runlog.close({})
    assert failures and "frames lost" in failures[0]
