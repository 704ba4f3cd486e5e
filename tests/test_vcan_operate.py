"""Commissioning on a real SocketCAN vcan0: every operation a separate `orthoglide` process,
the simulated drives `orthoglide sim-drives` processes that keep their state between them.

Run through tools/with-vcan, as the other vcan tests (20 ms cycle: the guest is slow).
"""

from __future__ import annotations

import json
import signal
import subprocess
import time

import numpy as np
import pytest

from orthoglide.config.machine import load_machine
from orthoglide.drivers import cia402 as ds
from orthoglide.drivers.scaling import to_counts
from orthoglide.run.run import home_counts_of
from orthoglide.stream.validate import encode

from conftest import machine_text
from test_vcan import CHANNEL, JOB, Bench, orthoglide, wait_for_motion

pytestmark = pytest.mark.vcan

BUS = ["--bus", "socketcan", "--channel", CHANNEL]
# sim-drives' home switch is at 0 counts of power-on, an index pulse every 1e6 counts
HOMING = {
    "table:    {node_id": "table:    {node_id: 1, counts_per_meter: 100000000, following_error: 0.002, "
                          "homing: {method: 37, position: 0.25, speeds: [0.5, 0.05], acceleration: 5.0}}",
    "slider_a: {node_id": "slider_a: {node_id: 2, counts_per_meter: 100000000, following_error: 0.002, "
                          "homing: {method: 21, position: 0.001, speeds: [0.5, 0.05], acceleration: 5.0}}",
    "slider_b: {node_id": "slider_b: {node_id: 3, counts_per_meter: 100000000, following_error: 0.002, "
                          "homing: {method: 34, position: 0.8, speeds: [0.5, 0.05], acceleration: 5.0}}",
}


@pytest.fixture
def machine_path(job_files):
    text = machine_text(**{"interface:": "interface: socketcan", "channel:": f"channel: {CHANNEL}",
                           "cycle_time:": "cycle_time: 0.02", "waypoint_interval:": "waypoint_interval: 0.02",
                           "heartbeat_period:": "heartbeat_period: 0.5",
                           "controller_heartbeat_period:": "controller_heartbeat_period: 0.5",
                           "feedback_timeout_cycles:": "feedback_timeout_cycles: 50", **HOMING})
    return job_files(JOB, text + "homing_order: [slider_b, slider_a, table]\n").parent / "machine.yaml"


@pytest.fixture
def bench(tmp_path, machine_path):
    bench = Bench(tmp_path, machine_path)
    yield bench
    bench.stop()


def command(*args, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run(orthoglide(*args), capture_output=True, text=True, timeout=timeout)


def status(machine_path) -> dict:
    done = command("status", "--machine", str(machine_path), "--json", *BUS)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_commissioning_across_processes_on_vcan0(tmp_path, machine_path, bench):
    machine = load_machine(machine_path)
    before = status(machine_path)
    assert [d["counts"] for d in before["drives"]] == home_counts_of(machine)
    assert [d["referenced"] for d in before["drives"]] == ["no"] * 3
    refused = command("run", str(machine_path.parent / "job.yaml"), *BUS, "--log", str(tmp_path / "run"),
                      "--no-realtime")
    assert refused.returncode == 2 and "slider_b, slider_a, table not referenced" in refused.stderr, refused.stderr

    homed = command("home", "--machine", str(machine_path), *BUS, "--log", str(tmp_path / "home"))
    assert homed.returncode == 0, homed.stderr
    offsets = [int(to_counts(np.array([d.homing.position]), d.counts_per_meter, d.sign, d.offset)[0])
               for d in machine.drives]
    after = status(machine_path)
    assert [d["counts"] for d in after["drives"]] == offsets
    assert [d["referenced"] for d in after["drives"]] == ["yes"] * 3
    assert [d["state"] for d in after["drives"]] == ["SWITCH ON DISABLED"] * 3

    target = np.array([-0.2, 0.9, 0.5])
    moved = command("move", "--machine", str(machine_path), "--joints", *map(str, target), *BUS,
                    "--log", str(tmp_path / "move"), "--no-realtime")
    assert moved.returncode == 0, moved.stderr
    counts = np.array([d["counts"] for d in status(machine_path)["drives"]])
    assert np.abs(counts - encode(machine, target[None])[0]).max() <= 1

    jog = command("jog", "--machine", str(machine_path), "table", "5", *BUS, "--log", str(tmp_path / "jog"),
                  "--no-realtime")
    assert jog.returncode == 2 and "outside its soft limits" in jog.stderr, jog.stderr
    assert [d["counts"] for d in status(machine_path)["drives"]] == counts.tolist()

    # a controller killed mid-move: every drive faults by itself on the lost heartbeat; reset clears it
    long_move = subprocess.Popen(orthoglide("move", "--machine", str(machine_path), "--joints", "0.8", "0.3", "1.2",
                                            *BUS, "--log", str(tmp_path / "killed"), "--no-realtime"),
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_motion(tmp_path / "killed", 5)
    long_move.send_signal(signal.SIGKILL)
    long_move.wait(30)
    time.sleep(1.5 + 3.0)                  # the consumer time, and the guest's slowness
    faulted = status(machine_path)
    assert [(d["state"], d["error_code"]) for d in faulted["drives"]] == [("FAULT", ds.EMCY_HEARTBEAT)] * 3
    reset = command("reset", "--machine", str(machine_path), *BUS)
    assert reset.returncode == 0, reset.stderr
    assert reset.stdout.count("FAULT, error 0x8130 (life guard or heartbeat error) -> SWITCH ON DISABLED") == 3
    assert [d["state"] for d in status(machine_path)["drives"]] == ["SWITCH ON DISABLED"] * 3
