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

import numpy as np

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
