"""The stream in chunks: the same rows as the whole job, the same digests twice, seams validated."""

import dataclasses
import multiprocessing

import numpy as np
import pytest

from orthoglide.config.job import load_job
from orthoglide.model import kinematics as kin
from orthoglide.plan import redundancy
from orthoglide.plan.planner import PlanError, plan_job, schedule_job
from orthoglide.run.checks import checked_stream, slowed_stream
from orthoglide.stream import chunks as ch
from orthoglide.stream import setpoints as sp
from orthoglide.stream.ahead import windows_ahead
from orthoglide.stream.validate import StreamValidator, validate

from conftest import PAPER_JOB_TEXT, machine_text


@pytest.mark.parametrize("strategy", ["optimal", "global", "least_norm", "fixed"])
def test_the_chunks_are_the_whole_jobs_stream_bit_for_bit(job, strategy):
    machine = job.machine
    whole = sp.generate(plan_job(job, strategy), machine.reserved(), machine.home)     # as the chunks are made
    report = validate(whole, machine)
    pieces = list(ch.chunks(schedule_job(job, strategy), machine.home, seconds=0.7))
    assert len(pieces) > 10
    stream, targets = ch.assemble(pieces, machine.motion.cycle_time, 1.0, float(whole.plan.t[-1]))
    assert np.array_equal(targets, report.targets)
    for name in ("position", "velocity", "acceleration"):
        assert np.array_equal(getattr(stream, name), getattr(whole, name)), name
    assert np.array_equal(stream.plan.rho, whole.plan.rho) and stream.path_start == whole.path_start
    assert [c.first for c in pieces] == sorted(c.first for c in pieces) and pieces[-1].stop == len(whole.position)


def test_a_second_pass_gives_the_same_digests_and_they_are_the_targets(job):
    first = [c.digest for c in ch.chunks(schedule_job(job), job.machine.home, seconds=2.0)]
    again = list(ch.chunks(schedule_job(job), job.machine.home, seconds=2.0))
    assert [c.digest for c in again] == first and len(set(first)) == len(first)
    assert all(c.digest == ch.digest(c.targets) for c in again)
    changed = again[3].targets.copy()
    changed[100, 1] += 1                          # one count anywhere: another digest
    assert ch.digest(changed) != again[3].digest


def test_a_step_across_a_seam_is_refused_at_its_cycle(job, stream):
    """Each piece is smooth alone; only the pair of rows across the seam shows the step."""
    position = stream.position.copy()
    seam = 6000
    position[seam:, 0] += 2e-7
    broken = dataclasses.replace(stream, position=position)
    with pytest.raises(sp.SetpointError) as whole:
        validate(broken, job.machine)
    assert f"(cycle {seam})" in str(whole.value)
    validator = StreamValidator(job.machine, stream.cycle_time, stream.plan.assembly)
    path = stream.plan.xy
    validator.add(position[:seam], path[:seam - stream.path_start])
    with pytest.raises(sp.SetpointError) as pieces:
        validator.add(position[seam:], path[seam - stream.path_start:])
    assert str(pieces.value) == str(whole.value)
    alone = StreamValidator(job.machine, stream.cycle_time, stream.plan.assembly)
    alone.cycles = seam                           # the same rows without the seam's: they pass
    alone.add(position[seam:], path[seam - stream.path_start:])


def test_the_first_pass_slows_down_as_the_whole_job_does(job_files):
    machine = machine_text(**{"slider_b: {min": "slider_b: {min: 0.0, max: 1.5, max_velocity: 0.1, "
                                                "max_acceleration: 20.0, max_jerk: 500.0}"})
    job = load_job(job_files(PAPER_JOB_TEXT.replace("optimal", "least_norm"), machine))  # no joint bounds in its law
    whole = slowed_stream(job, job.machine.home, schedule_job(job))
    targets = validate(whole, job.machine).targets
    check, kept = checked_stream(job, job.machine.home, keep=True, seconds=3.0)
    assert whole.time_scale > 1.3 and check.time_scale == whole.time_scale
    assert check.cycles == len(targets) and check.path_start == whole.path_start
    bounds = list(check.chunk_firsts) + [check.cycles]
    assert check.digests == tuple(ch.digest(targets[a:b]) for a, b in zip(bounds[:-1], bounds[1:]))
    assert np.array_equal(np.concatenate([c.targets for c in kept]), targets)


