"""`orthoglide run` against drives and adapters with real manners (issue 10).

The machine file's drive EDS, heartbeat watchdog, NMT reset and python-can interface with
its options reach the bus; `check` and `run` report one bus load, heartbeats counted; the
run log's capture comes from the controller's own connection (an adapter that allows one
per channel, as PCAN-Basic); the loop watches every drive's CiA 402 state; and whatever
ends a run (a bus refusing frames, a second Ctrl-C) leaves no drive enabled.
"""

import collections
import json
import os
import re
import signal
import struct
import threading
import time

import can
import numpy as np
import pytest

import adapterbus
from conftest import ROOT, machine_text
from orthoglide.cli.main import main
from orthoglide.config.job import load_job
from orthoglide.drivers import cia402 as ds
from orthoglide.drivers.busload import frame_bits
from orthoglide.drivers.sim_drive import SimulatedDrives
from orthoglide.run.run import RunFailed, home_counts_of, run_job
from orthoglide.servo.loop import RUNNING, RUNNING_MASK, status_problem
from runcheck import (RPDO1, SYNC, check_feedback_followed, check_startup_sequence,
                      check_targets_are_the_validated_setpoints, read_feedback, read_frames, sdo_download)
from test_run import NODES, SHORT_JOB, after_cycles

IPOS = ROOT / "tests" / "data" / "eds" / "ipos-like.eds"


def channel_of(request):
    return f"real-{request.node.name}"


def job_on(job_files, request, **machine):
    """The short job on a machine with these lines replaced, on this test's channel."""
    return load_job(job_files(SHORT_JOB, machine_text(**{"channel:": f"channel: {channel_of(request)}", **machine})))


def simulated(job, request, **options):
    machine = job.machine
    return SimulatedDrives("virtual", channel_of(request), list(NODES), positions=home_counts_of(machine),
                           eds=[d.eds for d in machine.drives], **options).start()


def run(job, tmp_path, request, action=None, at=600, interface="virtual"):
    sims = simulated(job, request)
    watcher = None
    if action is not None:
        watcher = threading.Thread(target=after_cycles, args=(tmp_path, at, action, sims), daemon=True)
        watcher.start()
    try:
        return run_job(job, interface=interface, channel=channel_of(request), log_dir=tmp_path,
                       realtime=False, simulated=sims), sims
    except RunFailed as exc:
        exc.sims = sims
        raise
    finally:
        if watcher is not None:
            watcher.join(5)
        sims.stop()


def check_run(tmp_path, machine):
    frames = read_frames(tmp_path)
    for node in NODES:
        check_startup_sequence(frames, node)
    check_targets_are_the_validated_setpoints(tmp_path, NODES)
    check_feedback_followed(tmp_path, [d.following_error for d in machine.drives],
                            [d.counts_per_meter for d in machine.drives])
    return frames


def cyclic_part(frames):
    syncs = [i for i, f in enumerate(frames) if f[0] == SYNC]
    return frames[syncs[0]:syncs[-1] + 1], len(syncs)


# ---------------------------------------------------------------- the machine file reaches the bus
def test_the_machine_files_eds_watchdog_and_nmt_reset_reach_the_drives(job_files, tmp_path, request):
    """slider_a is an iPOS-like drive (TPDO2 on every SYNC by default), no NMT reset, the
    controller's heartbeat as node 100: the run disables TPDO2, resets nothing, produces
    node 100's heartbeat and has each drive consume it."""
    (tmp_path / "eds").mkdir()
    (tmp_path / "eds" / "ipos.eds").write_bytes(IPOS.read_bytes())
    job = load_job(job_files(SHORT_JOB, machine_text(**{
        "channel:": f"channel: {channel_of(request)}", "nmt_reset:": "nmt_reset: none",
        "controller_node_id:": "controller_node_id: 100",
        "slider_a: {node_id": "slider_a: {node_id: 2, counts_per_meter: 100000000, following_error: 0.002, "
                              "eds: eds/ipos.eds}"})))
    assert job.machine.drives[1].eds == str(tmp_path / "eds" / "ipos.eds")
    log = tmp_path / "run"
    result, _ = run(job, log, request)
    assert result.loop.outcome == "completed"
    frames = read_frames(log)
    assert not [f for f in frames if f[0] == 0 and f[1][0] in (0x81, 0x82)], "an NMT reset was sent"
    cyclic, cycles = cyclic_part(frames)
    assert not [f for f in cyclic if f[0] == 0x280 + 2], "slider_a's TPDO2 still on the bus"
    assert len([f for f in cyclic if f[0] == 0x700 + 100]) >= cycles * job.machine.motion.cycle_time / 0.1 - 2
    for node in NODES:
        assert [f for f in frames if sdo_download(f, node, 0x1016) == 100 << 16 | 300], node
    check_targets_are_the_validated_setpoints(log, NODES)


