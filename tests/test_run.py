"""`orthoglide run` on python-can's virtual bus with three simulated drives, checked on the frames."""

import json
import os
import signal
import struct
import threading
import time

import numpy as np
import pytest

from orthoglide.cli.main import main
from orthoglide.config.job import load_job
from orthoglide.config.machine import quick_stop_counts
from orthoglide.run.run import RunFailed, home_counts_of, run_job
from orthoglide.run.checks import check_job
from orthoglide.stream.rate import validate_sent
from orthoglide.drivers.sim_drive import SimulatedDrives

from conftest import PAPER_JOB, machine_text
from runcheck import (check_feedback_followed, check_startup_sequence, check_targets_are_the_validated_setpoints,
                      read_feedback, read_frames, rpdo_targets, sdo_download)

SHORT_JOB = """machine: machine.yaml
strategy: optimal
path:
  - circle: {centre: [0.1, 0.55], diameter: 0.2, duration: 2.0}
"""
NODES = (1, 2, 3)


def channel_name(request):
    return f"test-run-{request.node.name}"


def check_run(run, machine):
    frames = read_frames(run)
    for node in NODES:
        check_startup_sequence(frames, node)
    sent = check_targets_are_the_validated_setpoints(run, NODES)
    check_feedback_followed(run, [d.following_error for d in machine.drives],
                            [d.counts_per_meter for d in machine.drives])
    return sent


def test_paper_job_runs_end_to_end_on_the_virtual_bus(tmp_path, capsys, request):
    job = load_job(PAPER_JOB)
    code = main(["run", str(PAPER_JOB), "--channel", channel_name(request), "--log", str(tmp_path)])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "completed: the job ran to its end" in out.out
    sent = check_run(tmp_path, job.machine)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "completed"
    assert len(sent) == summary["stream_cycles"] + 20           # the stream, then the hold
    assert summary["cycles"] == len(sent)


@pytest.fixture
def short_job(job_files):
    return load_job(job_files(SHORT_JOB))


def after_cycles(directory, cycles, action, sims, timeout=60.0):
    """Call `action(sims)` once the run's feedback log has `cycles` rows (it is flushed mid-job)."""
    end = time.monotonic() + timeout
    feedback = directory / "feedback.csv"
    while time.monotonic() < end:
        if feedback.exists() and feedback.read_text().count("\n") > cycles:
            action(sims)
            return
        time.sleep(0.02)


def run_with(job, tmp_path, request, action=None, at=800):
    """Run the job on the virtual bus; `action(sims)` is called `at` cycles into the loop."""
    channel = channel_name(request)
    machine = job.machine
    sims = SimulatedDrives("virtual", channel, list(NODES), positions=home_counts_of(machine))
    sims.start()
    watcher = None
    if action is not None:
        watcher = threading.Thread(target=after_cycles, args=(tmp_path, at, action, sims), daemon=True)
        watcher.start()
    try:
        return run_job(job, interface="virtual", channel=channel, log_dir=tmp_path, realtime=False,
                       simulated=sims)
    finally:
        if watcher is not None:
            watcher.join(5)
        sims.stop()


FAULTS = [("following_error", 2, "following error"), ("drive_fault", 3, "emcy 0x"),
          ("lost_heartbeat", 1, "heartbeat"), ("silent", 2, "no feedback")]


