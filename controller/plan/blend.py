"""Look-ahead geometry: the path the tool really follows, within the program's tolerances.

CAM output is mostly short lines: every vertex a corner, many nearly collinear. Taken
literally, each corner is an exact stop and the feed is never reached. LinuxCNC's
G64 P Q and grbl's junction deviation pass them; so does this, in two steps, each
linear in the number of segments:

1. Merge (G64 Q): a run of lines of one feed whose inner vertices all lie within Q of
   one straight line from the run's first point to its last becomes that line (the
   cone of directions from the first point that pass within Q of every vertex so far is
   kept as it goes, Zhao and Saalfeld's sleeve, so a run of n lines costs n steps).
2. Blend (G64 P): at a corner between two lines, the arc tangent to both whose nearest
   point to the corner is P away (grbl's junction-deviation circle, LinuxCNC's arc
   blends), using at most half of either line, so that neighbouring blends never
   overlap. Its radius r bounds the speed there, v^2 / r <= a and v^3 / r^2 <= j
   (`orthoglide.plan.timelaw.segment_caps`), which is grbl's junction speed.

The tool's distance from the programmed path is then at most the merge's deviation
plus the blend's; the merge may take at most half of P (Q is clamped to P / 2; LinuxCNC's
Q defaults to P, which would leave nothing to blend with) and the blend gets what the
merge left, so the whole stays within P, and each blend is checked against it where it
is built.
Corners touching an arc, corners sharper than a blend of `MIN_BLEND_RADIUS` allows,
a P of 0 (G61, G61.1) and every tool event are exact stops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from orthoglide.model.path import Arc, Blend, Line, Path, Segment, ToolEvent

MIN_BLEND_RADIUS = 1e-6          # m: a corner that needs a tighter blend is an exact stop
SMOOTH_TURN = 1e-9               # rad: a tangent break below this is no corner


@dataclass(frozen=True)
class BlendedPath:
    """The path to follow, where it stops and holds, and how far it strays from the programme."""

    path: Path
    stops: frozenset[int]                       # joints of `path` where the tool is at rest, ends included
    holds: dict[int, float]                     # joint -> seconds standing still there
    events: tuple[tuple[int, ToolEvent], ...]   # (joint of `path`, the event)
    deviation: float                            # m, largest distance from the programmed path (bound)
    blend_deviation: float                      # m, largest of the blends alone, as built
    merged: int                                 # programmed lines merged away
    blends: int                                 # corners blended
    exact_stops: int                            # corners kept as exact stops


def blend_path(path: Path, default: Blend) -> BlendedPath:
    """The path the tool follows for `path`, with `default` where a segment gives no `blend`."""
    event_joints = {event.joint for event in path.events}
    segments, origin, merge_deviation = _merge(path.segments, default, event_joints)
    out: list[Segment] = []
    joint_of = {}                          # joint of the merged path -> joint of the output
    stops: set[int] = set()
    trims = [[0.0, 0.0] for _ in segments]   # how much each line gives up at its start and end
    arcs: dict[int, Arc] = {}
    blend_deviation, blends, exact = 0.0, 0, 0
    turns = Path(tuple(segments)).turns() if len(segments) > 1 else np.zeros(0)
    for k in range(1, len(segments)):
        turn = float(turns[k - 1])
        if abs(turn) <= SMOOTH_TURN:
            continue
        before, after = segments[k - 1], segments[k]
        tolerance = _blend_of(before, default).tolerance - max(merge_deviation[k - 1], merge_deviation[k])
        arc = None
        if (isinstance(before, Line) and isinstance(after, Line) and tolerance > 0.0
                and origin[k] not in event_joints):
            arc, deviation = _corner_arc(before, after, turn, tolerance)
            if arc is not None:
                if not deviation <= tolerance * (1 + 1e-9) + 1e-15:
                    raise AssertionError(f"blend at {before.end} strays {deviation:g} m, more than {tolerance:g} m")
                blend_deviation = max(blend_deviation, deviation + max(merge_deviation[k - 1], merge_deviation[k]))
                trim = math.dist(arc.start, before.end)
                trims[k - 1][1], trims[k][0] = trim, trim
                arcs[k] = arc
                blends += 1
        if arc is None:
            exact += 1
    for k, segment in enumerate(segments):
        if k in arcs:
            out.append(arcs[k])
        else:
            joint_of[k] = len(out)
            if k and abs(float(turns[k - 1])) > SMOOTH_TURN:
                stops.add(len(out))
        out.extend(_trimmed(segment, *trims[k]))
    joint_of[len(segments)] = len(out)
    stops |= {0, len(out)}
    merged_joint = {j: i for i, j in enumerate(origin)}
    events, holds = [], {}
    for event in path.events:
        joint = joint_of[merged_joint[event.joint]]
        events.append((joint, event))
        stops.add(joint)
        holds[joint] = holds.get(joint, 0.0) + event.hold
    deviation = max([blend_deviation, *merge_deviation]) if segments else 0.0
    return BlendedPath(Path(tuple(out)), frozenset(stops), holds, tuple(events), deviation, blend_deviation,
                       len(path.segments) - len(segments), blends, exact)


def _blend_of(segment: Segment, default: Blend) -> Blend:
    blend = segment.blend or default
    return Blend(blend.tolerance, min(blend.merge, blend.tolerance / 2))


def _merge(segments: tuple[Segment, ...], default: Blend,
           event_joints: set[int]) -> tuple[list[Segment], list[int], list[float]]:
    """Runs of nearly collinear lines as single lines: the merged segments, the programmed
    joint each merged joint is (origin, len + 1), and each merged segment's deviation."""
    out: list[Segment] = []
    origin = [0]
    deviation: list[float] = []
    i, count = 0, len(segments)
    while i < count:
        first = segments[i]
        end = i + 1
        if isinstance(first, Line) and _blend_of(first, default).merge > 0.0:
            end = _run_end(segments, i, default, event_joints)
        if end - i > 1:
            last = segments[end - 1]
            line = Line(first.start, last.end, first.feed, last.blend)
            out.append(line)
            deviation.append(_run_deviation(segments[i:end - 1], line))
        else:
            out.append(first)
            deviation.append(0.0)
        origin.append(end)
        i = end
    return out, origin, deviation


