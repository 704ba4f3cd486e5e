"""The operator's commands through the command slot: hold, resume, override, stop and estop, cycle by cycle."""

import multiprocessing

import numpy as np
import pytest

from orthoglide.config.job import load_job
from orthoglide.run.checks import check_job
from orthoglide.servo.operate import (COMMAND, PAUSE_OF_EVENT, Code, Operator, Pause, State, pause_table, pause_words,
                                     send_command)
from orthoglide.servo.shared import Slot
from orthoglide.stream.rate import PathTime, Rate, unit_ramp, validate_sent

from conftest import PAPER_JOB


@pytest.fixture(scope="module")
def prepared():
    job = load_job(PAPER_JOB)
    report = check_job(job, job.machine.home, keep_stream=True)
    return job.machine, report.stream, report.validation.targets, report.rate


@pytest.fixture
def slot():
    slot = Slot(COMMAND)
    yield slot
    slot.close()


def _servo(prepared, slot, writes, cycles):
    """The servo's side, as the loop runs it: poll, step, advance tau, interpolate. writes: {cycle: (code, value)}."""
    machine, stream, targets, limits = prepared
    path = PathTime(targets, stream.velocity, machine)
    operator = Operator(Rate(unit_ramp(limits, machine.motion.cycle_time), limits.ceiling), slot)
    tau, taus, states, echoes = 0.0, np.empty(cycles), [], []
    for cycle in range(cycles):
        if cycle in writes:
            send_command(slot, *writes[cycle])
        operator.poll()
        taus[cycle] = tau
        states.append(operator.state)
        echoes.append(operator.echo)
        tau = min(tau + operator.step(), path.end)
    return taus, path.sample(taus), states, echoes


def test_hold_resume_and_override_through_the_slot_keep_the_limits_and_end_the_job(prepared, slot):
    machine, stream, targets, _ = prepared
    start = stream.path_start + 1000
    writes = {start: (Code.HOLD,), start + 3000: (Code.OVERRIDE, 0.5), start + 3100: (Code.RESUME,),
              start + 6000: (Code.OVERRIDE, 1.0)}
    tau, sent, states, echoes = _servo(prepared, slot, writes, 2 * len(targets))
    validate_sent(sent, tau, stream, machine)
    assert State.HOLDING in states and State.HELD in states and State.RESUMING in states
    assert states[start] == State.HOLDING and echoes[start] == 2            # taken in the cycle it was written
    assert states[-1] == State.RUNNING and echoes[-1] == 8
    np.testing.assert_array_equal(sent[-1], targets[-1])


def test_stop_holds_on_the_path_then_ends_and_nothing_resumes_it(prepared, slot):
    machine, stream, targets, _ = prepared
    start = stream.path_start + 2000
    tau, sent, states, _ = _servo(prepared, slot, {start: (Code.STOP,), start + 3000: (Code.RESUME,)}, start + 4000)
    validate_sent(sent, tau, stream, machine)
    assert states[-1] == State.STOPPED and tau[-1] == tau[-500]


def test_estop_ends_at_once_and_the_job_cannot_resume(prepared, slot):
    _, stream, _, _ = prepared
    start = stream.path_start + 2000
    _, _, states, _ = _servo(prepared, slot, {start: (Code.ESTOP,), start + 10: (Code.RESUME,)}, start + 100)
    assert states[start] == State.ESTOP and states[-1] == State.ESTOP


def test_a_command_being_written_is_taken_the_cycle_after_not_torn(prepared, slot):
    machine, _, _, limits = prepared
    operator = Operator(Rate(unit_ramp(limits, machine.motion.cycle_time), limits.ceiling), slot)
    assert not operator.poll()                          # nothing new: an integer compare
    record = slot.begin()                               # a writer stopped half-way
    record["code"] = int(Code.HOLD)
    assert not operator.poll() and operator.state == State.RUNNING
    slot.end()
    assert operator.poll() and operator.state == State.HOLDING


def _writer(name, code, value):
    slot = Slot.attach(name, COMMAND)
    send_command(slot, code, value)
    slot.close()


def test_a_command_from_another_process_reaches_the_servo(prepared, slot):
    machine, _, _, limits = prepared
    operator = Operator(Rate(unit_ramp(limits, machine.motion.cycle_time), limits.ceiling), slot)
    process = multiprocessing.get_context("spawn").Process(target=_writer, args=(slot.name, int(Code.OVERRIDE), 0.25))
    process.start()
    process.join(30)
    assert process.exitcode == 0
    assert operator.poll() and operator.override == 0.25 and operator.rate.target == 0.25


def _operator(prepared, slot):
    machine, _, _, limits = prepared
    return Operator(Rate(unit_ramp(limits, machine.motion.cycle_time), limits.ceiling), slot)


