"""Shared test helpers: the default machine and job files, and variants of them on disk."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"
MACHINE_FILE = CONFIG / "machine.yaml"
PAPER_JOB = CONFIG / "jobs" / "paper-circle.yaml"


# machine_text replacements: the default machine with a homing method per drive, as sim-drives
# homes (its home switch at 0 counts of power-on, an index pulse every 1e6 counts)
HOMING = {
    "table:    {node_id": "table:    {node_id: 1, counts_per_meter: 100000000, following_error: 0.002, "
                          "homing: {method: 37, position: 0.25, speeds: [0.5, 0.05], acceleration: 5.0}}",
    "slider_a: {node_id": "slider_a: {node_id: 2, counts_per_meter: 100000000, following_error: 0.002, "
                          "homing: {method: 21, position: 0.001, speeds: [0.5, 0.05], acceleration: 5.0}}",
    "slider_b: {node_id": "slider_b: {node_id: 3, counts_per_meter: 100000000, following_error: 0.002, "
                          "homing: {method: 34, position: 0.8, speeds: [0.5, 0.05], acceleration: 5.0}}",
}


def machine_text(**replacements: str) -> str:
    """The default machine file with whole lines replaced: {old line start: new line}."""
    lines = MACHINE_FILE.read_text().splitlines()
    for start, new in replacements.items():
        hits = [i for i, line in enumerate(lines) if line.lstrip().startswith(start)]
        assert len(hits) == 1, f"{start!r} matches {len(hits)} lines"
        indent = lines[hits[0]][: len(lines[hits[0]]) - len(lines[hits[0]].lstrip())]
        lines[hits[0]] = indent + new
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="session")
def job():
    """The paper's job on the shipped machine (read once: a Job is immutable)."""
    from orthoglide.config.job import load_job
    return load_job(PAPER_JOB)


@pytest.fixture(scope="session")
def stream(job):
    """The paper job's validated setpoint stream from the machine's home."""
    from orthoglide.plan.planner import schedule_job
    from orthoglide.run.checks import slowed_stream
    return slowed_stream(job, job.machine.home, schedule_job(job))


@pytest.fixture
def job_files(tmp_path):
    """write(job_text, machine=None) -> job path; the machine defaults to the shipped one."""

    def write(job: str, machine: str | None = None, name: str = "job.yaml") -> Path:
        (tmp_path / "machine.yaml").write_text(machine if machine is not None else MACHINE_FILE.read_text())
        path = tmp_path / name
        path.write_text(job)
        return path

    return write


PAPER_JOB_TEXT = """machine: machine.yaml
strategy: optimal
path:
  - circle: {centre: [0.1, 0.55], diameter: 0.8, duration: 10.0}
"""


@pytest.fixture(scope="session", autouse=True)
def private_local_buses():
    """This test session's local-bus channels in a folder of its own: two sessions at once (two
    worktrees, CI beside a developer) would otherwise meet on the same channel names, each
    run talking to the other's simulated drives."""
    with tempfile.TemporaryDirectory(prefix="lb") as directory:
        patch = pytest.MonkeyPatch()
        patch.setenv("XDG_RUNTIME_DIR", directory)
        yield directory
        patch.undo()


@pytest.fixture
def runtime_dir(monkeypatch):
    """XDG_RUNTIME_DIR (where the local bus keeps its sockets) in a short new folder: a Unix
    socket's path has at most 107 bytes."""
    with tempfile.TemporaryDirectory(prefix="lb") as directory:
        monkeypatch.setenv("XDG_RUNTIME_DIR", directory)
        yield directory
