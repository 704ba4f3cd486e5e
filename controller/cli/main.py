"""The `orthoglide` command: a thin shell over the controller's Python API.

Every expected failure ends as one line `error: ...` on stderr, turned into its exit
status in one place (`_failure`): 2 for bad input (a bad file, an unreachable path, a
refused job, a bus or file that cannot be opened), 1 for a fault while running, 130 /
143 for SIGINT / SIGTERM. Anything else is a bug: one line saying so and exit 1, with
its traceback under -v. Only the CLI prints.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import traceback
from pathlib import Path

import numpy as np

from orthoglide.config.yamlfile import ConfigError
from orthoglide.data import DEFAULT_MACHINE, shipped
from orthoglide.config.job import OBJECTIVES, STRATEGIES, load_job
from orthoglide.plan.planner import PlanError, plan_job, schedule_job, write_csv
from orthoglide.plan.timelaw import TimeLawError

EXIT_FAULT = 1
EXIT_USAGE = 2
EXIT_SIGINT = 130
EXIT_SIGTERM = 143
#: Status lines per second of `ctl status` when none is given.
STATUS_RATE = 10.0


class UserError(Exception):
    """A refusal to report as one line, exit status 2."""


def job_path(name: str) -> Path:
    """The job file `name`, or a shipped example by its repository path (config/jobs/...) from anywhere."""
    path = Path(name)
    if not path.exists():
        example = shipped(name.removeprefix("config/"))
        if example.is_file():
            return example
    return path


class Terminated(Exception):
    """SIGTERM outside the servo loop (which turns it into a controlled stop itself)."""


def _job(args, whole: bool = False):
    """The job; `whole` for a command that holds all of it (see `load_job`)."""
    return load_job(job_path(args.job), whole=whole)


def cmd_plan(args) -> int:
    job = _job(args, whole=True)
    plan = plan_job(job, args.strategy)
    if args.out:
        write_csv(plan, args.out)
    worst = plan.worst
    touched = plan.limits_touched(job.machine)
    print(f"{args.job}: {plan.strategy}, {len(plan.t)} points over {plan.t[-1]:.3f} s, "
          f"path {job.path.length:.4f} m")
    print(f"kappa: max {plan.kappa[worst]:.4f} at t = {plan.t[worst]:.3f} s, mean {plan.kappa.mean():.4f}")
    print(f"table travel used: {plan.rho[:, 0].min():.4f} .. {plan.rho[:, 0].max():.4f} m")
    print(f"limits touched: {', '.join(touched) if touched else 'none'}"
          + (f" ({int(plan.on_limit.sum())} points on a limit)" if plan.on_limit.any() else ""))
    for note in plan.notes:
        print(f"note: {note}")
    if args.out:
        print(f"wrote {args.out}")
    return 0


def cmd_compare(args) -> int:
    from orthoglide.report.compare import compare_strategies, write_figures, write_summary

    job = _job(args, whole=True)
    if args.objective:
        from dataclasses import replace

        from orthoglide.config.job import DEFAULT_WEIGHTS, Objective
        job = replace(job, objective=Objective(args.objective, **(DEFAULT_WEIGHTS if args.objective == "weighted" else {})))
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {exc.filename}: cannot make the directory: {exc.strerror}") from None
    results = compare_strategies(job)
    if all(result.plan is None for result in results):
        raise UserError(f"{args.job}: no strategy can plan the job; {results[0].strategy}: {results[0].problems[0]}")
    write_summary(results, out / "summary.csv")
    print(f"objective {job.objective.name}")
    print(f"{'strategy':<11} {'max':>9} {'mean':>9} {'p95':>9} {'min w':>9}  feasible")
    for result in results:
        row = result.row()
        print(f"{row['strategy']:<11} {row['max']:9.4f} {row['mean']:9.4f} {row['p95']:9.4f} {row['min_w']:9.4f}  "
              f"{'yes' if row['feasible'] else 'no'}")
        for problem in result.problems:
            print(f"  {problem}")
    try:
        files = write_figures(job, results, out)
    except ImportError:
        raise UserError("compare draws its figures with matplotlib: pip install 'orthoglide[plot]'") from None
    print(f"wrote {out / 'summary.csv'} and {len(files)} figures in {out}")
    return 0


def _start_pose(args, job):
    """The pose the approach move starts from: --from, else the machine's home, else none."""
    if getattr(args, "start", None):
        try:
            pose = np.array([float(v) for v in args.start.split(",")])
        except ValueError:
            pose = np.empty(0)
        if pose.shape != (3,) or not np.isfinite(pose).all():
            raise UserError(f"--from: give three joint positions in metres, e.g. 0,0.75,0.75; got '{args.start}'")
        for joint, value in zip(job.machine.joints, pose):
            if not joint.min <= value <= joint.max:
                raise UserError(f"--from: {joint.name} at {value:g} m is outside its travel "
                                f"{joint.min:g}..{joint.max:g} m")
        return pose
    return job.machine.home