@pytest.mark.parametrize("fault,node,message", FAULTS, ids=[f[0] for f in FAULTS])
def test_an_injected_fault_stops_all_drives_and_keeps_the_log(short_job, tmp_path, request, fault, node, message):
    with pytest.raises(RunFailed, match=f"drive {node}.*{message}|{message}.*") as caught:
        run_with(short_job, tmp_path, request, lambda sims: sims.inject(node, fault))
    assert f"drive {node}" in str(caught.value)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "fault" and f"drive {node}" in summary["reason"]
    frames = read_frames(tmp_path)
    sent = rpdo_targets(frames, NODES)
    feedback = read_feedback(tmp_path)
    # the log is complete up to the stop: one feedback row per SYNC on the bus
    assert len(feedback) == len(sent) == summary["cycles"]
    # stopped within a bounded number of cycles of the fault, not at the end of the job
    stream_cycles = summary["stream_cycles"]
    assert len(sent) < stream_cycles
    # after the last SYNC, every drive was told to quick-stop or disable by SDO
    last_sync = max(i for i, f in enumerate(frames) if f[0] == 0x080)
    for n in NODES:
        after = [f for f in frames[last_sync:] if f[0] == 0x600 + n and f[1][1:3] == b"\x40\x60"]
        assert after, f"drive {n} got no controlword after the stop"
    np.testing.assert_array_equal(sent[:len(sent)], np.loadtxt(tmp_path / "setpoints.csv", delimiter=",",
                                                              skiprows=1, usecols=(4, 5, 6))[:len(sent)])


def test_the_run_refuses_a_bad_job_before_any_drive_is_enabled(job_files, tmp_path, capsys, request):
    path = job_files(SHORT_JOB.replace("duration: 2.0", "duration: 0.05"))
    assert main(["run", str(path), "--channel", channel_name(request), "--log", str(tmp_path)]) == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "bus.log").exists()


def test_ctrl_c_mid_run_holds_on_the_path_within_the_limits_then_ends_at_rest(job_files, tmp_path, request):
    short_job = load_job(job_files(SHORT_JOB.replace("duration: 2.0", "duration: 5.0")))   # room for the hold
    result = run_with(short_job, tmp_path, request, lambda sims: os.kill(os.getpid(), signal.SIGINT), at=1000)
    assert result.loop.outcome == "stopped" and "SIGINT" in result.loop.reason
    machine = short_job.machine
    sent = rpdo_targets(read_frames(tmp_path), NODES)
    feedback = np.genfromtxt(tmp_path / "feedback.csv", delimiter=",", names=True)
    tau = feedback["tau"]
    assert len(tau) == len(sent)
    start = json.loads((tmp_path / "summary.json").read_text())["start_pose"]
    report = check_job(short_job, np.array(start), keep_stream=True)     # as validated, and sent
    stream, targets = report.stream, report.validation.targets
    stop = result.loop.stop_cycle
    assert 100 < stop < len(stream.position) - 100
    # up to the stop the validated targets, row by row; then the hold ramps the rate down
    np.testing.assert_array_equal(sent[:stop], targets[:stop])
    np.testing.assert_array_equal(tau[:stop], np.arange(stop))
    assert np.all(np.diff(tau) >= 0) and tau[-1] < len(stream.position) - 100     # it stopped on the path
    assert np.any(tau[stop:] != np.round(tau[stop:]))                        # between rows: interpolated
    validate_sent(sent, tau, stream, machine)          # every limit and the path tolerance, as a job's
    assert np.all(sent[-20:] == sent[-1])                                    # at rest at the end
    assert np.all(feedback["rate"][-20:] == 0.0)


def test_the_log_is_on_disk_while_the_job_runs(short_job, tmp_path, request):
    seen = {}

    def look(sims):
        seen["feedback"] = (tmp_path / "feedback.csv").read_text().count("\n")
        seen["capture"] = (tmp_path / "bus.log").stat().st_size

    result = run_with(short_job, tmp_path, request, look, at=1000)
    assert result.loop.outcome == "completed"
    assert 100 < seen["feedback"] < result.loop.cycles          # rows flushed mid-job, not only at the end
    assert seen["capture"] > 10_000


