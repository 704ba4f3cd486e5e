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


BAD = """machine: machine.yaml
strategy: optimal
path:
  - circle: {centre: [-0.6, -0.2], diameter: 0.3, duration: 6.0}
"""


def test_place_is_within_one_percent_of_a_brute_force_search(job_files, monkeypatch):
    from orthoglide.plan import placement
    from orthoglide.plan.workspace import workspace_map

    monkeypatch.setattr(placement, "COARSE_SAMPLES", 12)
    monkeypatch.setattr(placement, "FINE_SAMPLES", 12)
    job = load_job(job_files(BAD))
    wmap = workspace_map(job.machine, 0.005)
    centre = placement.centre_of(job.path)
    xy = placement.samples(job.path, 12)
    as_written = placement.scores(job, xy[None])[0]
    found = placement.search(job, wmap)[0]
    # brute force: every shift of a 2 cm lattice whose path the map puts in reach, scored the same way
    reach = wmap.points()[np.isfinite(wmap.kappa_best)]
    low, high = reach.min(axis=0) - centre, reach.max(axis=0) - centre
    grid = np.stack(np.meshgrid(np.arange(low[0], high[0], 0.02), np.arange(low[1], high[1], 0.02)), -1).reshape(-1, 2)
    inside = wmap.reachable(placement.moved(xy, centre, grid, np.zeros(len(grid)))).all(axis=1)
    brute = placement.scores(job, placement.moved(xy, centre, grid[inside], np.zeros(inside.sum()))).min()
    assert np.isfinite(as_written) and as_written > 1.5 * brute          # it was placed badly
    assert found.score <= 1.01 * brute
    # the score is what the planner gets: the optimal strategy's worst kappa at those points
    placed = placement.placed_job(job, found)
    np.testing.assert_allclose(placed.path.point(np.linspace(0, placed.path.length, 12)),
                               placement.moved(xy, centre, np.array([found.shift]), np.array([0.0]))[0], atol=1e-12)


def test_place_with_rotation_turns_a_long_slot_into_the_reach(job_files, monkeypatch):
    from orthoglide.plan import placement
    from orthoglide.plan.workspace import workspace_map

    monkeypatch.setattr(placement, "COARSE_CANDIDATES", 400)

    slot = ("machine: machine.yaml\nstrategy: optimal\nstart: [0.0, 0.0]\n"
            "path:\n  - line: {to: [0.0, 1.6], feed: 0.2}\n  - line: {to: [0.1, 1.6], feed: 0.2}\n")
    job = load_job(job_files(slot))
    wmap = workspace_map(job.machine, 0.01)
    straight = placement.search(job, wmap)
    turned = placement.search(job, wmap, rotate=True)[0]
    assert turned.score < (straight[0].score if straight else np.inf)
    assert abs(((turned.angle_deg + 90) % 180) - 90) > 10     # it did turn


def test_place_command_writes_the_placed_job(job_files, tmp_path, capsys):
    from orthoglide.cli.main import main
    from orthoglide.config.job import STRATEGIES
    from orthoglide.plan.planner import plan_job

    path = job_files(BAD)
    out = tmp_path / "sub" / "placed.yaml"
    assert main(["place", str(path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    before = float(printed.split("as written: worst kappa ")[1].split()[0])
    after = float(printed.split("placed:     worst kappa ")[1].split()[0])
    placed = load_job(out)
    plans = {s: plan_job(placed, s) for s in STRATEGIES}          # every strategy within the limits
    assert plans["optimal"].kappa.max() == pytest.approx(after, abs=1e-4)
    assert after < before / 1.3
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
