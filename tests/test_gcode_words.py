"""The words of real 2-D machining programs: each one's meaning on this machine."""

import math

import numpy as np
import pytest

from orthoglide.config.gcode import read_program
from orthoglide.config.yamlfile import ConfigError
from orthoglide.model.path import EXACT_STOP, Blend, Line

START = "G21 G90 G17\nG0 X100 Y500\n"


def events(text, **options):
    program = read_program(START + text, None, **options)
    return program, [(e.joint, e.kind, e.value, e.hold) for e in program.events]


def test_z_engages_at_the_start_of_a_plunge_or_ramp_and_retracts_at_the_end_of_a_lift():
    program, found = events("G0 Z5\nG1 Z-1 F300\nG1 X110 F600\nG1 X120 Z-2\nG1 X130 Z3\nG0 X140\n")
    assert found == [(0, "engage", None, 0.0), (3, "retract", None, 0.0)]
    assert [type(s) for s in program.segments] == [Line] * 4     # Z alone moves nothing in XY
    _, ramp = events("G0 Z5\nG1 X110 Z-1 F600\nG1 X120\nG0 Z5\n")
    assert ramp == [(0, "engage", None, 0.0), (2, "retract", None, 0.0)]
    _, threshold = events("G0 Z5\nG1 Z1 F300\nG1 X110 F600\n", engage_z=0.002)   # engage_z 2 mm
    assert threshold == [(0, "engage", None, 0.0)]


def test_spindle_coolant_and_speed_words_are_events_with_their_values():
    _, found = events("S12000 M3 M8\nG1 X110 F600\nS8000\nG1 X120\nM5 M9\nM4 S500 M7\nG1 X130\nM2\n")
    assert found == [(0, "spindle_cw", 12000.0, 0.0), (0, "coolant_flood", None, 0.0),
                     (1, "spindle_speed", 8000.0, 0.0), (2, "spindle_stop", None, 0.0),
                     (2, "coolant_off", None, 0.0), (2, "spindle_ccw", 500.0, 0.0),
                     (2, "coolant_mist", None, 0.0), (3, "spindle_stop", None, 0.0), (3, "coolant_off", None, 0.0)]


def test_dwell_pauses_and_tool_change():
    _, found = events("G1 X110 F600\nG4 P1.5\nG1 X120 M0\nT3\nM6\nG1 X130 M1\nT4 M6\n")
    assert found == [(1, "dwell", None, 1.5), (2, "pause", None, 0.0), (2, "tool_change", 3.0, 0.0),
                     (3, "optional_pause", None, 0.0), (3, "tool_change", 4.0, 0.0)]


def test_work_offsets_and_machine_coordinates():
    offsets = {"G55": (50.0, -20.0)}
    program, _ = events("G55 G1 X10 Y10 F600\nG53 G0 X0 Y0\nG1 X10\nG54 G1 X5\n", offsets=offsets)
    ends = [s.end for s in program.segments]
    np.testing.assert_allclose(ends, [(0.06, -0.01), (0.0, 0.0), (0.06, 0.0), (0.005, 0.0)], atol=1e-12)


def test_path_control_modes_are_carried_by_the_segments():
    program, _ = events("G1 X110 F600\nG61\nG1 X120\nG61.1 G1 X130\nG64 P0.05\nG1 X140\nG64 P0.05 Q0.01\n"
                        "G1 X150\nG64\nG1 X160\n")
    assert [s.blend for s in program.segments] == [None, EXACT_STOP, EXACT_STOP, Blend(5e-5, 5e-5),
                                                   Blend(5e-5, 1e-5), None]


def test_tool_length_plane_compensation_off_and_canned_cycle_cancel_change_nothing_in_xy():
    plain, _ = events("G1 X110 F600\nG1 Y510\n")
    words, found = events("G43 H2 G40 G80\nG1 X110 F600\nG49 G17\nG1 Y510\n")
    assert words.segments == plain.segments and found == []