def test_tool_events_are_logged_at_their_cycle(job_files, tmp_path, request):
    program = "G21 G90\nG0 X100 Y550\nM3 S12000\nG1 X130 F3000\nM8\nG1 Y560\nM9 M5\nM30\n"
    path = job_files("machine: machine.yaml\nstrategy: optimal\ngcode:\n  program: |\n"
                     + "".join(f"    {line}\n" for line in program.splitlines()))
    result = run_with(load_job(path), tmp_path, request)
    assert result.loop.outcome == "completed"
    summary = json.loads((tmp_path / "summary.json").read_text())
    kinds = [e["kind"] for e in summary["tool_events"]]
    assert kinds[:2] == ["spindle_cw", "coolant_flood"], kinds
    assert {"coolant_off", "spindle_stop"} <= set(kinds[2:]), kinds
    assert summary["tool_events"][0]["value"] == 12000
    cycles = [e["cycle"] for e in summary["tool_events"]]
    assert cycles == sorted(cycles) and summary["path_start_cycle"] <= cycles[0] < summary["stream_cycles"]
    events_log = (tmp_path / "events.log").read_text()
    for event in summary["tool_events"]:
        assert f"tool event at cycle {event['cycle']}" in events_log


def operate(directory, *commands):
    """An action for `run_with`: the commands, in order, through the run's control channel,
    each waiting (up to 20 s) for the state it must lead to (a name, or a test of the
    status) before the next."""
    from orthoglide.run.control import request

    def ask(message):
        answers = request(directory, message)
        try:
            return next(answers)
        finally:
            answers.close()                      # the connection with it

    def act(sims):
        for command, state in commands:
            assert ask(command)["ok"], command
            reached = state if callable(state) else lambda status: status["state"] == state
            end = time.monotonic() + 20
            while state is not None and time.monotonic() < end:
                if reached(ask({"cmd": "status"})["status"]):
                    time.sleep(0.2)                  # and stays there a while
                    break
                time.sleep(0.02)
    return act


def test_hold_and_resume_through_the_channel_stay_on_the_path_and_end_where_the_job_ends(job_files, tmp_path,
                                                                                        request):
    job = load_job(job_files(SHORT_JOB.replace("duration: 2.0", "duration: 5.0")))
    result = run_with(job, tmp_path, request, operate(tmp_path, ({"cmd": "hold"}, "held"),
                                                      ({"cmd": "resume"}, "running")), at=1500)
    assert result.loop.outcome == "completed"
    sent = rpdo_targets(read_frames(tmp_path), NODES)
    feedback = np.genfromtxt(tmp_path / "feedback.csv", delimiter=",", names=True)
    start = json.loads((tmp_path / "summary.json").read_text())["start_pose"]
    report = check_job(job, np.array(start), keep_stream=True)
    stream, targets = report.stream, report.validation.targets
    held = feedback["state"] == 2                                                # held on the path, drives enabled
    assert held.sum() > 100 and np.all(feedback["rate"][held] == 0.0)
    assert np.all(sent[held] == sent[held][0])                                   # one position while held
    validate_sent(sent, feedback["tau"], stream, machine=job.machine)            # every limit, the path tolerance
    np.testing.assert_array_equal(sent[-1], targets[-1])                         # the job's own end
    assert len(sent) > len(targets) + held.sum()                                 # it took longer: the hold and ramps


