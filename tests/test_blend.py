"""Look-ahead: blends within the tolerance, merged runs, speeds on arcs, durations near length / feed."""

import math

import numpy as np
import pytest

from orthoglide.model.path import EXACT_STOP, Arc, Blend, Line, Path, ToolEvent
from orthoglide.model.profile import PathLimits, profile, monotonic
from orthoglide.plan.blend import blend_path
from orthoglide.plan.timelaw import build_time_law, reachable_speed, speed_change_distance

LIMITS = PathLimits(max_acceleration=2.0, max_jerk=50.0)


def polyline(points, feed=0.05, blend=None):
    return Path(tuple(Line(tuple(a), tuple(b), feed, blend) for a, b in zip(points[:-1], points[1:])))


def distance_to_polyline(xy, points):
    a, b = np.asarray(points[:-1]), np.asarray(points[1:])
    d = b - a
    u = np.clip(np.einsum("nkj,kj->nk", xy[:, None, :] - a, d) / np.sum(d * d, axis=1), 0.0, 1.0)
    nearest = a + u[..., None] * d
    return np.min(np.linalg.norm(xy[:, None, :] - nearest, axis=2), axis=1)


@pytest.mark.parametrize("seed", range(6))
def test_blended_path_stays_within_the_tolerance_of_the_programmed_polyline(seed):
    rng = np.random.default_rng(seed)
    points = np.cumsum(rng.uniform(-0.01, 0.01, (40, 2)), axis=0)
    tolerance = [1e-5, 1e-4, 1e-3][seed % 3]
    blended = blend_path(polyline(points), Blend(tolerance, tolerance))
    s = np.linspace(0.0, blended.path.length, 20001)
    measured = distance_to_polyline(blended.path.point(s), points).max()
    assert measured <= tolerance * (1 + 1e-9)
    assert measured <= blended.deviation * (1 + 1e-9) + 1e-12      # the reported bound is a bound
    assert blended.blends > 0
    # the blended path is tangent-continuous wherever it does not stop
    turns = blended.path.turns()
    stops = np.array(sorted(blended.stops))
    inner = np.setdiff1d(np.arange(1, len(blended.path.segments)), stops)
    assert np.all(np.abs(turns[inner - 1]) < 1e-9)


def test_a_right_angle_blend_is_the_junction_deviation_circle():
    tolerance = 1e-4
    path = polyline([(0, 0), (0.1, 0), (0.1, 0.1)], blend=Blend(tolerance, 0.0))
    blended = blend_path(path, EXACT_STOP)
    arc = blended.path.segments[1]
    assert isinstance(arc, Arc)
    # by hand: |corner - centre| - r = r (sqrt(2) - 1) = tolerance
    assert arc.radius == pytest.approx(tolerance / (math.sqrt(2) - 1), rel=1e-12)
    assert math.dist((0.1, 0.0), arc.centre) - arc.radius == pytest.approx(tolerance, rel=1e-9)
    assert arc.sweep == pytest.approx(math.pi / 2, rel=1e-12)
    assert blended.stops == {0, 3} and blended.blends == 1


def test_exact_stop_arcs_and_events_are_not_blended():
    path = polyline([(0, 0), (0.1, 0), (0.1, 0.1)], blend=EXACT_STOP)
    assert blend_path(path, Blend(1e-3, 1e-3)).blends == 0
    with_event = Path(polyline([(0, 0), (0.1, 0), (0.1, 0.1)]).segments,
                      (ToolEvent(1, "dwell", hold=0.5),))
    blended = blend_path(with_event, Blend(1e-3, 1e-3))
    assert blended.blends == 0 and blended.events[0][0] == 1 and blended.holds == {1: 0.5}
    law = build_time_law(blended.path, LIMITS, stops=blended.stops, holds=blended.holds)
    s, v, _ = law.sample(np.array([law.arrivals[1], law.arrivals[1] + 0.25, law.starts[1]]))
    np.testing.assert_allclose(s, 0.1, atol=1e-12)
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    assert law.starts[1] - law.arrivals[1] == pytest.approx(0.5)