def test_an_ij_arc_within_linuxcncs_tolerance_ends_exactly_at_the_programmed_point():
    # start (100, 500), centre (110, 500), end 0.0282 mm off the circle: below 2 * 0.01 * sqrt(2) mm
    program, _ = events("G3 X120.0282 Y500 I10 F600\nG1 X130\n")
    arc = program.segments[0]
    np.testing.assert_allclose(arc.end, (0.1200282, 0.5), atol=1e-12)
    np.testing.assert_allclose(program.segments[1].start, arc.end, atol=0)
    assert arc.radius_change == pytest.approx(0.0282e-3, rel=1e-9)
    # a large arc may be off by up to 0.1 % of its radius: 0.09 mm on 100 mm
    big, _ = events("G3 X300.09 Y500 I100 F600\n")
    np.testing.assert_allclose(big.segments[0].end, (0.30009, 0.5), atol=1e-12)
    with pytest.raises(ConfigError, match="more than LinuxCNC's"):
        events("G3 X300.11 Y500 I100 F600\n")


def test_spiral_arc_points_follow_the_linear_radius():
    program, _ = events("G3 X120.0282 Y500 I10 F600\n")
    arc = program.segments[0]
    u = np.linspace(0, arc.length, 11)
    points = arc.point(u)
    radius = np.linalg.norm(points - np.asarray(arc.centre), axis=1)
    angle = np.unwrap(np.arctan2(points[:, 1] - arc.centre[1], points[:, 0] - arc.centre[0]))
    turned = angle - angle[0]
    np.testing.assert_allclose(radius, arc.radius + arc.radius_change * turned / math.pi, atol=1e-15)
    # the parameter is the arc length to the stated order, (rate / r)^2 / 2
    steps = np.linalg.norm(np.diff(arc.point(np.linspace(0, arc.length, 100001)), axis=0), axis=1).sum()
    rate = arc.radius_change / abs(arc.sweep)
    assert abs(steps / arc.length - 1) <= (rate / arc.radius) ** 2 / 2 * 1.01


def test_full_circles_from_i_j_alone_and_p_turns():
    program, _ = events("G2 I10 F600\nG3 X110 Y510 I10 P3\n")
    full, turns = program.segments
    assert full.sweep == pytest.approx(-2 * math.pi) and full.radius == pytest.approx(0.01)
    assert turns.sweep == pytest.approx(2 * math.pi * 2 + 3 * math.pi / 2)     # from 180 deg to 90 deg, ccw
    np.testing.assert_allclose(turns.end, (0.11, 0.51), atol=1e-12)


def test_r_arcs_take_linuxcncs_radius_tolerance():
    program, _ = events("G2 X120.00254 Y500 R10 F600\n")           # chord 2R + 0.00254 mm: accepted
    arc = program.segments[0]
    assert abs(arc.sweep) == pytest.approx(math.pi, abs=1e-9)
    with pytest.raises(ConfigError, match="too small to reach"):
        events("G2 X120.00256 Y500 R10 F600\n")                      # past 2 * 0.00127 mm


def test_tool_events_reach_the_plan_at_their_sample_with_the_tool_at_rest_and_the_dwell_held(tmp_path):
    from orthoglide.config.job import load_job
    from orthoglide.data import shipped
    from orthoglide.plan.planner import plan_job
    (tmp_path / "job.yaml").write_text(
        f"machine: {shipped('machine.yaml')}\nstrategy: fixed\nstart: [0.1, 0.5]\n"
        "gcode:\n  program: |\n    G21 G90\n    S9000 M3\n    G1 X110 Y500 F3000\n    G4 P0.5\n"
        "    G1 X110 Y510\n    M5\n")
    plan = plan_job(load_job(tmp_path / "job.yaml"))
    kinds = [(event.kind, sample) for sample, event in plan.events]
    assert [k for k, _ in kinds] == ["spindle_cw", "dwell", "spindle_stop"]
    assert kinds[0][1] == 0 and kinds[2][1] == len(plan.t) - 1
    dwell = kinds[1][1]
    np.testing.assert_allclose(plan.xy[dwell], (0.11, 0.5), atol=1e-12)
    still = np.all(np.abs(plan.xy - plan.xy[dwell]) < 1e-12, axis=1)
    held = int(np.sum(still[dwell:dwell + 600]))
    assert 500 <= held <= 502                          # 0.5 s of 1 ms cycles at rest, and the arrival