def test_an_override_of_100_50_120_percent_through_the_channel_keeps_the_limits_and_the_path(job_files, tmp_path,
                                                                                              request):
    """On a machine that keeps 60 % of acceleration and jerk for the rate (120 % fits), checked
    on the frames: every target sent within the validation's limits and path tolerance at the
    path time it was sent for, both overrides reached, and the job's own end."""
    job = load_job(job_files(SHORT_JOB.replace("duration: 2.0", "duration: 6.0"),
                             machine_text(**{"rate_reserve:": "rate_reserve: 0.6"})))
    at_rate = lambda rate: lambda status: status["rate"] == rate       # noqa: E731
    result = run_with(job, tmp_path, request, operate(tmp_path, ({"cmd": "override", "value": 50}, at_rate(0.5)),
                                                      ({"cmd": "override", "value": 120}, at_rate(1.2))), at=1000)
    assert result.loop.outcome == "completed"
    sent = rpdo_targets(read_frames(tmp_path), NODES)
    feedback = np.genfromtxt(tmp_path / "feedback.csv", delimiter=",", names=True)
    start = json.loads((tmp_path / "summary.json").read_text())["start_pose"]
    report = check_job(job, np.array(start), keep_stream=True)
    validate_sent(sent, feedback["tau"], report.stream, machine=job.machine)
    rates = feedback["rate"]
    assert (rates == 0.5).sum() > 100 and (rates == 1.2).sum() > 100, (rates.min(), rates.max())
    assert rates.max() == 1.2
    steady = np.flatnonzero(rates == 1.2)[:100]
    np.testing.assert_allclose(np.diff(feedback["tau"][steady]), 1.2)            # 120 %: 1.2 rows a cycle
    np.testing.assert_array_equal(sent[-1], report.validation.targets[-1])       # the job's own end


def test_an_e_stop_sends_the_quick_stop_controlword_to_every_drive_in_one_cycle(short_job, tmp_path, request):
    result = run_with(short_job, tmp_path, request, operate(tmp_path, ({"cmd": "estop"}, None)), at=800)
    assert result.loop.outcome == "stopped"
    frames = read_frames(tmp_path)
    cycles, pending = [], {}
    for cob, data in frames:
        if 0x201 <= cob <= 0x203:
            pending[cob - 0x200] = struct.unpack("<Hi", data)[0]
        elif cob == 0x080:
            cycles.append(dict(pending))
            pending = {}
    words = [sorted(set(c.values())) for c in cycles]
    first = next(i for i, w in enumerate(words) if 0x0002 in w)
    assert words[first] == [0x0002] and set(cycles[first]) == set(NODES)        # all three, the same cycle
    assert all(w == [0x000F] for w in words[:first]) and all(w == [0x0002] for w in words[first:])
    feedback = np.genfromtxt(tmp_path / "feedback.csv", delimiter=",", names=True)
    assert np.all(feedback["state"][first:] == 6) and first < len(short_job_targets(short_job, tmp_path))
    check_quick_stop_ramps(frames, short_job.machine, first)


def check_quick_stop_ramps(frames, machine, first):
    """Bring-up wrote each drive's 0x6085 from the machine file, and after the E-stop (the
    SYNC `first`) each drive's reported position decelerates on that ramp to rest, while the
    quick stop is still being sent."""
    for node, drive in zip(NODES, machine.drives):
        assert [v for f in frames if (v := sdo_download(f, node, 0x6085)) is not None] == [quick_stop_counts(drive)]
    # every SYNC is answered by one TPDO1 of each drive, in order (the first SYNC comes after
    # NMT start), though an answer may be logged after the next SYNC: the k-th answers the k-th
    answers = [[struct.unpack("<Hi", data)[1] for cob, data in frames if cob == 0x180 + node] for node in NODES]
    count = min(map(len, answers))
    positions = np.array([a[:count] for a in answers], float).T[first:]              # counts at each SYNC
    velocity = np.diff(positions, axis=0)                                             # counts per cycle
    cycle = machine.motion.cycle_time
    for axis, drive in enumerate(machine.drives):
        step = drive.quick_stop_deceleration * drive.counts_per_meter * cycle ** 2     # counts per cycle, per cycle
        v0 = abs(velocity[1, axis])
        at_rest = int(np.argmax(np.abs(velocity[1:, axis]) < 1.0)) + 1
        assert np.all(np.abs(np.diff(velocity[1:at_rest + 1, axis])) <= step * 1.001 + 2), drive.name
        assert at_rest >= v0 / step - 2, (drive.name, at_rest, v0 / step)             # a ramp, not a stop at once
        assert np.all(np.abs(velocity[at_rest:, axis]) < 1.0), drive.name               # and then at rest
    assert len(velocity) > machine.quick_stop_time / cycle                              # sent for the whole ramp


