"""Cutter radius compensation (G41 / G42 / G40) as LinuxCNC does it: hand-derived contours,
the refusals where the tool would gouge, and a brute-force check that the tool's centre
keeps exactly its radius from the programmed contour, on the programmed side."""

import math

import numpy as np
import pytest

from orthoglide.config.gcode import read_program
from orthoglide.config.yamlfile import ConfigError
from orthoglide.model.path import Arc, Line

TOOLS = {1: 10.0, 2: 3.0}           # mm diameters: tool 1 has a 5 mm radius


def program(text, **options):
    return read_program("G21 G90 G17\n" + text, None, tools=TOOLS, **options)


def shape(segments):
    """Each segment as ('line', start, end) or ('arc', centre, radius, start_angle, sweep), in mm."""
    out = []
    for s in segments:
        if isinstance(s, Line):
            out.append(("line", *(round(v * 1e3, 9) + 0.0 for v in (*s.start, *s.end))))
        else:
            out.append(("arc", *(round(v * 1e3, 9) + 0.0 for v in s.centre), round(s.radius * 1e3, 9),
                        round(s.start_angle, 12), round(s.sweep, 12)))
    return out


def line(x0, y0, x1, y1):
    return ("line", *(round(float(v), 9) + 0.0 for v in (x0, y0, x1, y1)))


def arc(cx, cy, radius, start, sweep):
    return ("arc", *(round(float(v), 9) + 0.0 for v in (cx, cy, radius)), round(start, 12), round(sweep, 12))


# -- hand-derived contours ------------------------------------------------------------------------

def test_square_pocket_with_g41_cuts_its_inside_corners_at_the_offsets_intersections():
    # ccw square 40 x 40, tool on the left (inside), radius 5: the tool's centre runs on the
    # square 5 mm inside; the entry from the middle heads south to (0, -20), ending at (5, -20),
    # cut back to (5, -15) where it meets the bottom edge's offset
    found = program("G0 X0 Y0\nT1 M6\nG41 D1\nG1 X0 Y-20 F600\nX40\nY20\nX0\nY-20\nG40\nG0 X-30 Y0\n").segments
    assert shape(found) == [line(0, 0, 5, -15), line(5, -15, 35, -15), line(35, -15, 35, 15),
                            line(35, 15, 5, 15), line(5, 15, 5, -20), line(5, -20, -30, 0)]


def test_square_outside_with_g42_goes_around_each_corner_on_the_tool_radius():
    found = program("G0 X20 Y-40\nG42 D1\nG1 X20 Y-20 F600\nX40\nY20\nX0\nY-20\nX20\nG40\nG0 X20 Y-40\n").segments
    h = math.pi / 2
    assert shape(found) == [line(20, -40, 25, -25), line(25, -25, 40, -25), arc(40, -20, 5, -h, h),
                            line(45, -20, 45, 20), arc(40, 20, 5, 0, h), line(40, 25, 0, 25),
                            arc(0, 20, 5, h, h), line(-5, 20, -5, -20), arc(0, -20, 5, math.pi, h),
                            line(0, -25, 20, -25), line(20, -25, 20, -40)]
    arcs = [s for s in found if isinstance(s, Arc)]
    assert sum(s.length for s in arcs) == pytest.approx(2 * math.pi * 0.005, rel=1e-12)


def test_circle_inside_and_outside():
    # inside (G41, ccw): the entry along y = 5 meets the tool's circle of 15 mm at x = sqrt(15^2 - 5^2)
    inside = program("G0 X0 Y0\nG41 D1\nG1 X20 Y0 F600\nG3 I-20\nG40\nG1 X0 Y0\n").segments
    x = math.sqrt(15 ** 2 - 5 ** 2)
    start = math.atan2(5, x)
    assert shape(inside) == [line(0, 0, x, 5), arc(0, 0, 15, start, 2 * math.pi - start), line(15, 0, 0, 0)]
    # outside (G42, ccw): the tool's circle of 25 mm
    outside = program("G0 X40 Y0\nG42 D1\nG1 X20 Y0 F600\nG3 I-20\nG40\nG1 X40 Y0\n").segments
    x = math.sqrt(25 ** 2 - 5 ** 2)
    start = math.atan2(5, x)
    assert shape(outside) == [line(40, 0, x, 5), arc(0, 0, 25, start, 2 * math.pi - start), line(25, 0, 40, 0)]