def _setpoints(args, job):
    from orthoglide.run.checks import slowed_stream
    from orthoglide.stream.validate import validate

    stream = slowed_stream(job, _start_pose(args, job), schedule_job(job, args.strategy))
    report = validate(stream, job.machine)
    return stream, report


def print_stream_report(job, stream, report) -> None:
    machine = job.machine
    cycle_ms = machine.motion.cycle_time * 1e3
    approach = stream.path_start * machine.motion.cycle_time
    print(f"{len(stream.position)} cycles of {cycle_ms:g} ms ({stream.t[-1]:.3f} s): "
          f"approach {approach:.3f} s, path {stream.path_duration:.3f} s ({stream.plan.strategy})")
    print(f"stretch against the plan: {stream.stretch * 100:.3f} % (time scale {stream.time_scale:.4f})")
    print(f"peak use of the limits   {'  '.join(f'{j.name:>9}' for j in machine.joints)}")
    for name, values in (("velocity", report.velocity), ("acceleration", report.acceleration), ("jerk", report.jerk)):
        print(f"  {name:<22} {'  '.join(f'{100 * v:8.1f}%' for v in values)}")
    print(f"largest path deviation: {report.path_deviation * 1e6:.3f} um as encoded "
          f"(path_tolerance {machine.motion.path_tolerance * 1e6:g} um)")


def cmd_setpoints(args) -> int:
    from orthoglide.stream.setpoints import write_csv as write_setpoints

    job = _job(args, whole=True)
    stream, report = _setpoints(args, job)
    print(f"{args.job}: setpoint stream valid")
    print_stream_report(job, stream, report)
    if args.out:
        write_setpoints(stream, args.out)
        print(f"wrote {args.out}")
    return 0


def cmd_check(args) -> int:
    from orthoglide.run.checks import check_job

    job = _job(args)
    report = check_job(job, _start_pose(args, job))
    print(f"{args.job}: machine {job.machine.file}")
    width = max(len(label) for label, _ in report.facts)
    for label, value in report.facts:
        print(f"  {label:<{width}}  {value}")
    if report.ok:
        print("OK: the job can run")
        return 0
    print(f"NOT OK: {len(report.problems)} problem{'s' if len(report.problems) > 1 else ''}")
    for problem in report.problems:
        print(f"  - {problem}")
    return EXIT_USAGE


def cmd_bench(args) -> int:
    from orthoglide.servo.clock_bench import main as bench_scheduler

    return bench_scheduler(args.options)


def cmd_run(args) -> int:
    from orthoglide.run.run import run_job
    from orthoglide.servo.loop import Outcome

    job = _job(args)
    interface, channel = _bus_of(args, job.machine)
    log_dir = _run_log_dir(args)
    cycle = job.machine.motion.cycle_time
    tty = sys.stderr.isatty()
    last = [0.0]

    def progress(i, total, worst, late, missed):
        t = i * cycle
        if tty or t - last[0] >= 1.0 - 1e-9:
            last[0] = t
            line = (f"t {t:7.3f} s  cycle {i:6d}/{total}  worst following error "
                    f"{1e3 * worst.max():.3f} mm  late {late}  missed {missed}")
            print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)

    print(f"{args.job}: {interface} bus '{channel}', log in {log_dir}", file=sys.stderr)
    try:
        keys = sys.stdin.fileno() if sys.stdin is not None and sys.stdin.isatty() and not args.no_keys else None
        result = run_job(job, interface=interface, channel=channel, log_dir=log_dir, progress=progress,
                         realtime=not args.no_realtime, optional_stop=args.optional_stop, keys=keys)
    finally:
        if tty:
            print(file=sys.stderr)
    if tty:
        print(file=sys.stderr)
    loop = result.loop
    timing = loop.timing
    print(f"{loop.outcome}: {loop.reason}")
    print(f"cycles {loop.cycles} of {cycle * 1e3:g} ms, late {timing.late}, missed {timing.missed}, "
          f"lateness p50 {timing.p50_us:.1f} us p99 {timing.p99_us:.1f} us max {timing.max_us:.1f} us")
    print("worst following error: " + ", ".join(f"{j.name} {1e3 * e:.3f} mm"
                                                 for j, e in zip(job.machine.joints, loop.worst_following_error)))
    print(f"log: {result.log_dir}")
    if loop.outcome is Outcome.STOPPED:
        return EXIT_SIGTERM if result.stop_signal == signal.SIGTERM else EXIT_SIGINT
    return 0


