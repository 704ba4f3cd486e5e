"""G-code jobs: exact segments from programs, and every refused word as one line FILE:LINE: gcode: what."""

import math
import re

import numpy as np
import pytest

from orthoglide.cli.main import main
from orthoglide.config.yamlfile import ConfigError
from orthoglide.config.gcode import read_gcode
from orthoglide.config.job import load_job
from orthoglide.model.path import Arc, Line

from conftest import CONFIG

HEAD = "machine: machine.yaml\nstrategy: optimal\n"
PREAMBLE = "G21 G90\nG0 X100 Y500\n"          # mm, absolute; the first G0 sets the start (0.1, 0.5)
SHIPPED_JOB = CONFIG / "jobs" / "gcode-slot.yaml"


def line_of(text: str, needle: str) -> int:
    hits = [i + 1 for i, line in enumerate(text.splitlines()) if needle in line]
    assert len(hits) == 1, (needle, hits)
    return hits[0]


def check_error(capsys, path, file, line, key, message):
    """`orthoglide plan path` exits 2 with exactly `error: FILE:LINE: key: message...`."""
    code = main(["plan", str(path)])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    pattern = f"^error: {re.escape(str(file))}:{line}: {re.escape(key)}: {message}"
    assert re.search(pattern, lines[0]), (pattern, lines[0])
    assert "Traceback" not in err


def assert_line(segment, start, end, feed):
    assert isinstance(segment, Line), segment
    assert segment.start == pytest.approx(start, abs=1e-12)
    assert segment.end == pytest.approx(end, abs=1e-12)
    assert segment.feed == pytest.approx(feed, rel=1e-12)


def assert_arc(segment, centre, radius, start_angle, sweep, feed):
    assert isinstance(segment, Arc), segment
    assert segment.centre == pytest.approx(centre, abs=1e-12)
    assert segment.radius == pytest.approx(radius, abs=1e-12)
    assert segment.start_angle == pytest.approx(start_angle, abs=1e-12)
    assert segment.sweep == pytest.approx(sweep, abs=1e-12)
    assert segment.feed == pytest.approx(feed, rel=1e-12)


# -- what a program becomes ---------------------------------------------------------------------

def test_mm_program_gives_lines_in_metres_with_feeds_in_metres_per_second():
    segments = read_gcode(PREAMBLE + "G1 X200 F6000\nY600\nG0 X100\n", None, rapid_feed=0.25)
    assert len(segments) == 3                  # the first G0 only sets the start
    assert_line(segments[0], (0.1, 0.5), (0.2, 0.5), 0.1)           # F6000 mm/min = 0.1 m/s
    assert_line(segments[1], (0.2, 0.5), (0.2, 0.6), 0.1)           # Y alone: still G1, still F6000
    assert_line(segments[2], (0.2, 0.6), (0.1, 0.6), 0.25)          # G0 at the rapid feed


def test_mm_coordinates_are_the_programs_own_decimals():
    segments = read_gcode("G0 X100 Y530\nG1 X200 Y570 F6000\nG3 X200 Y530 J-20\n", None)
    assert segments[0].start == (0.1, 0.53) and segments[0].end == (0.2, 0.57)
    assert segments[1].centre == (0.2, 0.55) and segments[1].radius == 0.02


def test_inch_program_scales_positions_and_feeds():
    segments = read_gcode("G20 G90\nG0 X1 Y20\nG1 X3 F30\n", None)
    assert_line(segments[0], (0.0254, 0.508), (0.0762, 0.508), 30 * 0.0254 / 60)


def test_incremental_moves_add_to_the_position_from_the_job_start():
    segments = read_gcode("G91 G1 X10 F600\nY10\nX-10 Y-10\n", (0.1, 0.5))
    assert_line(segments[0], (0.1, 0.5), (0.11, 0.5), 0.01)
    assert_line(segments[1], (0.11, 0.5), (0.11, 0.51), 0.01)
    assert_line(segments[2], (0.11, 0.51), (0.1, 0.5), 0.01)


