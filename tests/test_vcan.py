"""Hardware-in-loop on a real SocketCAN vcan0: drives, controller and capture as separate processes.

Run through tools/with-vcan (the README's test command does): on a host with vcan0 up
they run there; elsewhere in a small Linux guest whose kernel has CAN. The machine is
the default one at a 20 ms cycle (and the drives given 1 s to answer), because Python
under the guest's software emulation is about twelve times slower than on the host.
"""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from orthoglide.config.job import load_job

from bench import NODES, Bench, kill_controller, start_controller, wait_for_motion
from conftest import machine_text
from runcheck import (check_feedback_followed, check_startup_sequence, check_targets_are_the_validated_setpoints,
                      read_frames, rpdo_targets)

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
JOB = """machine: machine.yaml
strategy: optimal
path:
  - circle: {centre: [0.1, 0.55], diameter: 0.2, duration: 3.0}
"""


# the default machine at a 20 ms cycle, the drives given 1 s to answer (the guest is slow)
VCAN_MACHINE = {"interface:": "interface: socketcan", "channel:": f"channel: {CHANNEL}",
                "cycle_time:": "cycle_time: 0.02", "waypoint_interval:": "waypoint_interval: 0.02",
                "heartbeat_period:": "heartbeat_period: 0.5",
                "controller_heartbeat_period:": "controller_heartbeat_period: 0.5",
                "feedback_timeout_cycles:": "feedback_timeout_cycles: 50"}


@pytest.fixture
def job_path(job_files):
    return job_files(JOB, machine_text(**VCAN_MACHINE))


@pytest.fixture
def bench(tmp_path, job_path):
    bench = Bench(tmp_path, job_path.parent / "machine.yaml", "socketcan", CHANNEL)
    yield bench
    bench.stop()


def start_run(tmp_path: Path, job_path: Path) -> subprocess.Popen:
    return start_controller("run", str(job_path), "--bus", "socketcan", "--channel", CHANNEL,
                            "--log", str(tmp_path / "run"), "--no-realtime")


def test_job_runs_across_processes_on_vcan0(tmp_path, job_path, bench):
    run = start_run(tmp_path, job_path)
    out, err = run.communicate(timeout=600)
    assert run.returncode == 0, err
    assert "completed" in out
    bench.stop()
    machine = load_job(job_path).machine
    frames = read_frames(tmp_path / "run", bench.capture)
    for node in NODES:
        check_startup_sequence(frames, node)
    sent = check_targets_are_the_validated_setpoints(tmp_path / "run", NODES, bench.capture)
    assert len(sent) > 150
    check_feedback_followed(tmp_path / "run", [d.following_error for d in machine.drives],
                            [d.counts_per_meter for d in machine.drives], bench.capture)


def test_killed_drive_process_stops_the_others_and_fails_the_run(tmp_path, job_path, bench):
    run = start_run(tmp_path, job_path)
    wait_for_motion(tmp_path / "run", 40)
    bench.processes["drive2"].kill()
    out, err = run.communicate(timeout=300)
    assert run.returncode == 1, (out, err)
    assert "drive 2" in err and "all drives stopped" in err
    bench.stop()
    frames = read_frames(tmp_path / "run", bench.capture)
    sent = rpdo_targets(frames, NODES)
    assert len(sent) < len(np.loadtxt(tmp_path / "run" / "setpoints.csv", delimiter=",", skiprows=1))
    last_sync = max(i for i, f in enumerate(frames) if f[0] == 0x080)
    for node in (1, 3):                      # the drives still alive were stopped by SDO
        assert any(f[0] == 0x600 + node and f[1][1:3] == b"\x40\x60" for f in frames[last_sync:]), node


def test_ctrl_c_ends_in_a_controlled_stop_on_vcan0(tmp_path, job_path, bench):
    run = start_run(tmp_path, job_path)
    wait_for_motion(tmp_path / "run", 60)
    run.send_signal(signal.SIGINT)
    out, err = run.communicate(timeout=300)
    assert run.returncode == 130, (out, err)
    assert "stopped: interrupted (SIGINT)" in out
    bench.stop()
    machine = load_job(job_path).machine
    sent = rpdo_targets(read_frames(tmp_path / "run", bench.capture), NODES)
    position = sent / np.array([d.counts_per_meter for d in machine.drives])
    setpoints = np.loadtxt(tmp_path / "run" / "setpoints.csv", delimiter=",", skiprows=1)
    assert len(sent) < len(setpoints)
    dt = machine.motion.cycle_time
    for order, limit in ((1, machine.max_velocity), (2, machine.max_acceleration), (3, machine.max_jerk)):
        diff = np.abs(np.diff(position, n=order, axis=0)) / dt ** order
        slack = 2 ** order * 0.5 / 1e8 / dt ** order
        assert np.all(diff <= limit * (1 + 1e-6) + slack), order
    np.testing.assert_array_equal(sent[-1], sent[-2])


def test_drives_leave_operation_enabled_by_themselves_when_the_controller_is_killed(tmp_path, job_path, bench):
    """SIGKILL: no finally, no quick stop. The drives consume the controller's heartbeat
    (0x1016, 3 periods of 0.5 s): each faults (0x6007) with EMCY 0x8130 and goes NMT
    pre-operational (0x1029) on its own, as a real drive does when the cable is pulled."""
    import canopen

    from orthoglide.drivers import EDS_PATH
    from orthoglide.drivers import cia402 as ds

    run = start_run(tmp_path, job_path)
    wait_for_motion(tmp_path / "run", 40)
    kill_controller(run)
    killed = time.monotonic()
    time.sleep(1.5 + 3.0)                    # the consumer time, and the guest's slowness
    network = canopen.Network()
    network.connect(interface="socketcan", channel=CHANNEL)
    try:
        for node in NODES:
            remote = network.add_node(node, str(EDS_PATH))
            remote.sdo.RESPONSE_TIMEOUT = 5.0
            state = ds.state_of(int.from_bytes(remote.sdo.upload(0x6041, 0), "little"))
            assert state == "FAULT", (node, state)
            code = int.from_bytes(remote.sdo.upload(0x603F, 0), "little")
            assert code == ds.EMCY_HEARTBEAT, (node, hex(code))
    finally:
        network.disconnect()
    bench.stop()
    frames = read_frames(tmp_path / "run", bench.capture)
    enabled = [i for i, f in enumerate(frames) if f[0] == 0x080]           # SYNCs: the drives were running
    assert len(enabled) >= 40, len(enabled)
    for node in NODES:
        after = frames[enabled[-1]:]
        assert (0x080 + node, bytes([0x30, 0x81])) in [(c, d[:2]) for c, d in after], f"drive {node}: no EMCY 0x8130"
        assert (0x700 + node, bytes([ds.NMT_PRE_OPERATIONAL])) in after, f"drive {node}: not pre-operational"
    assert time.monotonic() - killed < 120