def test_collinear_and_nearly_collinear_runs_merge_within_q():
    x = np.linspace(0.0, 0.1, 2001)
    wobble = 1e-6 * np.sin(np.arange(len(x)))
    blended = blend_path(polyline(np.column_stack([x, wobble])), Blend(1e-5, 1e-5))
    assert len(blended.path.segments) == 1 and blended.merged == 1999
    points = np.column_stack([x, wobble])
    measured = distance_to_polyline(points, np.array([blended.path.segments[0].start, blended.path.segments[0].end]))
    assert measured.max() == pytest.approx(blended.deviation, rel=1e-9)
    assert blended.deviation <= 2e-6                    # twice the wobble, at most: the chord's ends wobble too
    # a wobble beyond Q is not merged away
    bigger = blend_path(polyline(np.column_stack([x, 100 * wobble])), Blend(1e-5, 1e-5))
    assert len(bigger.path.segments) > 100


def test_reachable_speed_inverts_the_jerk_limited_distance_and_ruckig_finds_the_move():
    rng = np.random.default_rng(1)
    for _ in range(300):
        v = float(rng.choice([0.0, rng.uniform(0.0, 1.0)]))
        length = float(10 ** rng.uniform(-3, 0))
        w = reachable_speed(v, length, LIMITS)
        assert speed_change_distance(v, w, LIMITS) == pytest.approx(length, rel=1e-9)
        move = profile(0.0, length * (1 + 1e-6), v, w, 10.0, LIMITS)
        assert monotonic(move)       # feasible (a conservative bound: a brief dip in speed can need less)


def test_speed_on_an_arc_is_bounded_by_its_sideways_acceleration_and_jerk_there_only():
    r = 0.0005
    path = Path((Line((0, 0), (0.2, 0), 0.1), Arc((0.2, r), r, -math.pi / 2, math.pi / 2, 0.1),
                 Line((0.2 + r, r), (0.2 + r, 0.2), 0.1)))
    law = build_time_law(path, LIMITS)
    t = np.linspace(0, law.duration, 200001)
    s, v, _ = law.sample(t)
    on_arc = (s > path.breaks[1]) & (s < path.breaks[2])
    cap = min(math.sqrt(LIMITS.max_acceleration * r), (LIMITS.max_jerk * r * r) ** (1 / 3))
    assert v[on_arc].max() <= cap * (1 + 1e-9)
    assert v[on_arc].max() >= cap * (1 - 1e-6)            # and reaches it
    assert v.max() == pytest.approx(0.1, rel=1e-9)         # the lines keep their feed


@pytest.mark.parametrize("chords", [360, 1000, 5000])
def test_a_circle_of_chords_keeps_its_feed_within_five_percent(chords):
    angles = np.linspace(0, 2 * math.pi, chords + 1)
    points = 0.1 * np.column_stack([np.cos(angles), np.sin(angles)])
    blended = blend_path(polyline(points), Blend(2e-5, 2e-5))
    law = build_time_law(blended.path, LIMITS, stops=blended.stops)
    ideal = sum(seg.length for seg in polyline(points).segments) / 0.05
    assert law.duration <= ideal * 1.05
    assert blended.deviation <= 2e-5 * (1 + 1e-9)


def test_a_fine_polygon_with_rounded_coordinates_plans_at_its_feed():
    """1 mm chords of a 0.4 m circle written to 0.1 um, as G-code gives them: their lengths
    differ by nanometres, so blending leaves lines of tens of nanometres between blends,
    on which Ruckig finds no move; the time law crosses them at constant speed."""
    angles = np.arange(41) * 1e-3 / 0.4
    points = np.round(np.column_stack([0.1 + 0.4 * np.cos(angles), 0.55 + 0.4 * np.sin(angles)]), 7)
    blended = blend_path(polyline(points, feed=0.25), Blend(2e-5, 2e-5))
    short = [seg.length for seg in blended.path.segments if isinstance(seg, Line) and seg.length < 1e-6]
    assert short                                         # the case this test is about
    law = build_time_law(blended.path, LIMITS, stops=blended.stops)
    dt = 1e-5
    s, v, _ = law.sample(np.arange(0.0, law.duration + dt, dt))
    assert np.all(np.diff(s) >= -1e-12) and s[-1] == pytest.approx(blended.path.length, abs=1e-12)
    assert np.abs(np.diff(s, 2)).max() / dt ** 2 <= LIMITS.max_acceleration * (1 + 1e-5)
    assert v.max() <= 0.25 * (1 + 1e-9)