def test_units_and_distance_modes_switch_mid_program_and_a_feed_keeps_its_speed():
    segments = read_gcode("G21 G90 G0 X0 Y400\nG1 X10 F600\nG20 G91 X1\nG21 G90 Y410\n", None)
    assert_line(segments[0], (0.0, 0.4), (0.01, 0.4), 0.01)
    assert_line(segments[1], (0.01, 0.4), (0.0354, 0.4), 0.01)      # 1 inch more; F600 mm/min still
    assert_line(segments[2], (0.0354, 0.4), (0.0354, 0.41), 0.01)


def test_feed_converts_from_units_per_minute_and_stays_in_force():
    segments = read_gcode(PREAMBLE + "G1 X110 F3000\nG1 X120\nF600 X130\nG0 X140\nG1 X150\n", None,
                          rapid_feed=0.3)
    assert [s.feed for s in segments] == pytest.approx([0.05, 0.05, 0.01, 0.3, 0.01], rel=1e-12)


def test_arcs_both_ways_have_exact_centre_radius_and_sweep():
    program = PREAMBLE + ("G3 X90 Y510 I-10 F1200\n"     # quarter, counter-clockwise about (90, 500)
                          "G2 X100 Y500 J-10\n"          # back, clockwise, same centre
                          "G2 X100 Y500 I-10\n"          # end = start: a full circle, clockwise
                          "G3 X80 Y500 I-10\n"           # half, counter-clockwise
                          "X100 Y500 I10\n")             # modal G3: the other half
    segments = read_gcode(program, None)
    pi = math.pi
    assert_arc(segments[0], (0.09, 0.5), 0.01, 0.0, pi / 2, 0.02)
    assert_arc(segments[1], (0.09, 0.5), 0.01, pi / 2, -pi / 2, 0.02)
    assert_arc(segments[2], (0.09, 0.5), 0.01, 0.0, -2 * pi, 0.02)
    assert_arc(segments[3], (0.09, 0.5), 0.01, 0.0, pi, 0.02)
    assert_arc(segments[4], (0.09, 0.5), 0.01, pi, pi, 0.02)
    for before, after in zip(segments, segments[1:]):
        assert after.start == pytest.approx(before.end, abs=1e-12)


def test_radius_form_takes_the_short_arc_for_positive_r_and_the_long_one_for_negative():
    pi = math.pi
    short_cw, long_cw, short_ccw = (read_gcode(PREAMBLE + f"{g} X110 Y510 {r} F600\n", None)[0]
                                    for g, r in (("G2", "R10"), ("G2", "R-10"), ("G3", "R10")))
    assert_arc(short_cw, (0.11, 0.5), 0.01, pi, -pi / 2, 0.01)
    assert_arc(long_cw, (0.1, 0.51), 0.01, -pi / 2, -3 * pi / 2, 0.01)
    assert_arc(short_ccw, (0.1, 0.51), 0.01, -pi / 2, pi / 2, 0.01)
    for arc in (short_cw, long_cw, short_ccw):
        assert arc.end == pytest.approx((0.11, 0.51), abs=1e-12)


def test_an_arc_end_within_a_micrometre_of_its_circle_is_accepted():
    arc = read_gcode(PREAMBLE + "G3 X120.0005 Y500 I10 F600\n", None)[0]
    assert arc.radius == pytest.approx(0.01) and arc.sweep == pytest.approx(math.pi)


def test_comments_line_numbers_percent_lines_and_case_are_ignored():
    program = ("%\n(a slot)\n\nN10 g21 g90 ; metric\nN20 G0 X 100 Y 500 (to the start)\n"
               "n30g1x110f600\n  \n%\n")
    assert read_gcode(program, None) == read_gcode(PREAMBLE + "G1 X110 F600\n", None)


