"""What a run did, from its run log: the figures and one self-contained HTML page.

`read_run` reads the run log as `orthoglide.servo.runlog` writes it (feedback.csv by its
header's names, setpoints.csv, summary.json, events.log), also of a run that stopped on
a fault or was killed: a missing summary, a feedback file cut mid-line, a setpoints file
never written are each named in `RunRecord.notes` (and on the page) and the rest is
still shown. bus.log is not read: feedback.csv holds what was sent and what came back.

`analyse` turns the log into what the figures draw: per axis, the commanded target and
the actual position (counts decoded by the machine's scaling) and the following error
against its limit; the cycle lateness, late against the run's threshold, and the grid
cycles missed; the tool on the table, as commanded and as the actual positions give it
by forward kinematics in the plan's assembly mode (the one that reproduces the commanded
joints), with kappa of the commanded poses; and where the run faulted or stopped.

`write_report` draws them with matplotlib, the optional `plot` extra, as PNG files and
embeds the same PNGs (base64) in report.html, which loads nothing from anywhere.
"""

from __future__ import annotations

import base64
import html
import json
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orthoglide.config.machine import Machine
from orthoglide.drivers import cia402
from orthoglide.model import kinematics as kin
from orthoglide.run.run import LATE_THRESHOLD
from orthoglide.servo.state import COLUMNS
from orthoglide.stream.validate import decode

FIGURES = ("positions.png", "timing.png", "toolpath.png")
SETPOINT_COLUMNS = ("t", "rho1", "rho2", "rho3", "counts1", "counts2", "counts3")
DRAWN_POINTS = 3000          # per series: longer ones are drawn by their buckets' extremes
EVENTS_SHOWN = 200           # warnings and errors of events.log on the page


@dataclass
class RunRecord:
    """The run log as found: what could be read, and `notes` on what could not."""

    directory: Path
    summary: dict | None
    feedback: dict[str, np.ndarray]       # column name -> values, complete rows only
    setpoints: dict[str, np.ndarray] | None
    events: list[str]                     # events.log lines at WARNING and above
    notes: list[str]

    @property
    def cycles(self) -> int:
        return len(self.feedback["grid_cycle"]) if self.feedback else 0


def _read_csv(path: Path, notes: list[str]) -> dict[str, np.ndarray] | None:
    """A CSV log by its header's names; a cut last line or unreadable rows are dropped and noted."""
    if not path.exists():
        return None
    text = path.read_text(errors="replace")
    lines = text.split("\n")
    header = lines[0].strip().split(",") if lines[0].strip() else []
    body = lines[1:]
    if not header:
        notes.append(f"{path.name}: empty, not even its header was written")
        return None
    if body and body[-1] == "":
        body.pop()
    elif body:
        body.pop()
        notes.append(f"{path.name}: its last line is cut short (the run did not end cleanly): dropped")
    try:
        data = np.loadtxt(body, delimiter=",", ndmin=2) if body else np.empty((0, len(header)))
        if data.shape[1] != len(header):
            raise ValueError
    except ValueError:
        good = [line for line in body if _is_row(line, len(header))]
        notes.append(f"{path.name}: {len(body) - len(good)} of {len(body)} rows unreadable: dropped")
        data = np.loadtxt(good, delimiter=",", ndmin=2) if good else np.empty((0, len(header)))
    return {name: data[:, i] for i, name in enumerate(header)}


def _is_row(line: str, width: int) -> bool:
    fields = line.split(",")
    try:
        return len(fields) == width and all(np.isfinite(float(f)) for f in fields)
    except ValueError:
        return False


