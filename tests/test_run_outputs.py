"""A G-code job whose spindle and coolant are wired, run on the virtual bus and checked on its frames.

The spindle is bits 16 and 17 of drive 2's digital outputs (0x60FE:1, on the simulated
drive's own SDO server), the flood coolant bit 0 of a CiA 401 node's first output block
(canopen's `LocalNode`, with the fail-safe objects 0x6206 / 0x6207).
"""

import json
import struct

import can
import canopen
import numpy as np
import pytest

from orthoglide.config.job import load_job
from orthoglide.run.run import RunFailed

from conftest import machine_text
from runcheck import read_frames, sdo_download
from test_outputs import io_node
from test_run import channel_name, run_with

SPIN_UP = 0.4
MACHINE = machine_text(**{"home:": "home: [0.0, 0.75, 0.75]\noutputs:\n"
                                   f"  spindle: {{node_id: 2, object: '0x60FE:1', bit: 16, settle: {SPIN_UP}}}\n"
                                   "  spindle_reverse: {node_id: 2, object: '0x60FE:1', bit: 17}\n"
                                   "  coolant_flood: {node_id: 10, object: '0x6200:1', bit: 0}"})
PROGRAM = "G21 G90\nG0 X100 Y550\nS8000 M3\nG1 X130 F3000\nM8\nG1 Y560\nM4\nG1 X120\nM9 M5\nM30\n"


def job_of(job_files):
    return load_job(job_files("machine: machine.yaml\nstrategy: optimal\ngcode:\n  program: |\n"
                              + "".join(f"    {line}\n" for line in PROGRAM.splitlines()), MACHINE))


@pytest.fixture
def io(request):
    """The CiA 401 node on the run's channel, with its fail-safe objects."""
    bus = can.Bus(interface="virtual", channel=channel_name(request))
    network = canopen.Network(bus)
    network.notifier = can.Notifier(bus, network.listeners, 0.01)
    node = io_node(network, 10)
    for index, name in ((0x6206, "Error mode"), (0x6207, "Error value")):
        array = canopen.objectdictionary.ODArray(name, index)
        for sub in (0, 1):
            var = canopen.objectdictionary.ODVariable(f"{name} {sub}", index, sub)
            var.data_type, var.access_type, var.default = canopen.objectdictionary.UNSIGNED8, "rw", 1 if sub == 0 else 0x55
            array.add_member(var)
        node.object_dictionary.add_object(array)
    yield node
    network.notifier.stop()
    bus.shutdown()


def downloads(frames, node, index, subindex):
    """(frame number, value) of the expedited SDO downloads of index:subindex to node."""
    return [(k, v) for k, f in enumerate(frames) if (v := sdo_download(f, node, index)) is not None
            and f[1][3] == subindex]


def test_the_wired_outputs_switch_at_their_events_cycles_and_are_off_at_the_end(job_files, tmp_path, request, io):
    job = job_of(job_files)
    result = run_with(job, tmp_path, request)
    assert result.loop.outcome == "completed"
    frames = read_frames(tmp_path)
    syncs = np.cumsum([cob == 0x080 for cob, _ in frames])              # SYNCs sent up to each frame
    events = json.loads((tmp_path / "summary.json").read_text())["tool_events"]
    cycle = {e["kind"]: e["cycle"] for e in events}
    spindle = downloads(frames, 2, 0x60FE, 1)
    coolant = downloads(frames, 10, 0x6200, 1)
    first_sync = int(np.argmax(syncs > 0))
    # bring-up: the drive's output bits enabled, everything off, the I/O node's fail-safe set
    mask = downloads(frames, 2, 0x60FE, 2)
    assert [v for _, v in mask] == [0b11 << 16] and mask[0][0] < first_sync
    assert [v for k, v in spindle if k < first_sync] == [0] and [v for k, v in coolant if k < first_sync] == [0]
    assert [v for _, v in downloads(frames, 10, 0x6206, 1)] == [0xFF]
    assert [v for _, v in downloads(frames, 10, 0x6207, 1)] == [0]
    # the cyclic phase: each write right after the SYNC of its event's cycle (at 100 %: row = cycle)
    during = [(int(syncs[k]) - 1, v) for k, v in spindle if k > first_sync][:3]
    assert during == [(cycle["spindle_cw"], 1 << 16), (cycle["spindle_ccw"], 0b11 << 16), (cycle["spindle_stop"], 0)]
    during = [(int(syncs[k]) - 1, v) for k, v in coolant if k > first_sync][:2]
    assert during == [(cycle["coolant_flood"], 1), (cycle["coolant_off"], 0)]
    assert [e["outputs"] for e in events if e["kind"] == "spindle_cw"] == [["node 2 0x60FE:1 = 0x10000"]]
    # bring-down switched everything off again, on the nodes themselves
    assert [v for k, v in spindle if syncs[k] == syncs[-1]][-1:] == [0] and io.sdo[0x6200][1].raw == 0
    # the motion waited for the spindle's spin-up at M3 (and M4: reversing is a change too)
    sent = np.array([struct.unpack("<Hi", d)[1] for cob, d in frames if cob == 0x201])
    settle = round(SPIN_UP / job.machine.motion.cycle_time)
    still = sent[cycle["spindle_cw"]:cycle["spindle_cw"] + settle]
    assert np.ptp(still) <= 10                         # at rest (Ruckig's stream holds within 0.1 um)
    assert np.ptp(sent[cycle["spindle_cw"] + settle:cycle["spindle_cw"] + settle + 300]) > 1000   # then it goes


def test_an_io_node_that_does_not_answer_refuses_the_run_before_anything_is_enabled(job_files, tmp_path, request):
    with pytest.raises(RunFailed, match=r"output node 10 \(NOT CONFIGURED\): read of 0x1000:0 failed: No SDO"):
        run_with(job_of(job_files), tmp_path, request)
    frames = read_frames(tmp_path)
    assert not any(cob == 0x080 for cob, _ in frames)                      # no SYNC: nothing moved
    assert all(sdo_download(f, n, 0x6040) != 0x0F for f in frames for n in (1, 2, 3))   # never enabled


def test_an_output_write_left_unanswered_mid_job_is_a_fault_that_stops_every_drive(job_files, tmp_path, request, io):
    silence = lambda sims: io.network.notifier.stop()           # noqa: E731  the I/O node stops answering
    with pytest.raises(RunFailed, match=r"output node 10: no answer to the write of 0x6200:1 within 50 ms"):
        run_with(job_of(job_files), tmp_path, request, silence, at=50)
    summary = json.loads((tmp_path / "summary.json").read_text())
    coolant_on = next(e["cycle"] for e in summary["tool_events"] if e["kind"] == "coolant_flood")
    assert summary["outcome"] == "fault" and coolant_on < summary["stop_cycle"] <= coolant_on + 60
    frames = read_frames(tmp_path)
    last_sync = max(k for k, f in enumerate(frames) if f[0] == 0x080)
    for node in (1, 2, 3):                                   # quick stop, then disabled, after the last SYNC
        words = [sdo_download(f, node, 0x6040) for f in frames[last_sync:]]
        assert 0x0002 in words, node
    assert [v for k, v in downloads(frames, 2, 0x60FE, 1) if k > last_sync] == [0]   # the spindle switched off