def test_m30_ends_the_program_and_nothing_after_it_is_read():
    segments = read_gcode(PREAMBLE + "G1 X110 F600 M30\nG1 Z-5 M3 (not read\n", None)
    assert len(segments) == 1


def test_a_job_start_makes_the_first_g0_a_segment():
    segments = read_gcode("G0 X110 Y500\nG1 X120 F600\n", (0.1, 0.5), rapid_feed=0.2)
    assert_line(segments[0], (0.1, 0.5), (0.11, 0.5), 0.2)
    assert_line(segments[1], (0.11, 0.5), (0.12, 0.5), 0.01)


def test_a_move_to_where_the_tool_already_is_is_skipped():
    segments = read_gcode("G0 X100 Y500\nG1 X110 F600\nG1 X110\n", (0.1, 0.5))
    assert len(segments) == 1
    assert_line(segments[0], (0.1, 0.5), (0.11, 0.5), 0.01)


def test_inline_and_file_programs_give_the_same_path(job_files):
    program = PREAMBLE + "G1 X200 F6000\nG3 X200 Y540 J20\n"
    inline = job_files(HEAD + "gcode:\n  rapid_feed: 0.2\n  program: |\n"
                       + "".join(f"    {line}\n" for line in program.splitlines()), name="inline.yaml")
    (inline.parent / "slot.ngc").write_text(program)
    from_file = job_files(HEAD + "gcode: {file: slot.ngc, rapid_feed: 0.2}\n", name="file.yaml")
    segments = load_job(inline).path.segments
    assert segments == load_job(from_file).path.segments
    assert_line(segments[0], (0.1, 0.5), (0.2, 0.5), 0.1)
    assert_arc(segments[1], (0.2, 0.52), 0.02, -math.pi / 2, math.pi, 0.1)


def test_the_shipped_example_plans_inside_its_area(capsys):
    job = load_job(SHIPPED_JOB)
    points = job.path.point(np.linspace(0.0, job.path.length, 5001))
    assert np.all((points[:, 0] >= 0.0) & (points[:, 0] <= 0.3)), points[:, 0].min()
    assert np.all((points[:, 1] >= 0.4) & (points[:, 1] <= 0.7)), points[:, 1].min()
    assert job.path.segments[0].start == (0.1, 0.53)
    assert {type(s) for s in job.path.segments} == {Line, Arc}
    assert {math.copysign(1, s.sweep) for s in job.path.segments if isinstance(s, Arc)} == {-1, 1}
    assert main(["plan", str(SHIPPED_JOB)]) == 0
    out, err = capsys.readouterr()
    assert err == "" and "limits touched: none" in out


# -- where errors point -------------------------------------------------------------------------

BAD_LINE = "G1 X110 G81 F600"
INLINE_LAYOUTS = [
    ("literal block", "  program: |\n    G21 G90\n    G0 X100 Y500\n    " + BAD_LINE + "\n"),
    ("strip chomping and a comment", "  program: |-   # the slot\n    G21 G90\n    G0 X100 Y500\n"
                                     "    " + BAD_LINE + "\n"),
    ("leading blank line", "  program: |\n\n    G21 G90\n\n    G0 X100 Y500\n    " + BAD_LINE + "\n"),
    ("indicator on its own line", "  program:\n    |\n      G21\n      G0 X100 Y500\n      "
                                  + BAD_LINE + "\n"),
    ("indentation indicator", "  program: |2\n      G21 (indented more than the block)\n"
                              "    G0 X100 Y500\n    " + BAD_LINE + "\n"),
    ("after another key", "  program: |\n    G0 X100 Y500\n    " + BAD_LINE + "\n  rapid_feed: 0.2\n"),
    ("one line", "  program: 'G0 X100 Y500 " + BAD_LINE + "'\n"),
]


