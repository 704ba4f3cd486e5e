"""The joints' own limits in the time law: derivatives, caps against brute force, a local slow-down."""

import dataclasses

import numpy as np
import pytest

from conftest import PAPER_JOB_TEXT, machine_text
from orthoglide.config.job import load_job
from orthoglide.data import shipped
from orthoglide.model import kinematics as kin
from orthoglide.model.differences import differences
from orthoglide.model.path import Arc, Line, Path
from orthoglide.plan import joint_caps
from orthoglide.plan.planner import PlanError, plan_job, schedule_job, timed_path
from orthoglide.plan.timelaw import segment_caps, speed_change_distance
from orthoglide.run.checks import checked_stream

CAM_POCKET = shipped("jobs/cam-pocket.yaml")
SLOW_SLIDER = machine_text(**{"slider_a: {min": "slider_a: {min: 0.0, max: 1.5, max_velocity: 0.1, "
                                                "max_acceleration: 20.0, max_jerk: 500.0}"})
NEAR_A_STEEP_POSE = """machine: machine.yaml
strategy: fixed
initial_table_position: 0.0
start: [0.3, 0.6]
path:
  - line: {to: [0.3, 0.08], feed: 0.05}
"""


def _fixed(machine, table=0.0):
    return lambda points, s: kin.inverse(machine.geometry, points, np.full(points.shape[:-1], table))


def _along_s(machine, path, s, h=1e-4):
    """rho', rho'', rho''' along s by five- and seven-point central differences of the exact joints."""
    rho = lambda x: kin.inverse(machine.geometry, path.point(x), np.zeros(len(x)))   # noqa: E731
    f = {k: rho(s + k * h) for k in range(-3, 4)}
    first = (f[-2] - 8 * f[-1] + 8 * f[1] - f[2]) / (12 * h)
    second = (-f[-2] + 16 * f[-1] - 30 * f[0] + 16 * f[1] - f[2]) / (12 * h * h)
    third = (f[-3] - 8 * f[-2] + 13 * f[-1] - 13 * f[1] + 8 * f[2] - f[3]) / (8 * h ** 3)
    return first, second, third


def test_derivatives_on_a_circle_with_the_table_held_match_differences_along_the_path(job):
    machine = job.machine
    path = Path((Arc((0.1, 0.55), 0.3, 0.0, 2 * np.pi, 0.05),))
    s = np.linspace(0.05, path.length - 0.05, 40)
    d = joint_caps.joint_derivatives(lambda p: _fixed(machine)(p, None), path.point(s), path.tangent(s))
    first, second, _ = _along_s(machine, path, s)
    np.testing.assert_allclose(d.along, first, atol=1e-6)
    np.testing.assert_allclose(d.along2 + d.across / 0.3, second, atol=1e-4)    # k = +1/r, counter-clockwise


def test_a_curvature_step_is_where_the_joints_acceleration_steps(job):
    """A line meeting a tangent arc: rho'' jumps by R_n / r, as one-sided differences of the joints see it."""
    machine = job.machine
    line = Line((0.0, 0.5), (0.1, 0.5), 0.05)
    arc = Arc((0.1, 0.52), 0.02, -np.pi / 2, np.pi, 0.05)
    path = Path((line, arc))
    point, tangent = path.point(np.array([0.1])), path.tangent(np.array([0.1]))
    d = joint_caps.joint_derivatives(lambda p: _fixed(machine)(p, None), point, tangent)
    h = 1e-4
    rho = lambda x: kin.inverse(machine.geometry, path.point(np.array(x)), np.zeros(len(x)))   # noqa: E731
    before = (rho([0.1 - 2 * h]) - 2 * rho([0.1 - h]) + rho([0.1])) / h ** 2
    after = (rho([0.1]) - 2 * rho([0.1 + h]) + rho([0.1 + 2 * h])) / h ** 2
    np.testing.assert_allclose(after - before, d.across / 0.02, rtol=0.05, atol=0.5)