def _bus_of(args, machine) -> tuple[str, str | int]:
    """--bus and --channel over the machine file's bus (another interface defaults to vcan0)."""
    bus = machine.bus
    interface = _interface(args.bus) or bus.interface
    channel = args.channel or (bus.channel if interface == bus.interface else "vcan0")
    args.bus_name = f"--bus {interface} --channel {channel}"
    return interface, channel


def _run_log_dir(args) -> Path:
    """--log (refused if it holds a run log, unless --overwrite), else a new runs/DATE-TIME."""
    from datetime import datetime

    from orthoglide.servo.runlog import holds_run_log, new_run_directory

    if args.log:
        log_dir = Path(args.log)
        if holds_run_log(log_dir) and not args.overwrite:
            raise UserError(f"--log {log_dir}: holds a run log already (give --overwrite to replace it)")
    try:
        if args.log:
            log_dir.mkdir(parents=True, exist_ok=True)
        else:
            log_dir = new_run_directory("runs", datetime.now().strftime("%Y%m%d-%H%M%S"))
    except OSError as exc:
        raise UserError(f"--log {exc.filename}: cannot make the run log directory: {exc.strerror}") from None
    args.log_dir = log_dir
    return log_dir


def _interface(name: str | None) -> str | None:
    """--bus: any python-can interface (virtual, socketcan, pcan, kvaser, ixxat, gs_usb, slcan, socketcand, ...)."""
    import can

    if name is not None and name not in can.interfaces.VALID_INTERFACES:
        raise UserError(f"--bus: '{name}' is not a python-can interface; it knows "
                        + ", ".join(sorted(can.interfaces.VALID_INTERFACES)))
    return name


def cmd_sim_drives(args) -> int:
    from orthoglide.drivers.sim_drive import serve

    from orthoglide.config.machine import load_machine
    from orthoglide.run.run import bus_arguments, home_counts_of

    machine = load_machine(args.machine)
    try:
        nodes = [int(n) for n in args.nodes.split(",")] if args.nodes else [d.node_id for d in machine.drives]
    except ValueError:
        raise UserError(f"--nodes: give node ids separated by commas, e.g. 1,2,3; got '{args.nodes}'") from None
    interface = _interface(args.bus)
    args.bus_name = f"--bus {interface} --channel {args.channel}"
    known = {d.node_id: i for i, d in enumerate(machine.drives)}
    positions = home_counts_of(machine)
    for node in nodes:
        if node not in known:
            raise UserError(f"--nodes: node {node} is not one of the machine's drives {sorted(known)}")
    options = {k: v for k, v in bus_arguments(machine, interface, args.channel).items()
               if k not in ("interface", "channel")}
    return serve(interface, args.channel, nodes, positions=[positions[known[n]] for n in nodes],
                 eds=[machine.drives[known[n]].eds for n in nodes], **options)


def cmd_workspace(args) -> int:
    import time

    from orthoglide.config.machine import load_machine
    from orthoglide.plan.workspace import workspace_map

    machine = load_machine(args.machine)
    job = load_job(args.job)
    if not 0.0001 <= args.step <= 0.1:
        raise UserError(f"--step: give the lattice step in metres between 0.0001 and 0.1, got {args.step:g}")
    began = time.perf_counter()
    wmap = workspace_map(machine, args.step)
    took = time.perf_counter() - began
    print(f"{args.machine}: {wmap.kappa_best.size} points on a {args.step * 1e3:g} mm lattice along the table's axis, "
          f"{took:.2f} s")
    print(f"table at home ({machine.home[0] if machine.home is not None else 'mid-travel'}): "
          f"{wmap.area(wmap.kappa_home):.3f} m^2, kappa min {np.min(wmap.kappa_home):.4f}")
    print(f"table moving: {wmap.area(wmap.kappa_best):.3f} m^2, best kappa min {np.min(wmap.kappa_best):.4f}, "
          f"best w max {np.max(wmap.w_best):.4f}")
    xy = job.path.point(np.linspace(0.0, job.path.length, 2000))
    inside = wmap.reachable(xy)
    print(f"{args.job}: {100 * inside.mean():.1f} % of its path in the moving table's reach")
    try:
        from orthoglide.report.maps import draw_workspace
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        figure = draw_workspace(wmap, out / "workspace.png", {Path(args.job).name: xy},
                                title=f"workspace of {Path(args.machine).name} in the table frame")
    except ImportError:
        raise UserError("workspace draws its map with matplotlib: pip install 'orthoglide[plot]'") from None
    print(f"wrote {figure}")
    return 0


