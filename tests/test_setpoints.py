"""The setpoint stream: limits by finite differences, synchronisation, slow-down and stops."""

import dataclasses
import numpy as np
import pytest

from orthoglide.model import kinematics as kin
from orthoglide.run.checks import slowed_stream
from orthoglide.stream import setpoints as sp
from orthoglide.stream.stop import controlled_stop
from orthoglide.stream.validate import validate
from orthoglide.cli.main import main
from orthoglide.config.job import load_job
from orthoglide.plan.planner import plan_job, schedule_job

from conftest import PAPER_JOB, PAPER_JOB_TEXT, machine_text


def read_setpoints(path):
    with open(path) as f:
        assert f.readline().strip() == "t,rho1,rho2,rho3,v1,v2,v3"
    return np.loadtxt(path, delimiter=",", skiprows=1)


def fd_peaks(position, dt):
    """Peak |first, second, third difference| / dt^k per axis."""
    return [np.abs(np.diff(position, n=k, axis=0)).max(axis=0) / dt ** k for k in (1, 2, 3)]


def test_written_setpoints_respect_every_limit_by_finite_differences(job, tmp_path, capsys):
    assert main(["setpoints", str(PAPER_JOB), "--out", str(tmp_path / "s.csv")]) == 0
    data = read_setpoints(tmp_path / "s.csv")
    dt = job.machine.motion.cycle_time
    np.testing.assert_allclose(np.diff(data[:, 0]), dt, atol=1e-12)
    p = data[:, 1:4]
    assert np.all(p >= job.machine.lower) and np.all(p <= job.machine.upper)
    v, a, j = fd_peaks(p, dt)
    # the CSV keeps 15 significant digits: a rounding of 1e-15 m is 8e-6 m/s^3 in third differences
    assert np.all(v <= job.machine.max_velocity * (1 + 1e-9))
    assert np.all(a <= job.machine.max_acceleration * (1 + 1e-6))
    assert np.all(j <= job.machine.max_jerk * (1 + 1e-4))
    out = capsys.readouterr().out
    assert "stretch against the plan: 0.000 %" in out


def test_paper_job_keeps_its_duration_and_stays_within_the_path_tolerance_as_encoded(job, stream):
    report = validate(stream, job.machine)
    assert stream.stretch < 0.01
    assert report.path_deviation < 10e-6
    assert stream.path_start > 0                         # an approach from home came first
    np.testing.assert_allclose(stream.position[0], job.machine.home, atol=1e-12)


def test_three_axes_are_synchronised_at_every_waypoint(job, stream):
    """At every waypoint cycle all three axes are exactly at the plan's pose."""
    every = int(round(job.machine.motion.waypoint_interval / job.machine.motion.cycle_time))
    plan = stream.plan
    index = np.arange(0, len(plan.t), every)
    np.testing.assert_allclose(stream.position[stream.path_start + index], plan.rho[index], atol=1e-12)
    np.testing.assert_allclose(stream.position[-1], plan.rho[-1], atol=1e-12)


def test_tool_follows_the_path_between_waypoints(job, stream):
    tool = kin.forward(job.machine.geometry, stream.position[stream.path_start:], stream.plan.assembly)
    deviation = np.linalg.norm(tool - stream.plan.xy, axis=1)
    assert deviation.max() < job.machine.motion.path_tolerance
    assert deviation.max() > 0                            # Ruckig does interpolate between waypoints


@pytest.mark.parametrize("fraction", [0.0, 0.013, 0.3, 0.5, 0.77, 0.999])
def test_controlled_stop_from_mid_job_is_within_limits_and_synchronised(job, stream, fraction):
    m = job.machine
    i = int(fraction * (len(stream.position) - 1))
    ramp = controlled_stop(m, stream.position[i], stream.velocity[i], stream.acceleration[i])
    # the stream up to i, then the ramp, then standing still: limits hold across the join
    joined = np.concatenate([stream.position[max(0, i - 3):i + 1], ramp, ramp[-1:].repeat(3, axis=0)])
    v, a, j = fd_peaks(joined, m.motion.cycle_time)
    assert np.all(v <= m.max_velocity * (1 + 1e-9))
    assert np.all(a <= m.max_acceleration * (1 + 1e-6))
    assert np.all(j <= m.max_jerk * (1 + 1e-4))
    assert np.all(ramp >= m.lower) and np.all(ramp <= m.upper)
    moving = np.abs(np.diff(ramp, axis=0)) > 1e-12
    if moving.any():
        last_move = [np.flatnonzero(moving[:, axis]).max(initial=-1) for axis in range(3)
                     if np.abs(stream.velocity[i, axis]) > 1e-3]
        assert max(last_move) - min(last_move) <= 1      # every moving axis comes to rest together
    assert len(ramp) * m.motion.cycle_time < 0.5