@pytest.mark.parametrize("name,body", INLINE_LAYOUTS, ids=[c[0] for c in INLINE_LAYOUTS])
def test_inline_program_errors_name_their_line_in_the_job_file(capsys, job_files, name, body):
    text = "# a G-code job\n" + HEAD + "gcode:\n" + body
    path = job_files(text)
    check_error(capsys, path, path, line_of(text, BAD_LINE), "gcode", r"unsupported word G81 \(canned cycles \(drilling\) are not done here\)")


def test_file_program_errors_name_their_line_in_the_gcode_file(capsys, job_files):
    program = "%\n(slot)\nG21 G90\nG0 X100 Y500\n\nG1 X110 F600\n" + BAD_LINE + "\nM30\n%\n"
    path = job_files(HEAD + "gcode:\n  file: slot.ngc\n")
    (path.parent / "slot.ngc").write_text(program)
    check_error(capsys, path, path.parent / "slot.ngc", 7, "gcode", r"unsupported word G81 \(canned cycles \(drilling\) are not done here\)")


def test_file_program_with_crlf_line_ends_names_the_same_lines(capsys, job_files):
    path = job_files(HEAD + "gcode: {file: slot.ngc}\n")
    (path.parent / "slot.ngc").write_bytes(b"G21\r\nG0 X100 Y500\r\n" + BAD_LINE.encode() + b"\r\n")
    check_error(capsys, path, path.parent / "slot.ngc", 3, "gcode", r"unsupported word G81")


def test_read_gcode_reports_lines_from_first_line():
    with pytest.raises(ConfigError) as caught:
        read_gcode(PREAMBLE + "G1 X110 A1 F600\n", None, file="prog.ngc", first_line=40)
    assert str(caught.value) == "prog.ngc:42: gcode: unsupported word A1 (rotary axis)"


# -- every refused program: exit 2, one line, the G-code file's line ---------------------------------

