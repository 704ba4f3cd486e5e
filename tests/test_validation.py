"""The stream's validation and the stop, each safeguard proven on its own.

Every test breaks one thing the validation, the follower or the stop must catch, with
nothing else wrong, and checks that it is caught by that safeguard (its own message),
not by a later one.
"""

import dataclasses
import re

import numpy as np
import pytest

from orthoglide.plan.planner import plan_job
from orthoglide.stream import setpoints as sp
from orthoglide.stream.stop import controlled_stop
from orthoglide.stream.validate import decode, encode, validate



@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("side", ["min", "max"])
def test_validation_refuses_a_setpoint_past_either_end_of_each_joints_travel(job, stream, axis, side):
    bad = stream.position.copy()
    joint = job.machine.joints[axis]
    bad[4000:4003, axis] = joint.min - 1e-7 if side == "min" else joint.max + 1e-7
    with pytest.raises(sp.SetpointError, match=rf"cycle 4000\), {joint.name}: position .* m is outside"):
        validate(dataclasses.replace(stream, position=bad), job.machine)


def test_encoding_refuses_a_target_outside_the_travel_whatever_produced_it(job):
    position = np.array([[0.0, 0.75, 0.75], [0.0, -1e-9, 0.75]])
    with pytest.raises(sp.SetpointError, match=r"refusing to send slider_a = -1e-09 m \(cycle 1\)"):
        encode(job.machine, position)
    np.testing.assert_array_equal(decode(job.machine, encode(job.machine, position[:1])), position[:1])


def test_validation_checks_the_encoded_targets_against_the_path(job, stream):
    """A scale too coarse for the path tolerance passes as floats and is refused as counts.

    (The machine file refuses such a scale when it is read; the machine is built past that
    check here, so that the validation's own check of the counts is what is tested.)
    """
    validate(stream, job.machine)
    coarse = dataclasses.replace(job.machine, drives=tuple(dataclasses.replace(d, counts_per_meter=2e4)
                                                           for d in job.machine.drives))
    with pytest.raises(sp.SetpointError, match="path deviation"):
        validate(stream, coarse)


def test_a_segment_that_ruckig_would_stretch_is_detected(job):
    """A held table that steps 1 mm between two waypoints (at rest at both) needs far more than 5 ms: Stretched."""
    plan = plan_job(job, "fixed")
    rho = plan.rho.copy()
    rho[2003:, 0] += 1e-3                   # between the waypoints of cycles 2000 and 2005
    with pytest.raises(sp.Stretched, match=r"stretched from 0.0050 to"):
        sp.follow(dataclasses.replace(plan, rho=rho), job.machine)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("direction", [-1.0, 1.0])
def test_the_stop_ramp_never_leaves_the_travel(job, axis, direction):
    """Moving at full speed 1 mm from a limit, towards it: the ramp needs more room and is held at the limit."""
    machine = job.machine
    position = (machine.lower + machine.upper) / 2
    position[axis] = (machine.upper if direction > 0 else machine.lower)[axis] - direction * 1e-3
    velocity = np.zeros(3)
    velocity[axis] = direction * machine.max_velocity[axis]
    ramp = controlled_stop(machine, position, velocity, np.zeros(3))
    assert np.all(ramp >= machine.lower) and np.all(ramp <= machine.upper)
    limit = (machine.upper if direction > 0 else machine.lower)[axis]
    assert ramp[-1, axis] == limit                       # it did reach the limit: the clamp was needed


def test_the_travel_is_inclusive_and_a_count_past_it_is_refused(job):
    machine = job.machine
    ends = np.array([machine.lower, machine.upper])
    np.testing.assert_allclose(decode(machine, encode(machine, ends)), ends, atol=1e-8)
    for row in ends:
        for axis in range(3):
            past = row.copy()
            past[axis] += 1e-9 if row[axis] == machine.upper[axis] else -1e-9
            with pytest.raises(sp.SetpointError, match="refusing to send"):
                encode(machine, past[None])


def test_a_scale_whose_counts_overflow_int32_is_refused_when_encoding(job):
    """(The machine file refuses such a scale when it is read; built past that check, encoding refuses it too.)"""
    huge = dataclasses.replace(job.machine, drives=tuple(dataclasses.replace(d, counts_per_meter=1e10)
                                                         for d in job.machine.drives))
    with pytest.raises(sp.SetpointError, match="the drives' counts cannot carry the stream"):
        encode(huge, np.array([[0.5, 0.75, 0.75]]))