def test_controlled_stop_reaches_rest(job, stream):
    i = len(stream.position) // 2
    ramp = controlled_stop(job.machine, stream.position[i], stream.velocity[i], stream.acceleration[i])
    np.testing.assert_allclose(ramp[-1], ramp[-2], atol=1e-9)
    assert np.linalg.norm(ramp[-1] - stream.position[i]) > 1e-5   # it was moving: it brakes over a distance


def tight_job(job_files, velocity):
    machine = machine_text(**{"slider_b: {min": f"slider_b: {{min: 0.0, max: 1.5, max_velocity: {velocity}, "
                                                "max_acceleration: 20.0, max_jerk: 500.0}"})
    # least_norm: its time law knows no joint limits, so the setpoint stage slows the whole job
    return load_job(job_files(PAPER_JOB_TEXT.replace("optimal", "least_norm"), machine))


def test_too_tight_limits_slow_the_whole_job_down_consistently(job_files):
    job = tight_job(job_files, 0.1)
    fast = plan_job(job)
    stream = slowed_stream(job, None, schedule_job(job))
    report = validate(stream, job.machine)
    assert stream.time_scale > 1.3 and stream.stretch > 0.3
    assert stream.path_duration == pytest.approx(fast.t[-1] * stream.time_scale, abs=job.machine.motion.cycle_time)
    assert report.velocity[2] <= 1.0 + 1e-9
    # the same poses along the path: every slowed pose lies on the circle
    tool = kin.forward(job.machine.geometry, stream.position, stream.plan.assembly)
    assert np.max(np.abs(np.linalg.norm(tool - [0.1, 0.55], axis=1) - 0.4)) < 10e-6


def test_slowing_the_whole_job_down_times_its_path_only_once(job_files, monkeypatch):
    from orthoglide.plan import planner
    job = tight_job(job_files, 0.1)
    schedule = schedule_job(job)
    slowed_once = slowed_stream(job, None, schedule)

    def timed_again(*_):
        raise AssertionError("the job's path was timed again")

    monkeypatch.setattr(planner, "timed_path", timed_again)
    again = slowed_stream(job, None, schedule)
    assert again.time_scale == slowed_once.time_scale > 1.3
    np.testing.assert_array_equal(again.position, slowed_once.position)


def test_limits_far_too_tight_are_refused_with_a_clear_message(job_files, capsys):
    job = tight_job(job_files, 0.01)
    with pytest.raises(sp.SetpointError, match="times slower"):
        slowed_stream(job, None, schedule_job(job))
    assert main(["setpoints", job.file]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lower the feed" in err[0]


def test_validation_refuses_a_setpoint_outside_the_joint_limits(job, stream):
    bad = stream.position.copy()
    bad[5000, 1] = job.machine.joints[1].max + 1e-6
    broken = dataclasses.replace(stream, position=bad)
    with pytest.raises(sp.SetpointError, match=r"t = 5.0000 s \(cycle 5000\), slider_a: position"):
        validate(broken, job.machine)


def test_validation_refuses_a_jerk_spike(job, stream):
    bad = stream.position.copy()
    bad[6000, 0] += 2e-7          # 0.2 um: a step no servo should see; jerk 2e-7/1e-9 = 200 m/s^3
    broken = dataclasses.replace(stream, position=bad)
    with pytest.raises(sp.SetpointError, match=r"table: jerk"):
        validate(broken, job.machine)


def test_validation_refuses_a_path_deviation(job, stream):
    bad = stream.position.copy()
    bad[:, 2] += 20e-6                                    # a constant offset: smooth, but off the path
    broken = dataclasses.replace(stream, position=bad)
    with pytest.raises(sp.SetpointError, match="path deviation"):
        validate(broken, job.machine)


def test_no_approach_when_the_machine_is_already_at_the_first_pose(job):
    plan = plan_job(job)
    stream = sp.generate(plan, job.machine, plan.rho[0])
    assert stream.path_start == 0 and len(stream.position) == len(plan.t)