def test_check_and_run_report_one_bus_load_counting_every_frame(job_files, tmp_path, request, capsys):
    job = job_on(job_files, request)
    assert main(["check", job.file]) == 0
    checked = re.search(r"bus load +(.*)", capsys.readouterr().out).group(1)
    cycle = job.machine.motion.cycle_time
    heartbeats = 4 * frame_bits(1) * cycle / 0.1                 # three drives and the controller
    bits = frame_bits(0) + 6 * frame_bits(6) + heartbeats
    assert checked.startswith(f"{bits / (1e6 * cycle) * 100:.1f} % worst case")
    result, _ = run(job, tmp_path, request)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["bus_load"] == checked
    # what the figure counts is what the bus carried in the cyclic part: 7 frames per SYNC
    # and 4 heartbeats per 0.1 s (of the wall clock: a stalled cycle delays SYNC, not them)
    messages = list(can.CanutilsLogReader(str(tmp_path / "bus.log")))
    syncs = [i for i, m in enumerate(messages) if m.arbitration_id == SYNC]
    cyclic = messages[syncs[0]:syncs[-1] + 1]
    beats = [m for m in cyclic if m.arbitration_id & 0x780 == 0x700]
    assert {m.arbitration_id for m in beats} == {0x701, 0x702, 0x703, 0x77F}
    kinds = collections.Counter(m.arbitration_id for m in cyclic if m not in beats)
    assert set(kinds) == {SYNC, 0x181, 0x182, 0x183, 0x201, 0x202, 0x203}, kinds
    # a drive's TPDO answers its SYNC, and on a loaded machine lands after the next ones:
    # count the answers from the first SYNC to the end of the log
    answers = collections.Counter(m.arbitration_id for m in messages[syncs[0]:]
                                  if m.arbitration_id in (0x181, 0x182, 0x183))
    kinds.update({tpdo: answers[tpdo] - kinds[tpdo] for tpdo in answers})
    assert all(len(syncs) - 1 <= n <= len(syncs) for n in kinds.values()), kinds  # the window's two ends
    seconds = cyclic[-1].timestamp - cyclic[0].timestamp
    assert abs(len(beats) - 4 * seconds / 0.1) <= 6, (len(beats), seconds)


# ---------------------------------------------------------------- any python-can interface, one connection
@pytest.fixture
def adapter(monkeypatch):
    adapterbus.register(monkeypatch)


def test_an_adapter_with_one_connection_per_channel_runs_and_bus_log_has_both_directions(
        adapter, job_files, tmp_path, request):
    """As PCAN-Basic: a second connection to the channel is refused, so the capture must
    come from the controller's own; bus.log holds what it sent (SDO, RPDOs, SYNC) and
    what it received (boot-ups, TPDOs), which the checks of runcheck read."""
    job = job_on(job_files, request, **{"interface:": "interface: adapter"})
    result, _ = run(job, tmp_path, request, interface="adapter")
    assert result.loop.outcome == "completed"
    check_run(tmp_path, job.machine)


def test_a_full_transmit_queue_for_a_few_frames_is_sent_again_within_the_cycle(
        adapter, job_files, tmp_path, request):
    job = job_on(job_files, request, **{"interface:": "interface: adapter",
                                        "# options:": "options: {refuse_from: 3000, refuse_count: 3}"})
    result, _ = run(job, tmp_path, request, interface="adapter")
    assert result.loop.outcome == "completed"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["send_retries"] >= 3
    check_run(tmp_path, job.machine)                  # every target still the validated one, in order