def read_run(directory: str | Path) -> RunRecord:
    """The run log in `directory`; FileNotFoundError when it holds none of its files."""
    directory = Path(directory)
    names = ("feedback.csv", "setpoints.csv", "summary.json")
    if not directory.is_dir() or not any((directory / n).exists() for n in names):
        raise FileNotFoundError(2, f"not a run log (none of {', '.join(names)})", str(directory))
    notes: list[str] = []
    summary = None
    try:
        summary = json.loads((directory / "summary.json").read_text())
    except FileNotFoundError:
        notes.append("summary.json: missing: the run did not end (killed?); outcome and timing unknown")
    except (ValueError, OSError) as exc:
        notes.append(f"summary.json: unreadable ({exc})")
    if summary is not None and summary.get("run_log_failure"):
        notes.append(f"the run log could not be written while the job ran: {summary['run_log_failure']}")
    feedback = _read_csv(directory / "feedback.csv", notes)
    if feedback is None:
        notes.append("feedback.csv: missing: no cycle is shown")
        feedback = {}
    else:
        absent = [c for c in COLUMNS if c not in feedback]
        if absent:
            notes.append(f"feedback.csv: lacks the columns {', '.join(absent)}: no cycle is shown")
            feedback = {}
        elif not len(feedback["grid_cycle"]):
            notes.append("feedback.csv: no cycle ran")
    setpoints = _read_csv(directory / "setpoints.csv", notes)
    if setpoints is None or any(c not in setpoints for c in SETPOINT_COLUMNS):
        notes.append("setpoints.csv: missing or incomplete: the planned stream is not drawn")
        setpoints = None
    events = []
    try:
        events = [line for line in (directory / "events.log").read_text(errors="replace").splitlines()
                  if " WARNING " in line or " ERROR " in line or " CRITICAL " in line]
    except FileNotFoundError:
        notes.append("events.log: missing")
    return RunRecord(directory, summary, feedback, setpoints, events, notes)


@dataclass
class Mark:
    """A place in the run worth pointing at: a fault, a stop, the end of a cut-short log."""

    row: int          # feedback row
    label: str


@dataclass
class RunAnalysis:
    names: tuple[str, ...]              # the joints
    t: np.ndarray                       # (n,) s on the cycle grid
    commanded: np.ndarray               # (n, 3) m, the targets sent
    actual: np.ndarray                  # (n, 3) m, as the drives reported
    following_error: np.ndarray         # (n, 3) m, as the servo loop checked it
    limit: np.ndarray                   # (3,) m
    lateness_us: np.ndarray             # (n,)
    late_threshold_us: float
    missed_rows: np.ndarray             # rows released after a gap in the grid
    missed_counts: np.ndarray           # grid cycles skipped before each of them
    assembly: int
    tool_commanded: np.ndarray          # (n, 2) m in the table frame
    tool_actual: np.ndarray             # (n, 2)
    kappa: np.ndarray                   # (n,) of the commanded poses
    tool_planned: np.ndarray | None     # (m, 2) the whole validated stream
    marks: list[Mark]

    @property
    def late(self) -> np.ndarray:
        return self.lateness_us > self.late_threshold_us


def analyse(record: RunRecord, machine: Machine) -> RunAnalysis | None:
    """What the figures draw; None when no cycle was logged."""
    if not record.cycles:
        return None
    f = record.feedback
    stack = lambda name: np.column_stack([f[f"{name}{k}"] for k in (1, 2, 3)])
    commanded, actual = decode(machine, stack("sent")), decode(machine, stack("actual"))
    grid = f["grid_cycle"].astype(np.int64)
    gaps = np.diff(grid, prepend=grid[0] - 1) - 1
    missed_rows = np.flatnonzero(gaps > 0)
    geometry = machine.geometry
    assembly = kin.joint_assembly_mode(geometry, commanded)
    tool_commanded = kin.forward(geometry, commanded, assembly)
    planned = None
    if record.setpoints is not None:
        rho = np.column_stack([record.setpoints[f"rho{k}"] for k in (1, 2, 3)])
        planned = kin.forward(geometry, rho, assembly)
    return RunAnalysis(
        names=tuple(j.name for j in machine.joints), t=grid * machine.motion.cycle_time,
        commanded=commanded, actual=actual, following_error=stack("following_error"),
        limit=np.array([d.following_error for d in machine.drives]), lateness_us=f["lateness_us"],
        late_threshold_us=LATE_THRESHOLD * machine.motion.cycle_time * 1e6,
        missed_rows=missed_rows, missed_counts=gaps[missed_rows], assembly=assembly,
        tool_commanded=tool_commanded, tool_actual=kin.forward(geometry, actual, assembly),
        kappa=kin.kappa(geometry, tool_commanded, commanded), tool_planned=planned,
        marks=_marks(record, stack("status").astype(np.int64), machine))