def short_job_targets(job, directory):
    start = json.loads((directory / "summary.json").read_text())["start_pose"]
    return check_job(job, np.array(start), keep_stream=True).validation.targets


def gcode_job(job_files, program, extra=""):
    return load_job(job_files("machine: machine.yaml\nstrategy: optimal\n" + extra + "gcode:\n  program: |\n"
                              + "".join(f"    {line}\n" for line in program.splitlines())))


def at_pause(directory, then, seen):
    """An action for `run_with`: wait for the pause (up to 30 s), note its status in `seen`, keep it
    0.3 s, then send `then` through the channel; again for each pause, `then` a list (a pause more
    than the test expects is resumed, and fails its checks, rather than hanging the run)."""
    from orthoglide.run.control import ControlError, request

    def ask(message):
        answers = request(directory, message)
        try:
            return next(answers)
        finally:
            answers.close()

    def act(sims):
        try:
            resume(sims)
        except (ControlError, StopIteration):    # the run has ended (or ends as it is asked): nothing to wait for
            pass

    def resume(sims):
        for command in then:
            end = time.monotonic() + 30
            while time.monotonic() < end:
                status = ask({"cmd": "status"})["status"]
                if status["state"] == "paused":
                    seen.append(status)
                    break
                time.sleep(0.01)
            else:
                return
            time.sleep(0.3)
            assert ask({"cmd": command})["ok"]
            while ask({"cmd": "status"})["status"]["state"] == "paused" and time.monotonic() < end:
                time.sleep(0.01)
    return act


def paused_run(job, tmp_path):
    """What a run with pauses sent and validated: (sent, tau, state, validated targets, stream, summary)."""
    sent = rpdo_targets(read_frames(tmp_path), NODES)
    feedback = np.genfromtxt(tmp_path / "feedback.csv", delimiter=",", names=True)
    summary = json.loads((tmp_path / "summary.json").read_text())
    report = check_job(job, np.array(summary["start_pose"]), keep_stream=True)
    assert len(sent) == len(feedback)
    return sent, feedback["tau"], feedback["state"], report.validation.targets, report.stream, summary


PAUSED = 7


def summary_row(directory):
    return json.loads((directory / "summary.json").read_text())["pauses"][0]["row"]


def test_m0_pauses_at_its_exact_row_and_resume_continues_the_validated_stream(job_files, tmp_path, request):
    job = gcode_job(job_files, "G21 G90\nG0 X100 Y550\nG1 X130 F3000\nM0\nG1 Y570\nM30\n")
    seen = []
    result = run_with(job, tmp_path, request, at_pause(tmp_path, ["resume"], seen), at=50)
    assert result.loop.outcome == "completed"
    assert seen and seen[0]["pause"] == "M0" and seen[0]["tau"] == summary_row(tmp_path)
    sent, tau, state, targets, stream, summary = paused_run(job, tmp_path)
    (pause,) = summary["pauses"]
    row, cycle = pause["row"], pause["paused_at_cycle"]
    assert pause["reason"] == "M0" and stream.path_start < row < len(targets) - 100
    paused = np.flatnonzero(state == PAUSED)
    assert len(paused) > 200 and paused[0] == cycle and np.all(np.diff(paused) == 1)
    # up to the pause the validated rows, one per cycle; during it that row, still; after it, the
    # validated rows again, shifted by the pause's length; then the final hold on the last row
    np.testing.assert_array_equal(sent[:cycle + 1], targets[:row + 1])
    assert np.all(sent[paused] == targets[row]) and np.all(tau[paused] == row)
    after = sent[paused[-1] + 1:]
    np.testing.assert_array_equal(after[:len(targets) - row], targets[row:])
    assert np.all(after[len(targets) - row:] == targets[-1])
    validate_sent(sent, tau, stream, job.machine)                    # every limit and the path tolerance
    assert f"paused at cycle {cycle} (stream row {row}): M0" in (tmp_path / "events.log").read_text()