def test_caps_against_a_brute_force_scan_of_the_speed(job_files):
    """On a long arc the grid resolves, each piece's cap keeps every joint's velocity, acceleration and
    jerk bound (with the piece's path limits) wherever brute force looks, and is no more than two levels
    below the largest speed that does."""
    job = load_job(job_files(NEAR_A_STEEP_POSE, SLOW_SLIDER))
    machine, limits = job.machine, job.path_limits
    path = Path((Arc((0.3, 0.35), 0.25, 0.0, np.pi, 1.0),))                # a feed slider_a cannot keep
    caps = segment_caps(path, np.array([1.0]), limits)
    bounds = joint_caps.speed_bounds(path, _fixed(machine), machine, limits, caps, {0, 1})
    assert bounds is not None and len(bounds.caps) > 3
    velocity, acceleration, jerk = joint_caps.joint_limits(machine)
    speeds = np.linspace(0.0, 2.0, 20001)
    for i in range(0, len(bounds.caps), max(1, len(bounds.caps) // 5)):
        s = np.clip(np.linspace(bounds.breaks[i], bounds.breaks[i + 1], 5), 1e-3, path.length - 1e-3)
        first, second, third = (np.abs(x).max(axis=0) for x in _along_s(machine, path, s))
        a, j = bounds.acceleration[i], bounds.jerk[i]
        v = speeds[:, None]
        ok = np.all((first * v <= velocity) & (second * v ** 2 + first * a <= acceleration)
                    & (third * v ** 3 + 3 * second * v * a + first * j <= jerk), axis=1)
        brute = speeds[np.argmin(ok) - 1] if not ok.all() else speeds[-1]
        assert bounds.caps[i] <= brute * (1 + 1e-3)
        assert bounds.caps[i] >= brute / joint_caps.LEVEL ** 2


def test_a_slider_too_slow_for_the_feed_near_one_pose_slows_the_tool_there_and_only_there(job_files):
    job = load_job(job_files(NEAR_A_STEEP_POSE, SLOW_SLIDER))
    machine, feed = job.machine, 0.05
    plan = plan_job(job)
    dt = machine.motion.cycle_time
    rates = np.abs(differences(plan.rho, dt, 1))
    assert np.all(rates <= machine.limits[0] * (1 + 1e-9))                     # every joint within its velocity
    for order in (2, 3):
        assert np.all(np.abs(differences(plan.rho, dt, order)) <= machine.limits[order - 1] * (1 + 1e-9))
    check, _ = checked_stream(job, machine.home)
    assert check.time_scale == 1.0                                             # no whole-job slow-down
    # the tool runs at its feed except near where slider_a's |rho'| * feed would pass 0.9 of its limit
    law = schedule_job(job).law
    t = np.arange(0.0, law.duration, dt)
    s, v, _ = law.sample(t)
    path = job.path
    steep = np.abs(_along_s(machine, path, np.clip(s, 1e-3, path.length - 1e-3))[0][:, 1]) * feed > 0.9 * 0.1
    assert steep.any() and not steep.all()
    near = joint_caps.GRID_STEP + speed_change_distance(0.0, feed, job.path_limits)
    slow_where = s[steep]
    far = np.min(np.abs(s[:, None] - slow_where[None, :]), axis=1) > near
    far &= (s > near) & (s < path.length - near)
    assert far.sum() > 0.5 * len(s)
    np.testing.assert_allclose(v[far], feed, rtol=1e-9)
    assert np.all(v[steep] < feed)
    assert law.duration > timed_path(job)[1].duration + 0.1


@pytest.mark.parametrize("strategy", ["optimal", "global"])
def test_the_cam_pocket_needs_no_whole_job_slow_down(strategy):
    """Its fillets and blends down to 12 um, where the curvature steps: the joints' bounds hold them."""
    job = load_job(CAM_POCKET)
    job = dataclasses.replace(job, strategy=strategy)
    check, _ = checked_stream(job, job.machine.home)
    assert check.time_scale == 1.0
    assert check.stretch < 1e-4                                    # the cycles' rounding only


def test_a_path_the_joints_bounds_would_make_eight_times_longer_is_refused(job_files):
    machine = machine_text(**{"table:    {min": "table:    {min: -1.0, max: 1.0, max_velocity: 0.0001, "
                                                 "max_acceleration: 5.0, max_jerk: 100.0}"})
    job = load_job(job_files(PAPER_JOB_TEXT, machine))
    with pytest.raises(PlanError, match="the joints' limits need the path to take .* more than 8 times"):
        plan_job(job)


def test_the_bounds_taken_block_by_block_are_those_of_the_whole_path(monkeypatch):
    """Blocks of 5 nodes (every junction and cell at some block's edge) give the bounds of one
    block, to the bit, with the table held (a strategy whose joints do not depend on the block)."""
    job = load_job(CAM_POCKET)
    blended, _ = timed_path(job)
    path, limits = blended.path, job.path_limits
    caps = segment_caps(path, np.array([seg.feed for seg in path.segments]), limits)

    def bounds():
        return joint_caps.speed_bounds(path, _fixed(job.machine, 0.1), job.machine, limits, caps, blended.stops)

    whole = bounds()
    monkeypatch.setattr(joint_caps, "NODE_BLOCK", 5)
    pieces = bounds()
    assert whole is not None and len(whole.caps) > 10 and np.any(np.isfinite(whole.at_breaks[1:-1]))
    for name in ("breaks", "caps", "acceleration", "jerk", "at_breaks"):
        assert np.array_equal(getattr(pieces, name), getattr(whole, name)), name
