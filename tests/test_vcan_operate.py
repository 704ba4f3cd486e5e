"""Commissioning on a real SocketCAN vcan0: every operation a separate `orthoglide` process,
the simulated drives `orthoglide sim-drives` processes that keep their state between them.

Run through tools/with-vcan, as the other vcan tests (20 ms cycle: the guest is slow). The
refusals of move and jog are the host tests' (test_machine_ops.py): the guest runs each
command about twelve times slower.
"""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest

from orthoglide.config.machine import load_machine
from orthoglide.drivers import cia402 as ds
from orthoglide.drivers.scaling import to_counts
from orthoglide.run.run import home_counts_of
from orthoglide.stream.validate import encode

from bench import Bench, kill_controller, orthoglide, start_controller, wait_for_motion
from conftest import HOMING, machine_text
from test_vcan import CHANNEL, JOB, VCAN_MACHINE

pytestmark = pytest.mark.vcan

BUS = ["--bus", "socketcan", "--channel", CHANNEL]


@pytest.fixture
def machine_path(job_files):
    text = machine_text(**VCAN_MACHINE, **HOMING)
    return job_files(JOB, text + "homing_order: [slider_b, slider_a, table]\n").parent / "machine.yaml"


@pytest.fixture
def bench(tmp_path, machine_path):
    bench = Bench(tmp_path, machine_path, "socketcan", CHANNEL)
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

    jogged = command("jog", "--machine", str(machine_path), "table", "0.05", *BUS, "--log", str(tmp_path / "jog"),
                     "--no-realtime")
    assert jogged.returncode == 0, jogged.stderr
    target[0] += 0.05
    counts = np.array([d["counts"] for d in status(machine_path)["drives"]])
    assert np.abs(counts - encode(machine, target[None])[0]).max() <= 1

    # a controller killed mid-move: every drive faults by itself on the lost heartbeat; reset clears it
    long_move = start_controller("move", "--machine", str(machine_path), "--joints", "0.8", "0.3", "1.2",
                                 *BUS, "--log", str(tmp_path / "killed"), "--no-realtime")
    wait_for_motion(tmp_path / "killed", 5)
    kill_controller(long_move)
    time.sleep(1.5 + 3.0)                  # the consumer time, and the guest's slowness
    faulted = status(machine_path)
    assert [(d["state"], d["error_code"]) for d in faulted["drives"]] == [("FAULT", ds.EMCY_HEARTBEAT)] * 3
    reset = command("reset", "--machine", str(machine_path), *BUS)
    assert reset.returncode == 0, reset.stderr
    assert reset.stdout.count("FAULT, error 0x8130 (life guard or heartbeat error) -> SWITCH ON DISABLED") == 3