# (name, program, needle for the bad line, message regex); the preamble sets mm, G90 and the start
PROGRAM_CASES = [
    ("another plane", PREAMBLE + "G18\n", "G18", r"unsupported word G18 \(only the XY plane, G17: this machine moves in XY\)$"),
    ("other plane's arc", PREAMBLE + "G19 G2 Y10 Z5 J5 F600\n", "G19", r"unsupported word G19 \(only the XY plane"),
    ("dwell without P", PREAMBLE + "G4\n", "G4", r"G4 needs its dwell P in seconds, 0..28800$"),
    ("negative dwell", PREAMBLE + "G4 P-1\n", "G4", r"G4 needs its dwell P in seconds"),
    ("cutter compensation without the tool", PREAMBLE + "G41 D1\n", "G41",
     r"tool 1 has no diameter: give it in the job as gcode.tools: \{1: DIAMETER\} \(m\)$"),
    ("G28 not stored", PREAMBLE + "G28\n", "G28", r"G28 has no stored position: give it in the job as gcode.g28: "
                                                   r"\[x, y\] \(m, machine coordinates, as G53 moves\), or store one with G28.1$"),
    ("canned cycle", PREAMBLE + "G81 X1 Y1 Z-1 R1\n", "G81", r"unsupported word G81 \(canned cycles \(drilling\)"),
    ("G10", PREAMBLE + "G10 L2 P1 X0\n", "G10", r"unsupported word G10 \(offsets set from the program: give work "
                                                 r"offsets in the job \(gcode.work_offsets\)\)$"),
    ("unknown M code", PREAMBLE + "M99\n", "M99", r"unsupported word M99 \(an unknown M code\)$"),
    ("P on a line move", PREAMBLE + "G1 X110 P5 F600\n", "P5", r"P5: P belongs to G4 \(seconds\), G64"),
    ("Q without G64", PREAMBLE + "G1 X110 Q5 F600\n", "Q5", r"Q5: Q belongs to G64 \(merge tolerance\)$"),
    ("G64 Q without P", PREAMBLE + "G64 Q0.01\n", "G64", r"G64 Q0.01 needs its P \(the blend tolerance\) too$"),
    ("D without compensation", PREAMBLE + "D1\n", "D1", r"D1: D belongs to G41 / G42 \(the tool\)"),
    ("work offset not given", PREAMBLE + "G55\n", "G55", r"G55 has no work offset: give it in the job as "
                                                         r"gcode.work_offsets.G55: \[x, y\] \(m\)$"),
    ("G53 incremental", PREAMBLE + "G91 G53 G0 X1\n", "G53", r"G53 moves in machine coordinates with G0 or G1 and G90 only$"),
    ("fractional tool", PREAMBLE + "T1.5\n", "T1.5", r"T1.5: a tool number is a whole number >= 0$"),
    ("arc turns", PREAMBLE + "G3 X120 Y500 I10 P0 F600\n", "P0", r"G3 P0: P is the number of turns, a whole number 1..100$"),
    ("decimal G code", PREAMBLE + "G90.1\n", "G90.1", r"unsupported word G90.1 \(I J are always incremental\)$"),
    ("inverse-time feed", "G93\n" + PREAMBLE, "G93", r"unsupported word G93 \(inverse-time feed"),
    ("program number", "O1000\n" + PREAMBLE, "O1000", r"unsupported word O1000 \(subroutines and control flow"),
    ("parameter", PREAMBLE + "#1 = 5\n", "#1", r"cannot read '#1=5': parameters \(#\) and expressions \(\[ \]\) are not read"),
    ("expression", PREAMBLE + "G1 X[1+2] F600\n", "X[", r"cannot read 'X\[1\+2\]F600': parameters \(#\) and expressions"),
    ("malformed number", PREAMBLE + "G1 X1.2.3 F600\n", "X1.2.3", r"cannot read '\.3F600'"),
    ("letter without number", PREAMBLE + "G1 X F600\n", "G1 X F", r"word X has no number$"),
    ("unclosed comment", PREAMBLE + "G1 X110 F600 (slot\n", "(slot", r"comment '\(' is not closed on its line$"),
    ("arc without centre", PREAMBLE + "G2 X120 Y500 F600\n", "G2 X120",
     r"G2 needs its centre: the offset I and/or J, or the radius R$"),
    ("arc end off its circle", PREAMBLE + "G2 X120 Y510 I10 F600\n", "G2 X120",
     r"G2 end is 14\.1421 mm from the centre but the start is 10 mm from it: 4\.142 mm apart, more than "
     r"LinuxCNC's 0\.02828 mm \(or 0\.1 % of the radius\)$"),
    ("arc end just past LinuxCNC's tolerance", PREAMBLE + "G3 X120.0284 Y500 I10 F600\n", "G3",
     r"G3 end is 10\.0284 mm from the centre but the start is 10 mm from it"),
    ("arc centre at its start", PREAMBLE + "G3 X120 Y500 I0 J0 F600\n", "G3",
     r"G3's centre is its start or end point: an arc needs a radius$"),
    ("arc without end point", PREAMBLE + "G2 F600\n", "G2 F600", r"G2 needs its end point X and/or Y, or I and J"),
    ("R arc without end point", PREAMBLE + "G2 R10 F600\n", "G2 R10", r"G2 R10 needs its end point X and/or Y"),
    ("radius too small", PREAMBLE + "G2 X140 Y500 R10 F600\n", "R10",
     r"R10 is too small to reach the end point, 40 mm away$"),
    ("radius full circle", PREAMBLE + "G2 X100 Y500 R10 F600\n", "R10",
     r"G2 R10 ends where it starts: a full circle needs I and J$"),
    ("radius and centre", PREAMBLE + "G2 X120 Y500 I10 R10 F600\n", "R10",
     r"G2 with both R and I/J: give the centre one way$"),
    ("centre offset on a line move", PREAMBLE + "G1 X110 I5 F600\n", "I5",
     r"I5 belongs to an arc, but the motion mode is G1$"),
    ("line without feed", PREAMBLE + "G1 X110\n", "G1", r"G1 with no feed: give F \(mm per minute\) on this line"),
    ("arc without feed", PREAMBLE + "G3 X120 Y500 I10\n", "G3", r"G3 with no feed"),
    ("zero feed", PREAMBLE + "G1 X110 F0\n", "F0", r"F0: the feed must be > 0 \(mm per minute\)$"),
    ("two motion codes", PREAMBLE + "G0 G1 X110 F600\n", "G0 G1", r"G0 and G1 on one line: both set the motion mode$"),
    ("two unit codes", PREAMBLE + "G20 G21\n", "G20 G21", r"G20 and G21 on one line: both set the units$"),
    ("a word twice", PREAMBLE + "G1 X110 X120 F600\n", "X120", r"X110 and X120 on one line: X may be given once$"),
    ("axes without motion mode", "G21\nX100 Y500\n", "X100", r"X100 with no motion mode in force"),
    ("first move a G1 with no start", "G21 G90\nG1 X100 Y500 F600\n", "G1",
     r"G1 is the first move, but the path has no start: begin with G0 to the start point, or give the job a start$"),
    ("first G0 incremental with no start", "G91\nG0 X10 Y10\n", "G0",
     r"the first G0 is incremental \(G91\), but the path has no start"),
    ("first G0 without Y", "G0 X100\n", "G0", r"the first G0 sets the path's start point, so it needs both X and Y; "
                                              r"Y is missing$"),
    ("no motion at all", "%\n(nothing here)\nG21 G90\n", "G21", r"the program makes no move"),
    ("only the start", "G21 G90\nG0 X100 Y500\nM30\n", "M30", r"the program makes no move"),
]


