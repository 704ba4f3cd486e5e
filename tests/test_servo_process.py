"""The servo process outlives a killed main process only to stop the machine: with the
controller's main process SIGKILLed mid-job, the servo process (told by PR_SET_PDEATHSIG)
brings every drive to rest on the path, within the limits, and disables it; no drive is
left enabled, none faults on the lost heartbeat. On the local bus, every part a process."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

from orthoglide.config.job import load_job
from orthoglide.model import kinematics as kin
from orthoglide.servo.clock import AWAKE_BUSY_TAIL_S, BUSY_TAIL_S, NO_IDLE_LATENCY, RESUME_LATENCY, servo_core
from orthoglide.stream.validate import count_quantum, decode

from bench import NODES, Bench, orthoglide, start_controller, wait_for_motion
from conftest import machine_text
from runcheck import read_frames, rpdo_targets

CHANNEL = "main-killed"
CENTRE, DIAMETER = np.array([0.1, 0.55]), 0.2
JOB = f"""machine: machine.yaml
strategy: optimal
path:
  - circle: {{centre: [{CENTRE[0]}, {CENTRE[1]}], diameter: {DIAMETER}, duration: 6.0}}
"""


def children(pid: int) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = open(f"/proc/{entry}/stat").read()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry))
    return found


def running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's exit is reaped by whatever init the machine has)."""
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_gone(pids: list[int], timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while any(running(p) for p in pids):
        assert time.monotonic() < end, "a process of the controller outlived its main process"
        time.sleep(0.05)


def test_a_killed_main_process_leaves_the_servo_process_to_stop_on_the_path_and_disable(runtime_dir, job_files,
                                                                                        tmp_path):
    job_path = job_files(JOB, machine_text(**{"channel:": f"channel: {CHANNEL}",
                                             "simulated_drives:": "simulated_drives: false"}))
    machine = load_job(job_path).machine
    bench = Bench(tmp_path, job_path.parent / "machine.yaml", "local", CHANNEL)
    try:
        run = start_controller("run", str(job_path), "--log", str(tmp_path / "run"), "--no-realtime")
        wait_for_motion(tmp_path / "run", 1500)
        helpers = children(run.pid)                          # the servo process (and multiprocessing's tracker)
        assert helpers
        run.send_signal(signal.SIGKILL)
        run.wait(30)
        killed_at = time.monotonic()
        wait_gone(helpers)
        stopped_in = time.monotonic() - killed_at
        said = run.stderr.read()
        status = subprocess.run(orthoglide("status", "--machine", str(job_path.parent / "machine.yaml"), "--json"),
                                capture_output=True, text=True, timeout=60)
        assert status.returncode == 0, status.stderr
    finally:
        bench.stop()
    assert "the run ended stopped (SIGTERM: the main process died" in said, said
    drives = json.loads(status.stdout)["drives"]
    assert [(d["state"], d["error_code"]) for d in drives] == [("SWITCH ON DISABLED", 0)] * 3
    sent = rpdo_targets(read_frames(tmp_path, bench.capture), NODES)
    cycles = round(6.0 / machine.motion.cycle_time)
    assert 1500 < len(sent) < cycles                          # the job did not run to its end
    assert stopped_in < 10.0
    # the stop stayed on the circle and within every joint's limits, and ended at rest
    rho = decode(machine, sent)
    tool = kin.forward(machine.geometry, rho, kin.joint_assembly_mode(machine.geometry, rho))
    on_path = np.abs(np.linalg.norm(tool - CENTRE, axis=1) - DIAMETER / 2) <= machine.motion.path_tolerance
    approached = int(np.argmax(on_path))                      # the run begins with the move to the path
    assert 0 < approached < 1500 and on_path[approached:].all()
    dt = machine.motion.cycle_time
    for order, limit in ((1, machine.max_velocity), (2, machine.max_acceleration), (3, machine.max_jerk)):
        rate = np.abs(np.diff(rho, n=order, axis=0)) / dt ** order
        assert np.all(rate <= limit + 2 ** order * count_quantum(machine) / dt ** order), order
    np.testing.assert_array_equal(sent[-20:], np.broadcast_to(sent[-1], (20, 3)))


@pytest.mark.parametrize("keep_awake", [True, False])
def test_the_servo_process_runs_on_its_core_kept_awake_if_asked_and_gives_the_core_back(runtime_dir, job_files,
                                                                                       tmp_path, keep_awake):
    core = servo_core()
    if core is None:
        pytest.skip("one core: the servo process is not pinned")
    job_path = job_files(JOB.replace("duration: 6.0", "duration: 2.0"),
                         machine_text(**{"channel:": "channel: core-awake",
                                         "keep_core_awake:": f"keep_core_awake: {str(keep_awake).lower()}"}))
    file = RESUME_LATENCY.format(core=core)
    writable = os.access(file, os.W_OK)
    before = open(file).read().strip() if writable else None
    awake = keep_awake and writable
    run = start_controller("run", str(job_path), "--log", str(tmp_path / "run"))
    wait_for_motion(tmp_path / "run", 200)
    during = open(file).read().strip() if writable else None
    out, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    servo = summary["servo"]
    assert servo["process"] and servo["core"] == core and servo["core_kept_awake"] == awake
    assert servo["busy_tail_us"] == pytest.approx((AWAKE_BUSY_TAIL_S if awake else BUSY_TAIL_S) * 1e6)
    assert 0 < summary["timing"]["spin_us"] <= servo["busy_tail_us"]     # the loop's clock spun that tail
    if writable:
        assert during == (NO_IDLE_LATENCY if keep_awake else before)
        assert open(file).read().strip() == before


def test_a_busy_tail_set_in_the_machine_file_is_the_loops(runtime_dir, job_files, tmp_path):
    job_path = job_files(JOB.replace("duration: 6.0", "duration: 2.0"),
                         machine_text(**{"channel:": "channel: busy-tail", "# busy_tail:": "busy_tail: 30.0e-6"}))
    done = subprocess.run(orthoglide("run", str(job_path), "--log", str(tmp_path / "run")), capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["servo"]["busy_tail_us"] == pytest.approx(30.0)
    assert 0 < summary["timing"]["spin_us"] <= 30.0


def test_memory_is_locked_before_the_drives_heartbeat_starts(runtime_dir, job_files, tmp_path):
    """mlockall holds up the servo process's other threads while it faults every page in (a
    quarter of a second seen on a loaded machine): done after bring-up, it held up the
    heartbeat thread past the drives' consumer time, and they faulted (EMCY 0x8130)."""
    job_path = job_files(JOB.replace("duration: 6.0", "duration: 2.0"),
                         machine_text(**{"channel:": "channel: locked-early"}))
    done = subprocess.run(orthoglide("run", str(job_path), "--log", str(tmp_path / "run")), capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    events = (tmp_path / "run" / "events.log").read_text().splitlines()
    locked = next(i for i, line in enumerate(events) if "memory locked" in line or "mlockall refused" in line)
    assert locked < next(i for i, line in enumerate(events) if "Sending NMT command" in line)