def test_m1_pauses_only_with_optional_stop_and_a_tool_change_shows_its_tool(job_files, tmp_path, request):
    program = "G21 G90\nG0 X100 Y550\nG1 X130 F3000\nM1\nG1 Y570\nT2 M6\nG1 X110\nM30\n"
    job = gcode_job(job_files, program)
    seen = []
    result = run_with(job, tmp_path, request, at_pause(tmp_path, ["resume", "resume"], seen), at=50)
    assert result.loop.outcome == "completed"
    assert [s["pause"] for s in seen] == ["tool change T2"]
    sent, tau, state, targets, stream, summary = paused_run(job, tmp_path)
    assert [p["reason"] for p in summary["pauses"]] == ["tool change T2"]
    row = summary["pauses"][0]["row"]
    assert np.all(tau[state == PAUSED] == row) and np.all(sent[state == PAUSED] == targets[row])
    validate_sent(sent, tau, stream, job.machine)


def test_stop_while_paused_ends_at_rest_with_the_drives_disabled(job_files, tmp_path, request):
    program = "G21 G90\nG0 X100 Y550\nG1 X130 F3000\nM1\nG1 Y570\nM30\n"
    job = gcode_job(job_files, program, "optional_stop: true\n")
    seen = []
    result = run_with(job, tmp_path, request, at_pause(tmp_path, ["stop"], seen), at=50)
    assert result.loop.outcome == "stopped" and [s["pause"] for s in seen] == ["M1"]
    sent, tau, state, targets, stream, summary = paused_run(job, tmp_path)
    row = summary["pauses"][0]["row"]
    assert state[-1] == 5 and np.all(tau[state == PAUSED] == row) and tau[-1] == row   # stopped there, no ramp
    assert np.all(sent[np.argmax(state == PAUSED):] == targets[row])
    validate_sent(sent, tau, stream, job.machine)
    frames = read_frames(tmp_path)
    last_sync = max(i for i, f in enumerate(frames) if f[0] == 0x080)
    for n in NODES:                   # after the last SYNC, each drive's controlword set by SDO: disabled
        words = [struct.unpack_from("<H", f[1], 4)[0] for f in frames[last_sync:]
                 if f[0] == 0x600 + n and f[1][1:3] == b"\x40\x60"]
        assert words and words[-1] in (0x0000, 0x0006), (n, words)


def test_drives_standing_at_home_to_the_count_take_the_first_check_without_a_second(short_job, tmp_path, request,
                                                                                     monkeypatch):
    """The check from the drives' positions is the one before the bus was opened when they stand
    at home to the count (the same job from the same pose): checked once, not twice; anywhere
    else it is made again from there."""
    import orthoglide.run.run as run_module
    poses = []

    def counted(job, pose, **options):
        poses.append(None if pose is None else np.array(pose))
        return check_job(job, pose, **options)

    monkeypatch.setattr(run_module, "check_job", counted)
    result = run_with(short_job, tmp_path, request)
    assert result.loop.outcome == "completed" and len(poses) == 1
    sent = check_run(tmp_path, short_job.machine)                  # the frames are the validated stream
    assert len(sent) > 0
    poses.clear()
    elsewhere = home_counts_of(short_job.machine, short_job.machine.home + np.array([0.0, 0.001, 0.0]))
    channel = channel_name(request) + "-b"
    sims = SimulatedDrives("virtual", channel, list(NODES), positions=elsewhere).start()
    try:
        run_job(short_job, interface="virtual", channel=channel, log_dir=tmp_path / "b", realtime=False, simulated=sims)
    finally:
        sims.stop()
    assert len(poses) == 2 and np.max(np.abs(poses[1] - poses[0])) == pytest.approx(0.001)