def test_a_straight_entry_ends_tangent_offset_and_the_exit_leaves_from_the_offset_point():
    # the entry heads east to (30, 0) with nothing after it: it ends 5 mm to its left, at (30, 5);
    # G40's next move starts there and goes to the programmed point
    found = program("G0 X0 Y0\nG41 D1\nG0 X30\nG40\nG1 X40 Y0 F600\n").segments
    assert shape(found) == [line(0, 0, 30, 5), line(30, 5, 40, 0)]
    assert found[0].feed == pytest.approx(0.1) and found[1].feed == pytest.approx(0.01)


def test_tool_diameters_come_from_d_the_loaded_tool_or_g41_1_itself_and_a_negative_one_swaps_the_side():
    text = "G0 X0 Y0\n{}\nG1 X30 F600\nY30\nG40\nG0 X0 Y0\n"
    by_d = program(text.format("G41 D1")).segments
    assert shape(program(text.format("T1 M6\nG41")).segments) == shape(by_d)
    assert shape(program(text.format("G41.1 D10")).segments) == shape(by_d)
    assert shape(program(text.format("G42.1 D-10")).segments) == shape(by_d)
    small = program(text.format("G41 D2")).segments           # radius 1.5 mm
    assert shape(small)[0] == line(0, 0, 28.5, 1.5)
    assert shape(program(text.format("G41.1 D0")).segments) == [line(0, 0, 30, 0), line(30, 0, 30, 30),
                                                                 line(30, 30, 0, 0)]


def test_tool_events_stay_at_their_joint_before_the_corner_arc():
    found = program("G0 X20 Y-40\nG42 D1\nG1 X20 Y-20 F600\nX40\nM8\nY20\nG40\nG0 X20 Y-40\n")
    assert [(e.joint, e.kind) for e in found.events] == [(2, "coolant_flood")]
    assert isinstance(found.segments[2], Arc)          # the corner arc comes with the move after the event


# -- where the tool would gouge, and the other refusals ------------------------------------------------

REFUSED = [
    ("inside arc smaller than the tool", "G0 X0 Y0\nG41 D1\nG1 X20 F600\nG3 X20 Y8 J4\n", "G3 X20",
     r"G41 cuts inside an arc of radius 4 mm with a tool of radius 5 mm: the tool does not fit, it would gouge$"),
    ("concave corner the tool cannot reach", "G0 X0 Y0\nG41 D1\nG1 Y-20 F600\nX40\nY-17\nX0\n", "Y-17",
     r"G41: the tool \(radius 5 mm\) cannot reach this inside corner without gouging"),
    ("entry shorter than the radius", "G0 X0 Y0\nG41 D1\nG1 X5 F600\n", "G1 X5",
     r"the entry move after G41 is 5 mm long: it must be longer than the tool's radius, 5 mm$"),
    ("entry an arc", "G0 X0 Y0\nG41 D1\nG3 X20 Y0 I10 F600\n", "G3",
     r"the first move after G41 is the entry move: it must be straight \(G0 or G1\), not an arc$"),
    ("arc after G40", "G0 X0 Y0\nG41 D1\nG1 X20 F600\nG40\nG3 X40 Y0 I10\n", "G3",
     r"the move after G40 leaves the compensated path: it must be straight \(G0 or G1\), not an arc$"),
    ("on twice", "G0 X0 Y0\nG41 D1\nG1 X20 F600\nG42 D1\n", "G42",
     r"G42 with cutter compensation already on \(G41\): turn it off with G40 first$"),
    ("no tool", "G0 X0 Y0\nG41\n", "G41", r"G41 without D and no tool loaded \(T M6\): give D, the tool's number$"),
    ("unknown tool", "G0 X0 Y0\nG42 D7\n", "G42", r"tool 7 has no diameter: give it in the job as gcode.tools: "
                                                  r"\{7: DIAMETER\} \(m\)$"),
    ("fractional D", "G0 X0 Y0\nG41 D1.5\n", "G41", r"D1.5: D is a tool number, a whole number >= 0$"),
    ("G41.1 without D", "G0 X0 Y0\nG41.1\n", "G41.1", r"G41.1 needs D, the tool's diameter$"),
    ("D alone", "G0 X0 Y0\nD1\n", "D1", r"D1: D belongs to G41 / G42 \(the tool\) or G41.1 / G42.1 \(the diameter\)$"),
    ("G28 under compensation", "G0 X0 Y0\nG41 D1\nG1 X20 F600\nG28\n", "G28",
     r"G28 with cutter compensation on \(G41\): turn it off with G40 first$"),
    ("G53 under compensation", "G0 X0 Y0\nG41 D1\nG1 X20 F600\nG53 G1 X30\n", "G53",
     r"G53 with cutter compensation on \(G41\): turn it off with G40 first$"),
]