def test_a_bus_that_keeps_refusing_frames_stops_every_drive_and_exits_1(
        adapter, job_files, tmp_path, request, capsys):
    job = job_on(job_files, request, **{"interface:": "interface: adapter",
                                        "# options:": "options: {refuse_from: 3000, refuse_for: 0.05}"})
    sims = simulated(job, request)
    try:
        code = main(["run", job.file, "--log", str(tmp_path), "--no-realtime"])
    finally:
        sims.stop()
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert code == 1
    assert len(errors) == 1 and "the CAN bus refused a frame" in errors[0], err
    assert "No buffer space available" in errors[0] and "Traceback" not in err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "fault" and "the CAN bus refused a frame" in summary["reason"]
    for drive in sims.drives.values():
        assert drive.state == "SWITCH ON DISABLED" and drive.nmt_state == ds.NMT_PRE_OPERATIONAL, drive.id
    frames = read_frames(tmp_path)
    last_sync = max(i for i, f in enumerate(frames) if f[0] == SYNC)
    for node in NODES:
        controlwords = [sdo_download(f, node, 0x6040) for f in frames[last_sync:]]
        assert ds.CW_QUICK_STOP in controlwords and ds.CW_DISABLE_VOLTAGE in controlwords, node


# ---------------------------------------------------------------- the loop watches the 402 state
def test_statusword_checks_name_the_state_and_the_bits():
    oe = 0x1237                                       # OPERATION ENABLED, voltage, remote, following
    assert status_problem(oe) is None
    assert status_problem(0x0240) == "statusword 0x0240 says SWITCH ON DISABLED, not OPERATION ENABLED"
    assert status_problem(0x0217) == "statusword 0x0217 says QUICK STOP ACTIVE, not OPERATION ENABLED"
    assert status_problem(0x0218).endswith("says FAULT, not OPERATION ENABLED")
    assert status_problem(oe | 0x2000) == "statusword 0x3237 says following error (bit 13)"
    assert status_problem(oe | 0x80) is None                                  # a warning, not marked
    assert status_problem(oe | 0x880, 0x880) == ("statusword 0x1AB7 has bit 7 (warning), bit 11 (internal limit "
                                                 "active) set, which the machine file marks fatal")
    # the loop's vectorised test flags exactly the statuswords status_problem names
    words = np.arange(0x10000, dtype=np.uint16)
    for fatal in (0, 0x0880, 0xC000):
        flagged = (words & (RUNNING_MASK | fatal)) != RUNNING
        named = np.array([status_problem(w, fatal) is not None for w in words])
        np.testing.assert_array_equal(flagged, named)


def test_a_drive_dropping_to_switch_on_disabled_stops_the_job_at_once(job_files, tmp_path, request):
    job = job_on(job_files, request)
    with pytest.raises(RunFailed, match=r"drive 2 \(slider_a\): statusword 0x0240 says SWITCH ON DISABLED"):
        run(job, tmp_path, request, lambda sims: sims.inject(2, "disabled"))
    feedback = read_feedback(tmp_path)
    seen = np.flatnonzero(feedback[:, 6] == 0x0240)           # status2
    assert len(seen) and len(feedback) - 1 <= seen[0] + 1, (seen[:3], len(feedback))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "fault" and "SWITCH ON DISABLED" in summary["reason"]


def test_a_warning_the_machine_file_marks_fatal_stops_the_job(job_files, tmp_path, request):
    job = job_on(job_files, request, **{
        "slider_b: {node_id": "slider_b: {node_id: 3, counts_per_meter: 100000000, following_error: 0.002, "
                              "fatal_statusword_bits: [7]}"})
    with pytest.raises(RunFailed, match=r"drive 3 \(slider_b\): statusword 0x12B7 has bit 7 \(warning\) set"):
        run(job, tmp_path, request, lambda sims: sims.inject(3, "warning"))


def test_a_second_ctrl_c_during_the_controlled_stop_stops_every_drive_at_once(job_files, tmp_path, request):
    def twice(sims):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.03)                              # well within the stop ramp
        os.kill(os.getpid(), signal.SIGINT)

    job = job_on(job_files, request)
    with pytest.raises(RunFailed, match=r"interrupted \(SIGINT\) again during the controlled stop") as caught:
        run(job, tmp_path, request, twice, at=1000)
    for drive in caught.value.sims.drives.values():
        assert drive.state == "SWITCH ON DISABLED", drive.id
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "fault"
    sent = read_frames(tmp_path)
    rpdos = [struct.unpack("<Hi", d)[1] for c, d in sent if c == RPDO1 + 1]
    assert len(rpdos) < summary["stream_cycles"]