def _windowed_against_whole(job):
    machine = job.machine
    schedule = schedule_job(job, "global")
    t = np.minimum(schedule.step * np.arange(schedule.count), schedule.duration)
    xy = schedule.xy(t)
    results = {}
    for name in ("whole", "windows"):
        window = 10 ** 6 if name == "whole" else (len(results["whole"][0].control) - 3) // 2
        overlap = window // 2
        spline = redundancy.global_schedule(machine, schedule.xy, schedule.duration, schedule.start, job.objective,
                                            window=window, overlap=overlap)
        rho = kin.inverse(machine.geometry, xy, spline(t))
        results[name] = (spline, kin.kappa(machine.geometry, xy, rho).max())
    return results


@pytest.mark.parametrize("table", [None, "table:    {min: -1.0, max: 1.0, max_velocity: 0.12, "
                                         "max_acceleration: 0.5, max_jerk: 100.0}"])
def test_global_in_receding_windows_is_within_1e_3_of_the_whole_job(job_files, table):
    machine_file = machine_text(**({"table:    {min": table} if table else {}))
    job = load_job(job_files(PAPER_JOB_TEXT, machine_file))
    results = _windowed_against_whole(job)
    spline, kappa = results["windows"]
    assert len(spline.control) == len(results["whole"][0].control)      # the same knots, in three windows
    assert abs(kappa - results["whole"][1]) < 1e-3
    joint = job.machine.joints[0]
    dt = spline.interval
    assert np.max(np.abs(np.diff(spline.control))) / dt <= joint.max_velocity * (1 + 1e-9)
    assert np.max(np.abs(np.diff(spline.control, 2))) / dt ** 2 <= joint.max_acceleration * (1 + 1e-9)
    assert np.all(spline.control >= joint.soft_min - 1e-12) and np.all(spline.control <= joint.soft_max + 1e-12)
    assert spline.control[-1] == spline.control[-2] == spline.control[-3]      # at rest at the end


def _same_windows(ours, theirs):
    assert [(w.first, w.stop, w.plan.first) for w in ours] == [(w.first, w.stop, w.plan.first) for w in theirs]
    for a, b in zip(ours, theirs):
        for name in ("t", "xy", "rho", "kappa", "on_limit", "manipulability"):
            assert np.array_equal(getattr(a.plan, name), getattr(b.plan, name)), name
        assert (a.plan.assembly, a.plan.notes, a.plan.events, a.plan.strategy) == \
            (b.plan.assembly, b.plan.notes, b.plan.events, b.plan.strategy)
        assert a.plan.blended is b.plan.blended


@pytest.mark.parametrize("strategy", ["optimal", "global"])
def test_windows_planned_in_a_child_process_are_the_in_process_ones_bit_for_bit(job, strategy):
    schedule = schedule_job(job, strategy)
    ahead = []
    for window in windows_ahead(schedule, 0.7, child=True):
        if not ahead:
            assert [p.name for p in multiprocessing.active_children()] == ["planner"]
        ahead.append(window)
    assert len(ahead) > 10
    _same_windows(ahead, list(ch.windows(schedule, 0.7)))
    assert multiprocessing.active_children() == []             # the planner is gone


def test_a_plan_refused_in_the_child_is_refused_at_the_same_window(job_files):
    """With the table held at 0, slider_a leaves its travel 6.1 s into the circle: every window
    before that, then its PlanError."""
    job = load_job(job_files("machine: machine.yaml\nstrategy: fixed\ninitial_table_position: 0.0\n"
                             "path:\n  - circle: {centre: [0.1, 0.55], diameter: 0.8, duration: 10.0}\n"))
    schedule = schedule_job(job)
    made = []
    with pytest.raises(PlanError) as in_process:
        for window in ch.windows(schedule, 0.5):
            made.append(window.first)
    got = []
    with pytest.raises(PlanError) as in_child:
        for window in windows_ahead(schedule, 0.5, child=True):
            got.append(window.first)
    assert got == made and len(made) > 3
    assert str(in_child.value) == str(in_process.value)
    assert multiprocessing.active_children() == []


def test_the_first_pass_stops_its_planner_when_the_follower_gives_up(job):
    """Leaving the loop early (a refusal downstream, Ctrl-C) ends the child at once."""
    windows = windows_ahead(schedule_job(job), 0.5, child=True)
    next(windows)
    assert len(multiprocessing.active_children()) == 1
    windows.close()
    assert multiprocessing.active_children() == []