def test_a_pause_keeps_the_rate_and_resume_leaves_at_it_without_a_ramp(prepared, slot):
    operator = _operator(prepared, slot)
    operator.act(Code.OVERRIDE, 0.5)
    while operator.rate.ramping:
        operator.step()
    operator.paused(Pause.TOOL_CHANGE, 2.0)
    assert operator.state == State.PAUSED and operator.pause == Pause.TOOL_CHANGE and operator.tool == 2.0
    assert all(operator.step() == 0.0 for _ in range(50))          # path time stands still
    operator.act(Code.HOLD, 0.0)                                     # at rest already: nothing changes
    assert operator.state == State.PAUSED
    operator.act(Code.RESUME, 0.0)
    assert operator.state == State.RUNNING and operator.pause == Pause.NONE
    assert operator.step() == 0.5                                    # at once: the stream stands still there


def test_an_override_given_while_paused_ramps_from_the_pause_on_resume(prepared, slot):
    operator = _operator(prepared, slot)
    operator.paused(Pause.PROGRAM, float("nan"))
    operator.act(Code.OVERRIDE, 0.5)
    assert operator.step() == 0.0 and operator.state == State.PAUSED
    operator.act(Code.RESUME, 0.0)
    assert operator.state == State.RESUMING
    rates = [operator.step() for _ in range(len(operator.rate.shape))]
    assert rates[0] < 1.0 and rates[-1] == 0.5 and operator.state == State.RUNNING
    assert np.all(np.diff(rates) <= 0)


def test_a_hold_ramping_when_the_pause_comes_ends_there_and_resume_ramps_up(prepared, slot):
    operator = _operator(prepared, slot)
    operator.act(Code.HOLD, 0.0)
    operator.step()
    operator.paused(Pause.PROGRAM, float("nan"))
    assert operator.state == State.PAUSED and operator.rate.value == 0.0 and not operator.rate.ramping
    operator.act(Code.RESUME, 0.0)
    assert operator.state == State.RESUMING and 0.0 < operator.step() < 1.0


@pytest.mark.parametrize("command,ended", [(Code.STOP, State.STOPPED), (Code.ESTOP, State.ESTOP)])
def test_stop_and_estop_while_paused_act_as_while_held(prepared, slot, command, ended):
    operator = _operator(prepared, slot)
    operator.paused(Pause.PROGRAM, float("nan"))
    operator.act(command, 0.0)
    if command == Code.STOP:                                       # (after an E-stop the loop takes no rate)
        assert operator.step() == 0.0                              # no ramp: at rest on the pause
    assert operator.state == ended
    operator.act(Code.RESUME, 0.0)
    assert operator.state == ended


def test_a_stop_ramping_when_the_pause_comes_ends_the_job_there(prepared, slot):
    operator = _operator(prepared, slot)
    operator.act(Code.STOP, 0.0)
    operator.step()
    operator.paused(Pause.PROGRAM, float("nan"))
    assert operator.step() == 0.0 and operator.state == State.STOPPED


def test_the_pause_table_has_m0_and_m6_always_and_m1_only_with_optional_stop():
    from orthoglide.model.path import PAUSE_KINDS, ToolEvent
    events = ((10, ToolEvent(1, "pause")), (20, ToolEvent(2, "spindle_cw", 1000.0)),
              (30, ToolEvent(3, "optional_pause")), (40, ToolEvent(4, "tool_change", 2.0)),
              (99, ToolEvent(5, "pause")))                      # on the last row: the job ends there
    assert set(PAUSE_OF_EVENT) == set(PAUSE_KINDS)
    off, on = (pause_table(5, events, 105, optional) for optional in (False, True))
    assert off["row"].tolist() == [15, 45] and on["row"].tolist() == [15, 35, 45]
    assert [pause_words(p["pause"], p["tool"]) for p in on] == ["M0", "M1", "tool change T2"]


@pytest.mark.parametrize("strategy,pauses", [("optimal", 2), ("global", 0)])
def test_a_pause_the_stream_cannot_stand_still_on_refuses_the_job(job_files, strategy, pauses):
    """A program pause that would not pause is no pause: `global` moves the table through the
    tool's stops, so its job is refused, naming the pause; `optimal` pauses at both."""
    program = "G21 G90\nG0 X100 Y550\nG1 X130 F3000\nM0\nG1 Y580\nT2 M6\nG1 X100\nM30\n"
    job = load_job(job_files(f"machine: machine.yaml\nstrategy: {strategy}\ngcode:\n  program: |\n"
                             + "".join(f"    {line}\n" for line in program.splitlines())))
    report = check_job(job, job.machine.home)
    check = report.check
    assert len(pause_table(check.path_start, check.events, check.cycles, False)) == 2
    assert len(check.unpaused) == 2 - pauses
    refusals = [p for p in report.problems if "where the stream does not stand still" in p]
    assert report.ok == (pauses == 2) and len(refusals) == 2 - pauses, report.problems