@pytest.mark.parametrize("name,program,needle,message", PROGRAM_CASES, ids=[c[0] for c in PROGRAM_CASES])
def test_program_mistake(capsys, job_files, name, program, needle, message):
    path = job_files(HEAD + "gcode: {file: bad.ngc}\n")
    (path.parent / "bad.ngc").write_text(program)
    check_error(capsys, path, path.parent / "bad.ngc", line_of(program, needle), "gcode", message)


# -- mistakes in the gcode: section itself: the job file's line, the key's path -------------------------

SECTION_CASES = [
    ("file missing", "gcode:\n  file: nowhere.ngc\n", "file:", "gcode.file", r"file not found: .*nowhere\.ngc$"),
    ("file a directory", "gcode:\n  file: .\n", "file:", "gcode.file", r"is a directory, not a file: "),
    ("file not a string", "gcode:\n  file: 12\n", "file:", "gcode.file", r"must be a string, got a number"),
    ("file and program", "gcode:\n  file: slot.ngc\n  program: G0 X1 Y1\n", "program:", "gcode.program",
     r"give either file or program, not both$"),
    ("neither file nor program", "gcode:\n  rapid_feed: 0.2\n", "gcode:", "gcode",
     r"give the program as 'file: NAME' or inline as 'program: \|'$"),
    ("rapid feed negative", "gcode:\n  file: slot.ngc\n  rapid_feed: -1\n", "rapid_feed", "gcode.rapid_feed",
     r"must be > 0 m/s, got -1$"),
    ("unknown key", "gcode:\n  file: slot.ngc\n  fede: 3\n", "fede", "gcode.fede", r"unknown key"),
    ("folded program", "gcode:\n  program: >\n    G0 X100 Y500\n    G1 X110 F600\n", "program:", "gcode.program",
     r"must be a literal block \('program: \|'"),
    ("empty inline program", "gcode:\n  program: ''\n", "program:", "gcode", r"the program makes no move"),
]


@pytest.mark.parametrize("name,body,needle,key,message", SECTION_CASES, ids=[c[0] for c in SECTION_CASES])
def test_section_mistake(capsys, job_files, name, body, needle, key, message):
    text = HEAD + body
    path = job_files(text)
    (path.parent / "slot.ngc").write_text(PREAMBLE + "G1 X110 F600\n")
    check_error(capsys, path, path, line_of(text, needle), key, message)