def _marks(record: RunRecord, status: np.ndarray, machine: Machine) -> list[Mark]:
    """Where the run stopped or faulted (by its summary), the first FAULT statusword; one mark per row."""
    found = []
    last = record.cycles - 1
    summary = record.summary
    if summary is None:
        found.append((last, "the log ends here (no summary.json)"))
    elif summary.get("stop_cycle") is not None:
        found.append((min(int(summary["stop_cycle"]), last),
                      f"{summary.get('outcome', 'stop')}: {summary.get('reason', '')}"))
    elif summary.get("outcome") not in (None, "completed"):
        found.append((last, f"{summary.get('outcome')}: {summary.get('reason', '')}"))
    faulted = np.flatnonzero((status & cia402.SW_FAULT).any(axis=1))
    if faulted.size:
        row = int(faulted[0])
        axes = np.flatnonzero(status[row] & cia402.SW_FAULT)
        found.append((row, "FAULT statusword: " + ", ".join(f"drive {machine.drives[a].node_id}" for a in axes)))
    rows: dict[int, list[str]] = {}
    for row, label in found:
        rows.setdefault(row, []).append(label)
    return [Mark(row, "; ".join(labels)) for row, labels in sorted(rows.items())]


def _envelope(y: np.ndarray, points: int = DRAWN_POINTS) -> np.ndarray:
    """Row indices that keep each bucket's least and largest value: a long run drawn with its peaks."""
    n = len(y)
    if n <= 2 * points:
        return np.arange(n)
    size = n // points
    buckets = y[:size * points].reshape(points, size)
    starts = np.arange(points) * size
    keep = np.concatenate([starts + buckets.argmin(axis=1), starts + buckets.argmax(axis=1),
                           np.arange(size * points, n)])
    return np.unique(keep)


def _stride(n: int, points: int = 4 * DRAWN_POINTS) -> slice:
    return slice(None, None, max(1, n // points))


def _draw_marks(ax, a: RunAnalysis) -> None:
    for mark in a.marks:
        ax.axvline(a.t[mark.row], color="red", linewidth=1.0, linestyle=":")


def draw_positions(a: RunAnalysis):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 8), layout="constrained")
    axes = fig.subplots(3, 2, sharex=True, squeeze=False)
    for k, name in enumerate(a.names):
        pos, err = axes[k]
        for series, style, label in ((a.commanded, "-", "commanded"), (a.actual, "--", "actual")):
            rows = _envelope(series[:, k])
            pos.plot(a.t[rows], series[rows, k], style, linewidth=1.0, label=label)
        pos.set_ylabel(f"{name} (m)")
        rows = _envelope(a.following_error[:, k])
        err.plot(a.t[rows], 1e3 * a.following_error[rows, k], linewidth=0.8, label="following error")
        err.axhline(1e3 * a.limit[k], color="red", linestyle="--", linewidth=1.0, label="limit")
        worst = int(np.argmax(a.following_error[:, k]))
        err.plot(a.t[worst], 1e3 * a.following_error[worst, k], "v", color="black",
                 label=f"worst {1e3 * a.following_error[worst, k]:.3f} mm")
        err.set_ylabel(f"{name} error (mm)")
        err.set_ylim(bottom=0)
        for ax in (pos, err):
            _draw_marks(ax, a)
            ax.grid(alpha=0.3)
        pos.legend(loc="best", fontsize=8)
        err.legend(loc="upper left", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle("commanded and actual position, and the following error, per axis")
    return fig


def draw_timing(a: RunAnalysis):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4.5), layout="constrained")
    over_time, histogram = fig.subplots(1, 2, width_ratios=(2, 1))
    rows = _envelope(a.lateness_us)
    over_time.plot(a.t[rows], a.lateness_us[rows], linewidth=0.6, color="tab:blue", label="lateness")
    late = np.flatnonzero(a.late)
    over_time.plot(a.t[late], a.lateness_us[late], ".", color="tab:orange", markersize=3,
                   label=f"late (> {a.late_threshold_us:g} us): {late.size}")
    over_time.axhline(a.late_threshold_us, color="tab:orange", linestyle="--", linewidth=1.0)
    for i, row in enumerate(a.missed_rows):
        over_time.axvline(a.t[row], color="red", linewidth=0.8, alpha=0.7,
                          label=f"missed: {int(a.missed_counts.sum())} grid cycles" if i == 0 else None)
    _draw_marks(over_time, a)
    over_time.set_xlabel("t (s)")
    over_time.set_ylabel("lateness of the release (us)")
    over_time.set_yscale("symlog", linthresh=max(a.late_threshold_us, 1.0))
    over_time.set_ylim(bottom=min(0.0, float(a.lateness_us.min())))
    over_time.legend(loc="upper right", fontsize=8)
    over_time.grid(alpha=0.3)
    top = max(float(a.lateness_us.max()), a.late_threshold_us * 2)
    histogram.hist(a.lateness_us, bins=np.linspace(0.0, top, 60), color="tab:blue", log=True)
    histogram.axvline(a.late_threshold_us, color="tab:orange", linestyle="--", linewidth=1.0, label="late")
    histogram.set_xlabel("lateness (us)")
    histogram.set_ylabel("cycles")
    histogram.legend(fontsize=8)
    fig.suptitle(f"cycle lateness: {len(a.t)} cycles released, {late.size} late, "
                 f"{int(a.missed_counts.sum())} missed")
    return fig