def test_validation_refuses_a_position_that_is_not_a_number(job, stream):
    bad = stream.position.copy()
    bad[3000, 2] = np.nan
    with pytest.raises(sp.SetpointError, match=r"cycle 3000\): position nan is not a number"):
        validate(dataclasses.replace(stream, position=bad), job.machine)


def test_the_reported_peaks_are_the_streams_own_by_finite_differences(job, stream):
    from orthoglide.model.differences import peaks
    report = validate(stream, job.machine)
    use = peaks(stream.position, stream.cycle_time) / job.machine.limits
    np.testing.assert_allclose([report.velocity, report.acceleration, report.jerk], use, rtol=1e-12)
    assert np.all(use > 0.05)


def test_a_rate_violation_is_named_at_the_cycle_of_the_step(job, stream):
    bad = stream.position.copy()
    bad[6000:, 0] += 2e-7                  # a 0.2 um step: the third difference first sees it at cycle 6000
    with pytest.raises(sp.SetpointError, match=r"at t = 6.0000 s \(cycle 6000\), table: jerk"):
        validate(dataclasses.replace(stream, position=bad), job.machine)


def test_a_path_deviation_is_named_at_its_worst_cycle(job, stream):
    """A smooth 60 um offset of one slider from mid-job on: within every rate, off the path after it."""
    bad = stream.position.copy()
    start = stream.path_start + 3000
    bad[start:start + 200, 2] += 30e-6 * (1 - np.cos(np.linspace(0, np.pi, 200)))
    bad[start + 200:, 2] += 60e-6
    from orthoglide.model import kinematics as kin
    sent = decode(job.machine, encode(job.machine, bad))                # what the validation judges
    deviation = np.linalg.norm(kin.forward(job.machine.geometry, sent[stream.path_start:], stream.plan.assembly)
                               - stream.plan.xy, axis=1)
    expected = stream.path_start + int(np.argmax(deviation))          # the refusal names the worst cycle
    assert deviation.max() > job.machine.motion.path_tolerance and expected > start
    with pytest.raises(sp.SetpointError, match=rf"\(cycle {expected}\): path deviation"):
        validate(dataclasses.replace(stream, position=bad), job.machine)


def test_a_pose_the_links_cannot_reach_is_refused_as_off_the_path(job, stream):
    """Joints inside their travel and every rate, but for a while the links cannot meet (A and B more
    than 2 L apart): forward kinematics has no answer there, and that is off the path, not unknown."""
    from orthoglide.model import kinematics as kin
    cycles = 4001
    out = (1 - np.cos(np.linspace(0, 2 * np.pi, cycles))) / 2            # sliders out and back in 4 s, gently
    position = np.column_stack([np.zeros(cycles), 0.75 + 0.7 * out, 0.75 + 0.7 * out])
    unreachable = ~np.isfinite(kin.forward(job.machine.geometry, position, stream.plan.assembly)[:, 0])
    assert unreachable.any() and not unreachable.all()
    plan = dataclasses.replace(stream.plan, t=0.001 * np.arange(cycles),
                               xy=kin.forward(job.machine.geometry, np.minimum(position, 1.0), stream.plan.assembly))
    slow = dataclasses.replace(stream, position=position, velocity=np.zeros((cycles, 3)),
                               acceleration=np.zeros((cycles, 3)), path_start=0, plan=plan)
    with pytest.raises(sp.SetpointError, match="path deviation"):
        validate(slow, job.machine)


def test_a_stop_ramp_held_at_a_limit_says_so(job, caplog):
    machine = job.machine
    position = (machine.lower + machine.upper) / 2
    position[1] = machine.upper[1] - 1e-3
    velocity = np.array([0.0, machine.max_velocity[1], 0.0])
    with caplog.at_level("WARNING", logger="orthoglide.stream.stop"):
        controlled_stop(machine, position, velocity, np.zeros(3))
    assert "the stop ramp reaches a joint limit and is held there" in caplog.text