def _run_end(segments: tuple[Segment, ...], i: int, default: Blend, event_joints: set[int]) -> int:
    """One past the last line of the mergeable run that starts at segment i."""
    first = segments[i]
    p0 = np.asarray(first.start)
    axis = np.subtract(first.end, first.start) / first.length
    low, high = -math.pi / 2, math.pi / 2      # the cone of directions, relative to the first line
    q = _blend_of(first, default).merge
    end = i + 1
    while end < len(segments):
        line = segments[end]
        if (not isinstance(line, Line) or line.feed != first.feed or end in event_joints
                or _blend_of(line, default).merge <= 0.0):
            break
        q = min(q, _blend_of(segments[end - 1], default).merge)
        # the vertex between segments end - 1 and end narrows the cone
        vertex = np.subtract(segments[end - 1].end, p0)
        distance = math.hypot(*vertex)
        if distance > q:
            angle = math.atan2(axis[0] * vertex[1] - axis[1] * vertex[0], float(axis @ vertex))
            half = math.asin(q / distance)
            low, high = max(low, angle - half), min(high, angle + half)
        target = np.subtract(line.end, p0)
        angle = math.atan2(axis[0] * target[1] - axis[1] * target[0], float(axis @ target))
        direction = np.subtract(line.end, line.start) / line.length
        chord = target / max(math.hypot(*target), 1e-300)
        if not (low <= angle <= high and float(direction @ chord) > 0.0):
            break
        end += 1
    return end


def _run_deviation(lines: tuple[Segment, ...], merged: Line) -> float:
    """The largest distance of the run's inner vertices from the merged line (0 for none)."""
    if not lines:
        return 0.0
    vertices = np.array([line.end for line in lines]) - np.asarray(merged.start)
    along = np.subtract(merged.end, merged.start) / merged.length
    return float(np.max(np.abs(vertices[:, 0] * along[1] - vertices[:, 1] * along[0])))


def _corner_arc(before: Line, after: Line, turn: float, tolerance: float) -> tuple[Arc | None, float]:
    """The blend arc at the corner before.end == after.start, and its distance from the corner."""
    half = abs(turn) / 2
    # the circle tangent to both lines whose nearest point is `tolerance` from the corner:
    # |corner - centre| - r = r (1 / cos(half) - 1) = tolerance, written without cancellation
    radius = tolerance * math.cos(half) / (2.0 * math.sin(half / 2) ** 2)
    reach = min(before.length, after.length) / 2
    if radius * math.tan(half) > reach:
        radius = reach / math.tan(half)
    if radius < MIN_BLEND_RADIUS:
        return None, 0.0
    trim = radius * math.tan(half)
    u_in = np.subtract(before.end, before.start) / before.length
    corner = np.asarray(before.end)
    start = corner - trim * u_in
    sign = math.copysign(1.0, turn)
    normal = sign * np.array([-u_in[1], u_in[0]])
    centre = start + radius * normal
    start_angle = math.atan2(start[1] - centre[1], start[0] - centre[0])
    arc = Arc((float(centre[0]), float(centre[1])), radius, start_angle, turn, min(before.feed, after.feed))
    return arc, math.dist(corner, centre) - radius


def _trimmed(segment: Segment, at_start: float, at_end: float) -> list[Segment]:
    """The segment without its ends given to blends (a line used up entirely is dropped)."""
    if not (at_start or at_end):
        return [segment]
    direction = np.subtract(segment.end, segment.start) / segment.length
    if segment.length - at_start - at_end <= 1e-12:
        return []
    start = np.asarray(segment.start) + at_start * direction
    end = np.asarray(segment.end) - at_end * direction
    return [Line((float(start[0]), float(start[1])), (float(end[0]), float(end[1])), segment.feed, segment.blend)]