@pytest.mark.parametrize("name,text,needle,message", REFUSED, ids=[c[0] for c in REFUSED])
def test_refused(name, text, needle, message):
    full = "G21 G90 G17\n" + text
    with pytest.raises(ConfigError) as caught:
        read_program(full, None, tools=TOOLS, file="part.ngc")
    line = [i + 1 for i, row in enumerate(full.splitlines()) if needle in row][-1]
    assert caught.value.line == line and caught.value.key == "gcode"
    assert __import__("re").search(message, caught.value.message), caught.value.message


# -- brute force: the tool's centre at exactly its radius, on its side ------------------------------------

def _distance(points, segment):
    """The exact distance from points (n, 2) to a programmed line or circular arc."""
    if isinstance(segment, Line):
        a, b = np.asarray(segment.start), np.asarray(segment.end)
        along = np.clip((points - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        return np.linalg.norm(points - (a + along[:, None] * (b - a)), axis=1)
    centre = np.asarray(segment.centre)
    angle = np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0])
    turned = ((angle - segment.start_angle) * math.copysign(1, segment.sweep)) % (2 * math.pi)
    on_arc = (turned <= abs(segment.sweep)) | (abs(segment.sweep) >= 2 * math.pi)
    ends = np.minimum(np.linalg.norm(points - np.asarray(segment.start), axis=1),
                      np.linalg.norm(points - np.asarray(segment.end), axis=1))
    return np.where(on_arc, np.abs(np.linalg.norm(points - centre, axis=1) - segment.radius), ends)


def _side(points, segment):
    """+1 where points lie left of the segment (seen along it), -1 right, at their nearest point."""
    if isinstance(segment, Line):
        d = np.subtract(segment.end, segment.start)
        return np.sign(d[0] * (points[:, 1] - segment.start[1]) - d[1] * (points[:, 0] - segment.start[0]))
    outside = np.linalg.norm(points - np.asarray(segment.centre), axis=1) > segment.radius
    return np.where(outside, -1.0, 1.0) * math.copysign(1, segment.sweep)


def assert_at_tool_radius(contour_text, side, radius):
    """Every point of the compensated moves (entry and exit aside), sampled every 20 um, is at
    `radius` from the programmed contour to 1e-12 m, and on `side` of its nearest segment."""
    compensated = program(contour_text).segments[1:-1]
    programmed = read_program("G21 G90 G17\n" + contour_text.replace("G41 D1", "").replace("G42 D1", "")
                              .replace("G41 D2", "").replace("G42 D2", "").replace("G40", ""), None).segments[1:-1]
    points = np.concatenate([s.point(np.linspace(0, s.length, max(3, int(s.length / 2e-5)))) for s in compensated])
    distances = np.stack([_distance(points, s) for s in programmed])
    np.testing.assert_allclose(distances.min(axis=0), radius, rtol=0, atol=1e-12)
    nearest = distances.argmin(axis=0)
    for index, segment in enumerate(programmed):
        mine = nearest == index
        interior = mine & (np.minimum(np.linalg.norm(points - np.asarray(segment.start), axis=1),
                                      np.linalg.norm(points - np.asarray(segment.end), axis=1)) > radius + 1e-9)
        assert np.all(_side(points[interior], segment) == side), index
    return compensated