def draw_toolpath(a: RunAnalysis):
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 8.5), layout="constrained")
    ax = fig.subplots()
    if a.tool_planned is not None:
        ax.plot(*a.tool_planned[_stride(len(a.tool_planned))].T, color="0.8", linewidth=4.0,
                label="validated stream")
    pick = _stride(len(a.t))
    xy, k = a.tool_commanded[pick], a.kappa[pick]
    segments = np.stack([xy[:-1], xy[1:]], axis=1)
    line = LineCollection(segments, array=(k[:-1] + k[1:]) / 2, cmap="viridis", linewidth=3.0,
                          label="commanded")
    ax.add_collection(line)
    fig.colorbar(line, ax=ax, label="kappa of the commanded pose", location="bottom", shrink=0.7, aspect=40)
    ax.plot(*a.tool_actual[pick].T, ":", color="black", linewidth=0.7, label="actual (forward kinematics)")
    ax.plot(*a.tool_commanded[0], "o", color="green", label="first cycle")
    for mark in a.marks:
        ax.plot(*a.tool_actual[mark.row], "X", color="red", markersize=12,
                label=textwrap.shorten(f"t {a.t[mark.row]:.3f} s: {mark.label}", 90))
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x on the table (m)")
    ax.set_ylabel("y on the table (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"the tool on the table (assembly mode {a.assembly:+d})")
    return fig


def write_report(record: RunRecord, machine: Machine, out: str | Path) -> list[Path]:
    """report.html and the figures as PNG in `out`; ImportError without matplotlib."""
    import matplotlib  # noqa: F401  (the plot extra: fail before writing anything)

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    a = analyse(record, machine)
    figures = []
    if a is not None:
        for name, draw in zip(FIGURES, (draw_positions, draw_timing, draw_toolpath)):
            path = out / name
            draw(a).savefig(path, dpi=100)
            figures.append(path)
    page = out / "report.html"
    page.write_text(render_html(record, machine, a, figures))
    return [page] + figures


CAPTIONS = {
    "positions.png": "Commanded target and actual position per axis (left), and the following error the servo "
                     "loop checked against its limit (right). Red dotted lines: a fault, a stop, or the end of a "
                     "log cut short.",
    "timing.png": "How late each cycle was released against its absolute deadline, late ones marked, grid cycles "
                  "missed drawn as red lines (left); their histogram (right).",
    "toolpath.png": "The tool on the table as commanded (coloured by kappa) and as the drives' actual positions "
                    "give it by forward kinematics (dotted); grey: the whole validated stream; red X: where the "
                    "run faulted or stopped.",
}


def _rows(summary: dict, prefix: str = "") -> list[tuple[str, str]]:
    rows = []
    for key, value in summary.items():
        if isinstance(value, dict):
            rows += _rows(value, f"{prefix}{key}.")
        elif isinstance(value, list) and value and all(isinstance(v, float) for v in value):
            rows.append((prefix + key, ", ".join(f"{v:.6g}" for v in value)))
        elif isinstance(value, list):
            rows.append((prefix + key, "; ".join(map(str, value)) or "none"))
        elif isinstance(value, float):
            rows.append((prefix + key, f"{value:.6g}"))
        else:
            rows.append((prefix + key, "" if value is None else str(value)))
    return rows


def _table(rows, header=None) -> str:
    head = "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>" if header else ""
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table>{head}{body}</table>"


def _axes_table(a: RunAnalysis) -> str:
    rows = []
    for k, name in enumerate(a.names):
        worst = int(np.argmax(a.following_error[:, k]))
        e = a.following_error[worst, k]
        rows.append((name, f"{1e3 * e:.4f}", f"{a.t[worst]:.3f}", f"{1e3 * a.limit[k]:g}",
                     f"{100 * e / a.limit[k]:.1f} %",
                     f"{a.commanded[:, k].min():.4f} .. {a.commanded[:, k].max():.4f}"))
    return _table(rows, ("axis", "worst following error (mm)", "at t (s)", "limit (mm)", "of the limit",
                         "commanded range (m)"))


STYLE = """body{font-family:sans-serif;margin:2em auto;max-width:1250px;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:left;
font-size:90%}th{background:#eee}.notes{background:#fff4d6;border:1px solid #e0b84c;padding:0.5em 1em}
figure{margin:1.5em 0}img{max-width:100%}figcaption{font-size:90%;color:#555}
pre{background:#f6f6f6;padding:0.5em;overflow-x:auto;font-size:80%}"""


def render_html(record: RunRecord, machine: Machine, a: RunAnalysis | None, figures: list[Path]) -> str:
    summary = record.summary or {}
    outcome = summary.get("outcome", "unknown (no summary)")
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>run {html.escape(record.directory.name)}"
             f": {html.escape(outcome)}</title><style>{STYLE}</style></head><body>",
             f"<h1>Run {html.escape(record.directory.name)}: {html.escape(outcome)}</h1>",
             f"<p>{html.escape(str(summary.get('reason', '')))}</p>"]
    if record.notes:
        parts.append("<div class='notes'><b>What the log lacks</b><ul>"
                     + "".join(f"<li>{html.escape(n)}</li>" for n in record.notes) + "</ul></div>")
    if a is not None:
        parts.append(f"<h2>Axes</h2><p>{len(a.t)} cycles of {machine.motion.cycle_time * 1e3:g} ms, "
                     f"{int(a.late.sum())} late, {int(a.missed_counts.sum())} missed; "
                     f"machine {html.escape(str(machine.file))}</p>{_axes_table(a)}")
        for mark in a.marks:
            parts.append(f"<p><b>t {a.t[mark.row]:.3f} s</b> (cycle {mark.row}): {html.escape(mark.label)}</p>")
    for path in figures:
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        parts.append(f"<figure><img alt='{path.stem}' src='data:image/png;base64,{data}'>"
                     f"<figcaption>{html.escape(CAPTIONS[path.name])}</figcaption></figure>")
    parts.append("<h2>Summary</h2>" + (_table(_rows(summary), ("key", "value")) if summary
                                       else "<p>no summary.json</p>"))
    if record.events:
        shown = record.events[-EVENTS_SHOWN:]
        more = f" (the last {len(shown)} of {len(record.events)})" if len(shown) < len(record.events) else ""
        parts.append(f"<h2>Warnings and errors in events.log{more}</h2><pre>"
                     + html.escape("\n".join(shown)) + "</pre>")
    parts.append("</body></html>\n")
    return "\n".join(parts)