def test_g28_and_g30_go_to_their_stored_positions_through_the_intermediate_point():
    stored = {"G28": (0.0, 0.0), "G30": (300.0, 50.0)}        # mm, machine coordinates
    program, _ = events("G28\nG0 X150 Y500\nG30 X120\nG91 G28 X0 Y0\n", stored=stored)
    ends = [(s.start, s.end) for s in program.segments]
    np.testing.assert_allclose(ends, [((0.1, 0.5), (0.0, 0.0)),          # G28: straight there
                                      ((0.0, 0.0), (0.15, 0.5)),
                                      ((0.15, 0.5), (0.12, 0.5)),        # G30 X120: via X120, then X only
                                      ((0.12, 0.5), (0.3, 0.5)),
                                      ((0.3, 0.5), (0.0, 0.0))], atol=1e-12)   # G91 G28 X0 Y0: from here
    assert {s.feed for s in program.segments} == {0.1}               # rapids
    offset, _ = events("G55 G28 X10 Y10\n", stored=stored, offsets={"G55": (50.0, 0.0)})
    np.testing.assert_allclose([s.end for s in offset.segments], [(0.06, 0.01), (0.0, 0.0)], atol=1e-12)


def test_g28_1_stores_where_the_tool_is_and_z_home_retracts_the_tool():
    program, found = events("G1 X120 Y510 F600\nG28.1\nG1 X140\nG1 Z-1\nG28\n")
    np.testing.assert_allclose(program.segments[-1].end, (0.12, 0.51), atol=1e-12)
    assert found == [(2, "engage", None, 0.0), (3, "retract", None, 0.0)]
    # G91 G28 Z0, as CAM writes it: Z home only, nothing moves in XY, no stored XY needed
    lifted, found = events("G1 Z-1 F300\nG1 X110 F600\nG91 G28 Z0\nG90 G1 X120\n")
    assert len(lifted.segments) == 2 and found == [(0, "engage", None, 0.0), (1, "retract", None, 0.0)]


def test_g28_before_the_start_sets_it():
    program = read_program("G21 G90\nG28\nG1 X110 Y500 F600\n", None, stored={"G28": (100.0, 500.0)})
    np.testing.assert_allclose([program.segments[0].start, program.segments[0].end], [(0.1, 0.5), (0.11, 0.5)])


@pytest.mark.parametrize("text,message", [
    ("G28 G1 X10\n", r"G28 and G1 on one line: both use the axis words$"),
    ("G28.1 X10\n", r"G28.1 stores where the tool is: it takes no axis words$"),
    ("G30\n", r"G30 has no stored position: give it in the job as gcode.g30: \[x, y\]"),
])
def test_g28_g30_mistakes(text, message):
    with pytest.raises(ConfigError, match=message):
        events(text)


def test_a_job_gives_tool_diameters_and_stored_positions(tmp_path):
    from orthoglide.config.job import load_job
    from orthoglide.data import shipped
    (tmp_path / "job.yaml").write_text(
        f"machine: {shipped('machine.yaml')}\nstrategy: fixed\n"
        "gcode:\n  tools: {3: 0.006}\n  g28: [0.1, 0.52]\n  program: |\n    G21 G90\n    G0 X100 Y500\n"
        "    T3 M6\n    G41\n    G1 X120 F600\n    G40\n    G0 X100 Y500\n    G28\n")
    segments = load_job(tmp_path / "job.yaml").path.segments
    np.testing.assert_allclose([segments[0].end, segments[-1].end], [(0.12, 0.503), (0.1, 0.52)], atol=1e-12)
    (tmp_path / "job.yaml").write_text(
        f"machine: {shipped('machine.yaml')}\ngcode:\n  tools: {{x: 0.006}}\n  program: G0 X1 Y1\n")
    with pytest.raises(ConfigError, match=r"gcode.tools.x: a tool number is a whole number >= 0"):
        load_job(tmp_path / "job.yaml")
