"""Paths by arc length: points, unit tangents that are the derivative of the points, and corners."""

import math

import numpy as np
import pytest

from orthoglide.config.job import load_job
from orthoglide.model.path import Arc, Line, Path

from conftest import CONFIG


@pytest.mark.parametrize("segment", [
    Line((0.1, 0.2), (0.4, -0.1), 0.05),
    Arc((0.1, 0.5), 0.2, 0.3, 2.5, 0.05),              # counter-clockwise
    Arc((0.1, 0.5), 0.2, 0.3, -2.5, 0.05),             # clockwise
    Arc((-0.3, 0.1), 0.05, -1.0, -7.0, 0.05),          # more than a turn, clockwise
], ids=["line", "ccw arc", "cw arc", "cw arc past a turn"])
def test_tangent_is_the_derivative_of_the_point_by_arc_length(segment):
    s = np.linspace(0.0, segment.length, 41)[1:-1]
    h = 1e-7
    derivative = (segment.point(s + h) - segment.point(s - h)) / (2 * h)
    np.testing.assert_allclose(segment.tangent(s), derivative, atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(segment.tangent(s), axis=1), 1.0, atol=1e-12)
    fine = np.linspace(0.0, segment.length, 4001)                   # and s is the arc length
    chords = np.linalg.norm(np.diff(segment.point(fine), axis=0), axis=1).sum()
    np.testing.assert_allclose(chords, segment.length, rtol=1e-6)


def test_lines_tangent_to_arcs_either_way_make_no_corner_and_a_turn_makes_one():
    ccw = Path((Line((0.0, 0.0), (0.1, 0.0), 0.1), Arc((0.1, 0.05), 0.05, -math.pi / 2, math.pi, 0.1),
                Line((0.1, 0.1), (0.0, 0.1), 0.1)))
    cw = Path((Line((0.0, 0.0), (0.1, 0.0), 0.1), Arc((0.1, -0.05), 0.05, math.pi / 2, -math.pi, 0.1),
               Line((0.1, -0.1), (0.0, -0.1), 0.1)))
    assert ccw.corners() == [] and cw.corners() == []
    turn = Path((Line((0.0, 0.0), (0.1, 0.0), 0.1), Line((0.1, 0.0), (0.1, 0.1), 0.1)))
    assert turn.corners() == [1]


def test_the_gcode_example_stops_exactly_at_its_two_real_corners():
    """Into and out of the rapid between the slot and the contour; every arc joins its lines tangentially."""
    path = load_job(CONFIG / "jobs" / "gcode-slot.yaml").path
    assert path.corners() == [4, 5]
