"""The time law: rest to rest, constant feed, jerk-limited ramps, exact stops at corners."""

import math

import numpy as np
import pytest

from orthoglide.model.path import Arc, Line, Path
from orthoglide.model.profile import PathLimits, feed_for_duration, rest_to_rest_duration
from orthoglide.plan.timelaw import build_time_law

LIMITS = PathLimits(max_acceleration=2.0, max_jerk=50.0)


def sampled(law, dt=1e-4):
    t = np.arange(0.0, law.duration + dt, dt)
    s, v, a = law.sample(t)
    return t, s, v, a


def test_circle_with_a_duration_takes_exactly_that_long_from_rest_to_rest():
    length = 0.8 * math.pi
    feed = feed_for_duration(length, 10.0, LIMITS)
    assert rest_to_rest_duration(length, feed, LIMITS) == pytest.approx(10.0, abs=1e-9)
    law = build_time_law(Path((Arc((0.1, 0.55), 0.4, 0.0, 2 * math.pi, feed),)), LIMITS)
    t, s, v, a = sampled(law)
    assert law.duration == pytest.approx(10.0, abs=1e-9)
    assert s[0] == 0 and s[-1] == pytest.approx(length, abs=1e-12)
    assert v[0] == 0 and abs(v[-1]) < 1e-12 and a[0] == 0
    cruise = v > feed * (1 - 1e-9)
    assert cruise.sum() * 1e-4 > 8.0                    # most of the job at the constant feed
    assert np.all(v <= feed * (1 + 1e-12))


def test_ramps_respect_the_path_acceleration_and_jerk_by_finite_differences():
    path = Path((Line((0, 0), (0.3, 0), 0.2), Line((0.3, 0), (0.5, 0), 0.05)))
    law = build_time_law(path, LIMITS)
    dt = 1e-4
    t, s, v, a = sampled(law, dt)
    assert np.all(np.diff(s) >= -1e-12)                  # never runs backwards
    fd_v = np.diff(s) / dt
    fd_a = np.diff(s, 2) / dt ** 2
    fd_j = np.diff(s, 3) / dt ** 3
    assert fd_a.max() <= LIMITS.max_acceleration * (1 + 1e-6)
    assert np.abs(fd_j).max() <= LIMITS.max_jerk * (1 + 1e-3)
    assert fd_v.max() <= 0.2 * (1 + 1e-9)


def test_a_smooth_join_is_passed_at_the_lower_feed_and_a_corner_is_an_exact_stop():
    smooth = Path((Line((0, 0), (0.3, 0), 0.2), Line((0.3, 0), (0.5, 0), 0.05)))
    law = build_time_law(smooth, LIMITS)
    at_join = law.sample(np.array([law.starts[1]]))[1][0]
    assert at_join == pytest.approx(0.05, rel=1e-9)
    corner = Path((Line((0, 0), (0.3, 0), 0.2), Line((0.3, 0), (0.3, 0.2), 0.2)))
    assert corner.corners() == [1]
    law = build_time_law(corner, LIMITS)
    s, v, _ = law.sample(np.array([law.starts[1]]))
    assert s[0] == pytest.approx(0.3, abs=1e-12) and abs(v[0]) < 1e-12


def test_tangent_arcs_and_lines_have_no_corners():
    path = Path((Line((0.03, 0.4), (0.27, 0.4), 0.05), Arc((0.27, 0.43), 0.03, -math.pi / 2, math.pi / 2, 0.05),
                 Line((0.30, 0.43), (0.30, 0.67), 0.05)))
    assert path.corners() == []
    law = build_time_law(path, LIMITS)
    v = law.sample(np.linspace(0.5, law.duration - 0.5, 200))[1]
    np.testing.assert_allclose(v, 0.05, rtol=1e-9)


def test_a_segment_too_short_to_brake_in_lowers_the_speed_before_it():
    path = Path((Line((0, 0), (0.5, 0), 0.5), Line((0.5, 0), (0.5005, 0), 0.5), Line((0.5005, 0), (0.5005, 0.1), 0.1)))
    law = build_time_law(path, LIMITS)
    t, s, v, a = sampled(law, 1e-5)
    assert np.all(np.diff(s) >= -1e-12)
    assert np.abs(np.diff(s, 2) / 1e-10).max() <= LIMITS.max_acceleration * (1 + 1e-5)
    stop = law.starts[2]
    assert abs(law.sample(np.array([stop]))[1][0]) < 1e-12


def test_time_scaling_runs_the_same_law_slower():
    path = Path((Line((0, 0), (0.3, 0), 0.2),))
    law = build_time_law(path, LIMITS)
    slow = law.scaled(2.0)
    assert slow.duration == pytest.approx(2 * law.duration)
    t = np.linspace(0, law.duration, 50)
    s, v, a = law.sample(t)
    s2, v2, a2 = slow.sample(2 * t)
    np.testing.assert_allclose(s2, s, atol=1e-15)
    np.testing.assert_allclose(v2, v / 2, atol=1e-15)
    np.testing.assert_allclose(a2, a / 4, atol=1e-15)


@pytest.mark.parametrize("scale", [1.0, 1.7])
def test_time_at_is_the_inverse_of_the_law_and_leaves_a_stop_when_the_tool_does(scale):
    """A square with exact stops and a hold: t -> s -> t where the tool moves, and at a joint the
    instant it leaves (its arrival plus the hold), whatever the law's time scale."""
    square = [(0, 0), (0.2, 0), (0.2, 0.2), (0, 0.2), (0, 0)]
    path = Path(tuple(Line(a, b, 0.1) for a, b in zip(square[:-1], square[1:])))
    law = build_time_law(path, LIMITS, holds={2: 0.5}).scaled(scale)
    t = np.linspace(0.0, law.duration, 20001)
    s, v, _ = law.sample(t)
    moving = v > 1e-3
    np.testing.assert_allclose(law.time_at(s[moving]), t[moving], rtol=0, atol=1e-9)
    np.testing.assert_allclose(law.time_at(path.breaks[1:4]), law.starts[1:4], rtol=0, atol=1e-12)
    assert law.starts[2] == pytest.approx(law.arrivals[2] + 0.5 * scale)