@pytest.mark.parametrize("side", ["min", "max"])
def test_a_stream_resting_exactly_on_the_end_of_the_travel_is_valid(job, stream, side):
    """The travel is inclusive in the validation too: a machine at rest on slider A's end passes."""
    from orthoglide.model import kinematics as kin
    machine = job.machine
    position = np.tile([0.0, machine.lower[1] if side == "min" else machine.upper[1], 0.9], (50, 1))
    plan = dataclasses.replace(stream.plan, t=0.001 * np.arange(50),
                               xy=kin.forward(machine.geometry, position, stream.plan.assembly))
    resting = dataclasses.replace(stream, position=position, velocity=np.zeros((50, 3)),
                                  acceleration=np.zeros((50, 3)), path_start=0, plan=plan)
    assert np.all(np.isfinite(plan.xy))
    report = validate(resting, machine)
    assert report.path_deviation < 1e-9


def test_a_waypoint_ruckig_cannot_reach_within_the_limits_is_a_stretch_to_plan_slower(job):
    """A 1 mm step of the table in a moving plan: its waypoints' accelerations are past the limit, Ruckig
    refuses the segment outright, and the follower says the plan must run slower (it does not sample on)."""
    plan = plan_job(job)
    rho = plan.rho.copy()
    rho[2000:, 0] += 1e-3
    with pytest.raises(sp.Stretched, match=r"(?s)segment at t = 1.99\d+ s: .*ruckig"):
        sp.follow(dataclasses.replace(plan, rho=rho), job.machine)


def test_the_path_starts_exactly_at_the_plans_first_pose_and_follows_it_from_there(job, stream):
    plan = stream.plan
    first = stream.path_start
    np.testing.assert_array_equal(stream.position[first], plan.rho[0])
    # within what Ruckig's jerk-limited interpolation allows at a start from rest (tens of nm),
    # far below the plan's own motion over the first waypoint interval (about a micrometre)
    np.testing.assert_allclose(stream.position[first:first + 5], plan.rho[:5], atol=2e-7)
    assert np.abs(plan.rho[5] - plan.rho[0]).max() > 5e-7
    np.testing.assert_array_equal(stream.velocity[first], 0.0)


def _held(position, row, copies):
    return np.concatenate([position[:row + 1], np.repeat(position[row:row + 1], copies, axis=0), position[row + 1:]])


def test_a_pause_sent_twice_and_three_times_bounds_every_longer_pause_brute_force():
    from orthoglide.model.differences import differences
    rng = np.random.default_rng(14)
    for _ in range(200):
        position = rng.normal(size=(12, 1)).cumsum(axis=0)
        row = int(rng.integers(3, 9))
        checked = {order: set() for order in (1, 2, 3)}
        for copies in (0, 1, 2):                      # the stream itself, and what the validation checks
            for order in checked:
                checked[order] |= set(np.round(differences(_held(position, row, copies), 1.0, order)[:, 0], 12))
        for copies in range(3, 12):
            for order in checked:
                seen = set(np.round(differences(_held(position, row, copies), 1.0, order)[:, 0], 12))
                assert seen <= checked[order] | {0.0}, (copies, order)


def test_a_pause_where_the_stream_moves_is_found_also_across_a_seam_and_only_that_one(job, stream):
    from orthoglide.stream.validate import StreamValidator
    plan = stream.plan
    row, last = 4000, len(stream.position) - 1
    for split in (len(stream.position) - 10, row + 1, row - 1, row + 3, row + 4, row - 3):
        validator = StreamValidator(job.machine, stream.cycle_time, plan.assembly, pauses=[row, last - 1])
        path = stream.path_start
        validator.add(stream.position[:split], plan.xy[:max(0, split - path)])
        validator.add(stream.position[split:], plan.xy[max(0, split - path):])
        validator.close()
        (found,) = validator.unpaused
        assert found[0] == row and re.search(rf"cycle {row}\).*a pause there: encoded (acceleration|jerk)", found[1])


def test_a_pause_on_the_resting_end_of_the_stream_stands_still(job, stream):
    from orthoglide.stream.validate import StreamValidator
    last = len(stream.position) - 1
    validator = StreamValidator(job.machine, stream.cycle_time, stream.plan.assembly, pauses=[last - 1, last])
    validator.add(stream.position, stream.plan.xy)
    validator.close()
    assert validator.unpaused == []
