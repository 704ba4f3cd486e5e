"""Placing the part on the table: the job's `placement` keys, and `orthoglide place`."""

import math

import numpy as np
import pytest

from orthoglide.config.job import load_job
from orthoglide.model.path import Placement

POCKET = """machine: machine.yaml
strategy: optimal
start: [0.0, 0.0]
path:
  - line: {to: [0.1, 0.0], feed: 0.05}
  - arc: {centre: [0.1, 0.05], sweep_deg: 180, feed: 0.05}
  - line: {to: [0.0, 0.1], duration: 3.0}
"""


def test_placement_moves_rotates_and_scales_every_segment(job_files):
    plain = load_job(job_files(POCKET))
    placed = load_job(job_files(POCKET + "placement: {offset: [0.2, 0.45], rotate_deg: 30, scale: 2}\n"))
    s = np.linspace(0, plain.path.length, 301)
    c, si = math.cos(math.radians(30)), math.sin(math.radians(30))
    expected = np.array([0.2, 0.45]) + 2 * plain.path.point(s) @ np.array([[c, -si], [si, c]]).T
    np.testing.assert_allclose(placed.path.point(2 * s), expected, atol=1e-12)
    assert placed.path.length == pytest.approx(2 * plain.path.length, rel=1e-12)
    np.testing.assert_allclose(placed.path.tangent(2 * s[1:-1]),
                               plain.path.tangent(s[1:-1]) @ np.array([[c, -si], [si, c]]).T, atol=1e-12)
    assert [seg.feed for seg in placed.path.segments[:2]] == [0.05, 0.05]    # feeds are cutting speeds
    # a duration holds for the placed segment: its feed follows the scaled length
    from orthoglide.model.profile import PathLimits, feed_for_duration
    limits = PathLimits(plain.machine.motion.max_path_acceleration, plain.machine.motion.max_path_jerk)
    assert placed.path.segments[2].feed == pytest.approx(feed_for_duration(0.2, 3.0, limits), rel=1e-12)
    assert placed.placement == Placement((0.2, 0.45), 30.0, 2.0)


def test_placement_composes_as_one_after_the_other():
    first, second = Placement((0.1, -0.2), 20.0, 1.5), Placement((0.3, 0.4), -65.0, 0.5)
    p = np.random.default_rng(3).uniform(-1, 1, (50, 2))
    np.testing.assert_allclose(first.then(second).point(p), second.point(first.point(p)), atol=1e-14)


def test_a_gcode_job_is_placed_the_same_way(job_files):
    text = ("machine: machine.yaml\nstrategy: optimal\nplacement: {offset: [0.1, 0.5], rotate_deg: 90}\n"
            "gcode:\n  program: |\n    G21 G90\n    G0 X0 Y0\n    G1 X100 Y0 F600\n    G2 X100 Y100 I0 J50\n")
    job = load_job(job_files(text))
    np.testing.assert_allclose(job.path.segments[0].start, (0.1, 0.5), atol=1e-12)    # G1 from (0, 0)
    np.testing.assert_allclose(job.path.segments[0].end, (0.1, 0.6), atol=1e-12)
    np.testing.assert_allclose(job.path.segments[-1].end, (0.0, 0.6), atol=1e-12)