def _worst(job, strategy=None):
    """(worst kappa, None) of the job's plan, or (None, why it cannot be planned)."""
    try:
        plan = plan_job(job, strategy)
    except PlanError as exc:
        return None, str(exc)
    return float(plan.kappa.max()), None


def cmd_place(args) -> int:
    import yaml

    from orthoglide.config.job import STRATEGIES
    from orthoglide.plan.placement import placed_job, samples, search
    from orthoglide.plan.workspace import workspace_map

    job = load_job(args.job)
    before, why = _worst(job)
    candidates = search(job, workspace_map(job.machine, 0.005), rotate=args.rotate)
    chosen, refused = None, []
    for candidate in candidates:                       # best first: every strategy must stay within limits
        placed = placed_job(job, candidate)
        failing = [s for s in STRATEGIES if _worst(placed, s)[0] is None]
        if not failing:
            chosen = placed
            break
        refused.append(", ".join(failing))
    if chosen is None:
        raise UserError(f"{args.job}: no placement found that every strategy can plan"
                        + (f" (best ones fail with {'; '.join(refused)})" if refused else " (nothing reaches the path)"))
    after, _ = _worst(chosen)
    p = chosen.placement
    print(f"{args.job}: {job.strategy}, objective {job.objective.name}")
    print("  as written: " + (f"worst kappa {before:.4f}" if before is not None else f"cannot be planned: {why}"))
    print(f"  placed:     worst kappa {after:.4f}  placement offset [{p.offset[0]:.4f}, {p.offset[1]:.4f}] m, "
          f"rotate_deg {p.rotate_deg:.3f}, scale {p.scale:g}")
    with open(args.job) as f:
        data = yaml.safe_load(f)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def moved(name: str) -> str:                       # relative names stay valid from the new file
        return name if os.path.isabs(name) else os.path.relpath(Path(args.job).resolve().parent / name,
                                                                out.resolve().parent)

    data["machine"] = moved(data["machine"])
    if isinstance(data.get("gcode"), dict) and "file" in data["gcode"]:
        data["gcode"]["file"] = moved(data["gcode"]["file"])
    data["placement"] = {"offset": [round(p.offset[0], 6), round(p.offset[1], 6)],
                         "rotate_deg": round(p.rotate_deg, 4), "scale": p.scale}
    out.write_text(f"# {args.job} placed by 'orthoglide place': worst kappa "
                   f"{'%.4f' % before if before is not None else 'unplannable'} -> {after:.4f}\n"
                   + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
    print(f"wrote {out}")
    try:
        from orthoglide.report.maps import draw_workspace
        figure = draw_workspace(workspace_map(job.machine, 0.002), out.with_suffix(".png"),
                                {"as written": samples(job.path, 2000), "placed": samples(chosen.path, 2000)},
                                title=f"{Path(args.job).name}: worst kappa "
                                      f"{'%.4f' % before if before is not None else 'unplannable'} -> {after:.4f}")
        print(f"wrote {figure}")
    except ImportError:
        print("note: no figure: matplotlib is missing (pip install 'orthoglide[plot]')")
    return 0


def cmd_init(args) -> int:
    from orthoglide.data import copy_shipped

    try:
        files = copy_shipped(args.directory, overwrite=args.overwrite)
    except FileExistsError as exc:
        raise UserError(f"{exc.filename}: {exc.strerror} (give --overwrite to replace them)") from None
    for path in files:
        print(f"wrote {path}")
    directory = Path(args.directory)
    print(f"edit {directory / 'machine.yaml'} for your machine; try: "
          f"orthoglide check {directory / 'jobs' / 'paper-circle.yaml'}")
    return 0


def cmd_ctl(args) -> int:
    import json
    import math

    from orthoglide.run.control import ControlError, request

    message = {"cmd": args.what}
    if args.value is not None and not math.isfinite(args.value):
        raise UserError(f"ctl {args.what}: {args.value} is not a number")
    if args.what == "override":
        if args.value is None:
            raise UserError("ctl override: give the override in percent, e.g. ctl RUN_DIR override 80")
        message["value"] = args.value
    elif args.what == "status":
        message["rate"] = STATUS_RATE if args.value is None else args.value
    elif args.value is not None:
        raise UserError(f"ctl {args.what}: takes no value")
    if args.count is not None and args.count < 1:
        raise UserError(f"ctl --count {args.count}: give at least 1 line")
    timeout = max(5.0, 3.0 / message["rate"]) if args.what == "status" and message["rate"] > 0 else 5.0
    lines = 0
    try:
        for answer in request(args.run_dir, message, timeout):
            if not answer.get("ok"):
                raise UserError(f"{args.run_dir}: {answer.get('error')}")
            print(json.dumps(answer), flush=True)
            lines += "status" in answer
            if args.what != "status" or (args.count is not None and lines >= args.count):
                return 0
    except ControlError as exc:
        raise UserError(str(exc)) from None
    except KeyboardInterrupt:
        return EXIT_SIGINT
    if args.what != "status":
        raise UserError(f"{args.run_dir}: the run closed the control channel without answering")
    return 0


def cmd_report(args) -> int:
    from orthoglide.config.machine import load_machine
    from orthoglide.report.run_report import read_run, write_report

    record = read_run(args.run_dir)
    name = args.machine or (record.summary or {}).get("machine")
    if name is None:
        raise UserError(f"{args.run_dir}: its summary.json does not name the machine: give --machine FILE")
    machine_file = job_path(name)                    # a shipped file by its repository path, as a job
    if not machine_file.is_file():
        raise UserError(f"{args.run_dir}: machine {name}: not found from here: give --machine FILE")
    out = Path(args.out) if args.out else Path(args.run_dir) / "report"
    try:
        files = write_report(record, load_machine(machine_file), out)
    except ImportError:
        raise UserError("report draws its figures with matplotlib: pip install 'orthoglide[plot]'") from None
    print(f"{args.run_dir}: {(record.summary or {}).get('outcome', 'no summary')}, {record.cycles} cycles logged")
    for note in record.notes:
        print(f"note: {note}")
    print(f"wrote {files[0]}" + (f" and {len(files) - 1} figures in {out}" if len(files) > 1 else ""))
    return 0


def _machine(args):
    from orthoglide.config.machine import load_machine

    return load_machine(job_path(args.machine))


def _print_status(machine, status) -> None:
    from orthoglide.run.machine_ops import error_name

    print(f"{'joint':<9} {'node':>4}  {'NMT':<16} {'CiA 402 state':<22} {'mode':>4}  {'counts':>11}  "
          f"{'position':>11}  {'referenced':<10}  error")
    for d in status.drives:
        error = ("none" if not d.error_register and not d.error_code else
                 f"register 0x{d.error_register or 0:02X}, last {error_name(d.error_code)}")
        print(f"{d.joint:<9} {d.node_id:>4}  {d.nmt or 'no heartbeat':<16} {d.state:<22} "
              f"{'-' if d.mode is None else d.mode:>4}  {'-' if d.counts is None else d.counts:>11}  "
              f"{'-' if d.position is None else f'{d.position:.6f} m':>11}  {d.referenced:<10}  {error}")
    if status.tool is None:
        print("tool: unknown (a drive did not give its position, or the links cannot meet there)")
    else:
        print(f"tool ({status.tool[0]:.6f}, {status.tool[1]:.6f}) m on the table, assembly mode {status.assembly:+d}, "
              f"kappa {status.kappa:.4f}, singularity distances parallel {status.parallel:.4f} serial "
              f"{status.serial:.4f} (margin {machine.motion.singularity_margin:g})")


def cmd_status(args) -> int:
    import json
    import time

    from orthoglide.run.machine_ops import read_status

    if args.watch is not None and not 0.01 <= args.watch <= 3600:
        raise UserError(f"--watch: give the refresh period in seconds, 0.01 to 3600, got {args.watch:g}")
    machine = _machine(args)
    interface, channel = _bus_of(args, machine)
    try:
        while True:
            status = read_status(machine, interface=interface, channel=channel)
            if args.json:
                print(json.dumps(status.as_dict()), flush=True)
            else:
                if args.watch and sys.stdout.isatty():
                    print("\x1b[H\x1b[2J", end="")
                print(f"{machine.file}: {interface} bus '{channel}'")
                _print_status(machine, status)
                sys.stdout.flush()
            if not args.watch:
                return 0
            time.sleep(args.watch)
    except KeyboardInterrupt:
        if args.watch:
            return 0
        raise


def cmd_home(args) -> int:
    from orthoglide.run.machine_ops import home_axes

    machine = _machine(args)
    interface, channel = _bus_of(args, machine)
    log_dir = _run_log_dir(args) if args.log else None

    def homed(h):
        print(f"{h.joint} homed: {h.counts} counts = {h.position:.6f} m", flush=True)

    home_axes(machine, args.axes, interface=interface, channel=channel, log_dir=log_dir, on_homed=homed)
    if log_dir is not None:
        print(f"log: {log_dir}")
    return 0


def _moved(args, machine, what, target_of) -> int:
    from orthoglide.run.machine_ops import move_to
    from orthoglide.servo.loop import Outcome

    interface, channel = _bus_of(args, machine)
    log_dir = _run_log_dir(args)
    result = move_to(machine, target_of, interface=interface, channel=channel, log_dir=log_dir, what=what,
                     realtime=not args.no_realtime)
    loop = result.loop
    end = result.stream.position[-1]
    print(f"{loop.outcome}: " + ("the move ran to its end" if loop.outcome is Outcome.COMPLETED else loop.reason))
    print(f"to joints ({', '.join(f'{x:.6f}' for x in end)}) m, tool "
          f"({', '.join(f'{x:.6f}' for x in result.stream.plan.xy[-1])}) m on the table, in "
          f"{(len(result.stream.position) - 1) * machine.motion.cycle_time:.3f} s")
    print("worst following error: " + ", ".join(f"{j.name} {1e3 * e:.3f} mm"
                                                 for j, e in zip(machine.joints, loop.worst_following_error)))
    print(f"log: {result.log_dir}")
    if loop.outcome is Outcome.STOPPED:
        return EXIT_SIGTERM if result.stop_signal == signal.SIGTERM else EXIT_SIGINT
    return 0


def cmd_move(args) -> int:
    from orthoglide.run.machine_ops import tool_pose

    machine = _machine(args)
    if args.joints is not None:
        target = np.array(args.joints)
        return _moved(args, machine, f"move --joints {' '.join(f'{x:g}' for x in target)}", lambda pose: target)
    if args.table is not None and args.strategy:
        raise UserError("--table and --strategy optimal: give one (the table's position, or the best one)")
    what = f"move --tool {args.tool[0]:g} {args.tool[1]:g}" + (f" --table {args.table:g}" if args.table is not None
                                                               else " --strategy optimal" if args.strategy else "")
    return _moved(args, machine, what, lambda pose: tool_pose(machine, args.tool, args.table,
                                                              args.strategy == "optimal", pose))


def cmd_jog(args) -> int:
    from orthoglide.run.machine_ops import jog_pose

    machine = _machine(args)
    return _moved(args, machine, f"jog {args.axis} {args.distance:g}",
                  lambda pose: jog_pose(machine, args.axis, args.distance, pose))


def cmd_reset(args) -> int:
    from orthoglide.run.machine_ops import error_name, reset_faults

    machine = _machine(args)
    interface, channel = _bus_of(args, machine)
    resets = reset_faults(machine, args.axes, interface=interface, channel=channel)
    for r in resets:
        if r.before == "FAULT":
            print(f"{r.joint}: FAULT, error {error_name(r.error_code)} -> {r.after}")
        else:
            print(f"{r.joint}: {r.before}, no fault to reset"
                  + (f" (last error {error_name(r.error_code)})" if r.error_code else ""))
    still = [r.joint for r in resets if r.after == "FAULT"]
    if still:
        print(f"still in FAULT: {', '.join(still)} (the cause persists: see the drive's error)")
        return EXIT_FAULT
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="orthoglide", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log what the controller does")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    plan = commands.add_parser("plan", help="plan a job's poses and write them as CSV")
    plan.add_argument("job")
    plan.add_argument("--strategy", choices=STRATEGIES, help="override the job's strategy")
    plan.add_argument("--out", help="CSV file: t,x,y,rho1,rho2,rho3,kappa")
    plan.set_defaults(run=cmd_plan)

    setpoints = commands.add_parser("setpoints", help="generate and validate the jerk-limited setpoint stream")
    setpoints.add_argument("job")
    setpoints.add_argument("--strategy", choices=STRATEGIES, help="override the job's strategy")
    setpoints.add_argument("--from", dest="start", metavar="R1,R2,R3",
                           help="joint positions (m) the approach starts from (default: the machine's home)")
    setpoints.add_argument("--out", help="CSV file: t,rho1,rho2,rho3,v1,v2,v3")
    setpoints.set_defaults(run=cmd_setpoints)

    check = commands.add_parser("check", help="the pre-flight report of a job, touching no bus")
    check.add_argument("job")
    check.add_argument("--from", dest="start", metavar="R1,R2,R3",
                       help="joint positions (m) the approach starts from (default: the machine's home)")
    check.set_defaults(run=cmd_check, strategy=None)

    bench = commands.add_parser("bench", help="benchmarks: bench scheduler [--period S] [--cycles N] "
                                              "[--busy-tail S] [--keep-core-awake] [--json] [--no-realtime]")
    bench.add_argument("what", choices=("scheduler",))
    bench.add_argument("options", nargs=argparse.REMAINDER)
    bench.set_defaults(run=cmd_bench)

    run = commands.add_parser("run", help="run a job on the drives (default: virtual bus, simulated drives)")
    run.add_argument("job")
    run.add_argument("--bus", metavar="INTERFACE", help="override the machine file's bus.interface: any python-can "
                     "interface (virtual, socketcan, pcan, kvaser, ixxat, gs_usb, slcan, socketcand, ...)")
    run.add_argument("--channel", help="bus channel, e.g. vcan0 or can0")
    run.add_argument("--log", help="run log directory (default runs/DATE-TIME, made unique)")
    run.add_argument("--overwrite", action="store_true", help="replace the run log already in --log")
    run.add_argument("--no-realtime", action="store_true",
                     help="do not ask for SCHED_FIFO, locked memory and the servo's core kept awake")
    run.add_argument("--no-keys", action="store_true",
                     help="do not take keys from the terminal (space hold/resume, + - override, Esc or q stop)")
    run.add_argument("--optional-stop", action="store_true",
                     help="pause at M1 as at M0 (as the job's optional_stop: true)")
    run.set_defaults(run=cmd_run)

    sim = commands.add_parser("sim-drives", help="simulated CiA 402 drives on a bus, until Ctrl-C")
    sim.add_argument("--bus", default="socketcan", metavar="INTERFACE", help="any python-can interface "
                     "(default socketcan; the machine file's bitrate and, for its own interface, options)")
    sim.add_argument("--channel", default="vcan0")
    sim.add_argument("--nodes", help="node ids, e.g. 1,2,3 (default: the machine's drives)")
    sim.add_argument("--machine", default=str(shipped(DEFAULT_MACHINE)),
                     help="machine file for node ids and power-on positions")
    sim.set_defaults(run=cmd_sim_drives)

    compare = commands.add_parser("compare", help="run every strategy on a job; write figures and summary.csv")
    compare.add_argument("job")
    compare.add_argument("--out", required=True, help="directory for the figures and summary.csv")
    compare.add_argument("--objective", choices=OBJECTIVES, help="override the job's objective")
    compare.set_defaults(run=cmd_compare)

    workspace = commands.add_parser("workspace", help="map the reach and the best kappa and w in the table frame")
    workspace.add_argument("--machine", default=str(shipped(DEFAULT_MACHINE)), help="machine file")
    workspace.add_argument("--job", default=str(shipped("jobs/paper-circle.yaml")), help="job whose path is drawn")
    workspace.add_argument("--step", type=float, default=0.001, help="lattice step in metres (default 0.001)")
    workspace.add_argument("--out", required=True, help="directory for workspace.png")
    workspace.set_defaults(run=cmd_workspace)

    place = commands.add_parser("place", help="find where on the table the job's path is best conditioned")
    place.add_argument("job")
    place.add_argument("--rotate", action="store_true", help="search the part's rotation too")
    place.add_argument("--out", required=True, help="the job with its placement, as YAML (and a .png beside it)")
    place.set_defaults(run=cmd_place)

    init = commands.add_parser("init", help="write an editable copy of the default machine and the example jobs")
    init.add_argument("directory", help="where: DIRECTORY/machine.yaml, DIRECTORY/jobs/*.yaml")
    init.add_argument("--overwrite", action="store_true", help="replace files of the copy that exist already")
    init.set_defaults(run=cmd_init)

    report = commands.add_parser("report", help="a run log as figures and one self-contained HTML page")
    report.add_argument("run_dir", metavar="RUN_DIR", help="the run log directory (orthoglide run --log)")
    report.add_argument("--out", help="directory for report.html and the figures (default RUN_DIR/report)")
    report.add_argument("--machine", help="machine file (default: the one the run's summary.json names)")
    report.set_defaults(run=cmd_report)

    ctl = commands.add_parser("ctl", help="hold, resume, override, stop, estop or watch a running job")
    ctl.add_argument("run_dir", metavar="RUN_DIR", help="the run's log directory (where its control.sock is)")
    ctl.add_argument("what", metavar="COMMAND", choices=("hold", "resume", "override", "stop", "estop", "status"),
                     help="hold, resume, override PERCENT, stop, estop, or status [HZ] (lines until Ctrl-C)")
    ctl.add_argument("value", metavar="VALUE", type=float, nargs="?", help="override: percent; status: lines per second "
                     f"(default {STATUS_RATE:g})")
    ctl.add_argument("--count", type=int, metavar="N", help="status: stop after N lines")
    ctl.set_defaults(run=cmd_ctl)
    from orthoglide.config.machine import JOINT_NAMES

    def on_the_bus(command, moves: bool):
        command.add_argument("--machine", default=str(shipped(DEFAULT_MACHINE)), help="machine file")
        command.add_argument("--bus", metavar="INTERFACE", help="override the machine file's bus.interface")
        command.add_argument("--channel", help="bus channel, e.g. vcan0 or can0")
        if moves:
            command.add_argument("--log", help="run log directory (default runs/DATE-TIME, made unique)")
            command.add_argument("--overwrite", action="store_true", help="replace the run log already in --log")
            command.add_argument("--no-realtime", action="store_true",
                                 help="do not ask for SCHED_FIFO, locked memory and the servo's core kept awake")

    status = commands.add_parser("status", help="every drive's state, position and error, and the tool's pose")
    on_the_bus(status, moves=False)
    status.add_argument("--watch", nargs="?", type=float, const=1.0, metavar="SECONDS",
                        help="refresh every SECONDS (default 1) until Ctrl-C")
    status.add_argument("--json", action="store_true", help="one JSON object (per refresh) for programs")
    status.set_defaults(run=cmd_status)

    home = commands.add_parser("home", help="home the axes that need it, in the machine file's homing_order")
    home.add_argument("axes", nargs="*", metavar="AXIS", help="default: every axis that homes")
    on_the_bus(home, moves=False)
    home.add_argument("--log", help="run log directory: bus.log and summary.json of the homing")
    home.add_argument("--overwrite", action="store_true", help="replace the run log already in --log")
    home.set_defaults(run=cmd_home)

    move = commands.add_parser("move", help="a jerk-limited move from where the drives are to joints or a tool point")
    target = move.add_mutually_exclusive_group(required=True)
    target.add_argument("--joints", nargs=3, type=float, metavar=("RHO1", "RHO2", "RHO3"), help="joint positions (m)")
    target.add_argument("--tool", nargs=2, type=float, metavar=("X", "Y"), help="the tool point on the table (m)")
    move.add_argument("--table", type=float, metavar="RHO1", help="with --tool: the table's position (default: where it is)")
    move.add_argument("--strategy", choices=("optimal",), help="with --tool: the table where kappa is best")
    on_the_bus(move, moves=True)
    move.set_defaults(run=cmd_move)

    jog = commands.add_parser("jog", help="move one joint by DISTANCE (m) from where it is")
    jog.add_argument("axis", choices=JOINT_NAMES)
    jog.add_argument("distance", type=float, help="metres, signed")
    on_the_bus(jog, moves=True)
    jog.set_defaults(run=cmd_jog)

    reset = commands.add_parser("reset", help="clear drive faults (the CiA 402 fault reset) and say each error")
    reset.add_argument("axes", nargs="*", metavar="AXIS", help="default: every drive")
    on_the_bus(reset, moves=False)
    reset.set_defaults(run=cmd_reset)
    return parser


def _failure(exc: BaseException, args) -> tuple[int, str] | None:
    """The exit status and the one line for an expected failure; None for a bug."""
    from orthoglide.drivers.drive import DriveError
    from orthoglide.run.run import RunFailed, RunRefused
    from orthoglide.servo.runlog import RunLogError
    from orthoglide.stream.setpoints import SetpointError
    import can

    job = f"{args.job}: " if getattr(args, "job", None) else ""
    if isinstance(exc, (ConfigError, UserError)):
        return EXIT_USAGE, str(exc)
    if isinstance(exc, (PlanError, SetpointError, TimeLawError)):
        return EXIT_USAGE, f"{job}{exc}"
    if isinstance(exc, RunRefused):
        return EXIT_USAGE, f"{job}refused: {exc}"
    if isinstance(exc, RunLogError):
        return EXIT_FAULT, f"{job}{exc}; all drives stopped"
    if isinstance(exc, (RunFailed, DriveError)):
        where = f"; log in {args.log_dir}" if getattr(args, "log_dir", None) else ""
        return EXIT_FAULT, f"{job}{exc}; all drives stopped{where}"
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_SIGINT, "interrupted"
    if isinstance(exc, Terminated):
        return EXIT_SIGTERM, "terminated"
    if isinstance(exc, OSError) and exc.filename is not None:
        return EXIT_USAGE, f"{exc.filename}: {exc.strerror or exc}"
    if isinstance(exc, (OSError, can.CanError)) and getattr(args, "bus_name", None):
        return EXIT_USAGE, f"{args.bus_name}: cannot open the bus: {getattr(exc, 'strerror', None) or exc}"
    return None


def _terminate(signum, frame):
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console = logging.StreamHandler()
    console.setLevel(logging.INFO if args.verbose else logging.WARNING)
    console.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=console.level, handlers=[console])
    np.seterr(all="ignore")
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        return args.run(args)
    except BrokenPipeError:                 # e.g. `orthoglide check JOB | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (Exception, KeyboardInterrupt) as exc:
        failure = _failure(exc, args)
        if failure is None:
            if args.verbose:
                traceback.print_exc()
            print(f"error: a bug in orthoglide: {type(exc).__name__}: {exc} "
                  "(run with -v for the traceback, and please report it)", file=sys.stderr)
            return EXIT_FAULT
        print(f"error: {failure[1]}", file=sys.stderr)
        return failure[0]
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