def _polygon(angles, radii, side):
    """A ccw polygon cut on `side`, entered radially from the centre (inside) or from twice
    its first vertex (outside); it closes and runs on along its first edge to its middle, so
    that the last move ends beside the contour, not in a corner."""
    x, y = np.round(radii * np.cos(angles), 4), np.round(radii * np.sin(angles), 4)
    moves = "".join(f"X{a:.4f} Y{b:.4f}\n" for a, b in zip(x[1:], y[1:]))
    away = (0.0, 0.0) if side > 0 else (2 * x[0], 2 * y[0])
    middle = ((x[0] + x[1]) / 2, (y[0] + y[1]) / 2)
    return (f"G0 X{away[0]:.4f} Y{away[1]:.4f}\n{'G41' if side > 0 else 'G42'} D1\n"
            f"G1 X{x[0]:.4f} Y{y[0]:.4f} F600\n{moves}X{x[0]:.4f} Y{y[0]:.4f}\nX{middle[0]:.5f} Y{middle[1]:.5f}\n"
            f"G40\nG0 X{away[0]:.4f} Y{away[1]:.4f}\n")


@pytest.mark.parametrize("seed", range(6))
def test_random_convex_polygons_inside_and_outside(seed):
    rng = np.random.default_rng(seed)
    angles = np.arange(9) * 2 * math.pi / 9 + rng.uniform(-0.15, 0.15, 9)    # no edge shorter than 20 mm
    radii = rng.uniform(40, 60, 9)
    if not all(_convex(angles, radii)):
        radii[:] = 50.0                       # on one circle a polygon is convex
    # the ccw polygon's inside is the tool's left (G41), its outside the right (G42)
    inside = assert_at_tool_radius(_polygon(angles, radii, +1), +1, 0.005)
    assert not any(isinstance(s, Arc) for s in inside)          # inside corners only: intersections
    outside = assert_at_tool_radius(_polygon(angles, radii, -1), -1, 0.005)
    arcs = [s for s in outside if isinstance(s, Arc)]
    assert len(arcs) == 9 and sum(s.sweep for s in arcs) == pytest.approx(2 * math.pi, abs=1e-9)


def _convex(angles, radii):
    p = np.column_stack([radii * np.cos(angles), radii * np.sin(angles)])
    for i in range(len(p)):
        a, b, c = p[i - 2], p[i - 1], p[i]
        yield (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]) > 0


MIXED_POCKET = """G0 X30 Y20
G41 D1
G1 X30 Y0 F600
X40
G2 X50 Y0 R8
G1 X52
G3 X60 Y8 R8
G1 Y16
G2 X60 Y24 I6 J4
G2 X60 Y32 I6 J4
G3 X52 Y40 I-8
G1 X40
G3 X20 Y40 I-10
G1 X8
G3 X0 Y32 J-8
G1 Y8
G3 X8 Y0 I8
G1 X30
G40
G0 X30 Y20
"""


def test_a_pocket_of_lines_fillets_bumps_and_notches_keeps_the_tool_radius_everywhere():
    # fillets (tangent, the tool inside), a bump into the pocket (line-arc and arc-line inside
    # corners), two bumps meeting (an arc-arc inside corner), a notch out of it (outside corners)
    compensated = assert_at_tool_radius(MIXED_POCKET, +1, 0.005)
    joins = {s.centre for s in compensated if isinstance(s, Arc) and abs(s.radius - 0.005) < 1e-15}
    assert joins == {(0.04, 0.04), (0.02, 0.04), (0.03, 0.04)}     # the notch's corners, and the notch itself


def test_spiral_arcs_are_offset_radially():
    # an arc whose end is 0.0282 mm off its circle (LinuxCNC's tolerance) keeps its radius change
    found = program("G0 X0 Y-10\nG41 D1\nG1 X0 Y0 F600\nG2 X40.0282 Y0 I20\nG40\nG0 X20 Y-10\n").segments
    spiral = found[1]
    assert isinstance(spiral, Arc) and spiral.radius == pytest.approx(0.025, abs=1e-12)     # the tool outside
    assert spiral.radius_change == pytest.approx(0.0282e-3, rel=1e-9)
    # its start tangent leans 0.0282 / (20 pi) rad off the entry's: an inside corner, cut where they meet
    np.testing.assert_allclose(found[0].end, spiral.start, atol=1e-12)
    assert found[0].end[0] == pytest.approx(-0.005, abs=1e-12)
