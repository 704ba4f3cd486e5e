"""Operating the machine by hand: status, homing, moves and jogs, fault reset.

What a person commissioning or operating the machine does besides running jobs. Each
operation opens the machine's bus as `run` does (on the virtual bus, with simulated
drives in this process unless the caller brings its own started ones):

  - `read_status`: every drive as it is, by SDO, enabling and resetting nothing;
  - `home_axes`: the axes that need homing, one at a time in the machine file's
    `homing_order`, each in CiA 402 homing mode (`orthoglide.drivers.homing`);
  - `move_to`: a move is a job with no path: a synchronised jerk-limited joint move from
    the drives' actual positions, validated whole before any drive is enabled (soft
    limits, the travel between cycles, singularities at every cycle, the encoded targets)
    and streamed by `run.run_stream`, the bring-up and servo loop of every job;
  - `reset_faults`: the CiA 402 fault reset edge on the drives in FAULT, each one's error said.
"""

from __future__ import annotations

import logging
import math
import time
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from orthoglide.config.machine import JOINT_NAMES, Machine
from orthoglide.drivers import cia402 as ds
from orthoglide.drivers import homing
from orthoglide.drivers.drive import Cia402Drive, DriveError
from orthoglide.drivers.scaling import to_counts, to_meters
from orthoglide.drivers.sim_drive import SimulatedDrives, SimulatedDrivesProcess
from orthoglide.model import kinematics as kin
from orthoglide.plan import redundancy
from orthoglide.plan.planner import Plan
from orthoglide.run.run import (RunFailed, RunRefused, RunResult, bus_arguments, home_counts_of, prepared_stream,
                                run_stream, simulated_here)
from orthoglide.servo.process import drive_group, open_bus
from orthoglide.servo.runlog import CAPTURE_FRAMES, FRAME, CapturedBus, RunLog
from orthoglide.servo.shared import Ring
from orthoglide.servo.state import CycleRecords
from orthoglide.stream import setpoints as sp
from orthoglide.stream.validate import decode, validate

log = logging.getLogger(__name__)

HEARTBEAT_WAIT = 1.5        # heartbeat periods `read_status` waits for each drive's heartbeat
HOMING_TIME_FACTOR = 3.0    # homing may take this many times the whole travel at its slowest speed,
HOMING_TIME_EXTRA = 5.0     # plus this (s)


# ---------------------------------------------------------------- moves
def move_stream(machine: Machine, start: np.ndarray, target: np.ndarray) -> tuple[sp.Setpoints, np.ndarray]:
    """The validated stream of a synchronised rest-to-rest joint move, and its targets in counts.

    Refused (`RunRefused`, naming the joint, time and value) when the target leaves a soft
    limit, when the move between cycles would leave the travel, when the links cannot meet
    or come closer to a parallel or serial singularity than `singularity_margin` at any
    cycle (a move that starts closer may only move away), or when the encoded targets fail
    the validation every job's stream passes.
    """
    geometry, margin = machine.geometry, machine.motion.singularity_margin
    start, target = np.asarray(start, dtype=float), np.asarray(target, dtype=float)
    for joint, value in zip(machine.joints, target):
        if not joint.soft_min <= value <= joint.soft_max:
            raise RunRefused(f"{joint.name} to {value:.6f} m is outside its soft limits "
                             f"{joint.soft_min:.6g}..{joint.soft_max:.6g} m")
    try:
        p, v, a = sp.approach(machine.reserved(), start, target)     # within the rate's reserve: a hold may ramp
    except sp.SetpointError as exc:
        raise RunRefused(str(exc)) from None
    assembly = kin.joint_assembly_mode(geometry, start)
    tool = kin.forward(geometry, p, assembly)
    t = machine.motion.cycle_time * np.arange(len(p))
    apart = ~np.isfinite(tool).all(axis=1)
    if apart.any():
        k = int(np.argmax(apart))
        raise RunRefused(f"the move would pull the links apart at t = {t[k]:.3f} s (cycle {k}), joints "
                         f"{_joints(p[k])}: the tool cannot be there")
    parallel, serial = kin.singularity_distances(geometry, tool, p)
    for name, distance in (("parallel", parallel), ("serial", serial)):
        floor = min(margin, float(distance[0]))
        close = distance < floor
        if close.any():
            k = int(np.argmax(close))
            raise RunRefused(f"the move passes {distance[k]:.4f} from a {name} singularity at t = {t[k]:.3f} s "
                             f"(cycle {k}), joints {_joints(p[k])} (refused below {margin:g})")
    end = target[None]
    plan = Plan("move", np.zeros(1), tool[-1:], end, kin.kappa(geometry, tool[-1:], end), assembly,
                np.zeros(1, bool))
    stream = sp.Setpoints(machine.motion.cycle_time, p, v, a, len(p) - 1, plan, 1.0, 0.0)
    try:
        report = validate(stream, machine)
    except sp.SetpointError as exc:
        raise RunRefused(str(exc)) from None
    return stream, report.targets


def _joints(rho: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.4f}" for x in rho) + ") m"


def tool_pose(machine: Machine, xy: Sequence[float], table: float | None, optimal: bool,
              current: np.ndarray) -> np.ndarray:
    """The joints that put the tool at `xy` (table frame): with the table at `table`, where it is
    (None), or (`optimal`) where the job's objective, kappa, is best for that point."""
    xy = np.asarray(xy, dtype=float)[None]
    if optimal:
        rho1 = float(redundancy.per_point_optimum(machine, xy)[0])
        if not math.isfinite(rho1):
            raise RunRefused(f"no table position puts the tool at ({xy[0, 0]:g}, {xy[0, 1]:g}) m within the limits "
                             "and clear of the singularities")
    else:
        rho1 = float(current[0] if table is None else table)
    rho = kin.inverse(machine.geometry, xy, np.array([rho1]))[0]
    if not np.isfinite(rho).all():
        raise RunRefused(f"the tool cannot reach ({xy[0, 0]:g}, {xy[0, 1]:g}) m with the table at {rho1:g} m")
    return rho


def jog_pose(machine: Machine, axis: str, distance: float, current: np.ndarray) -> np.ndarray:
    """The actual pose with one joint `distance` (m) farther."""
    target = np.array(current, dtype=float)
    target[JOINT_NAMES.index(axis)] += distance
    return target


def move_to(machine: Machine, target_of: Callable[[np.ndarray], np.ndarray], *, interface: str, channel: str,
            log_dir: str | Path, what: str, progress=None, realtime: bool = True,
            simulated: SimulatedDrives | None = None) -> RunResult:
    """Move from the drives' actual pose to `target_of(pose)`: `run_stream` with `move_stream`.

    `what` says in the run's summary what was asked (e.g. "move --joints 0 0.7 0.7").
    """
    def prepare(pose: np.ndarray, ring, write, stop):
        target = target_of(pose)
        log.info("%s: from %s to %s", what, _joints(pose), _joints(target))
        return prepared_stream(*move_stream(machine, pose, target), ring, write, stop, machine)

    return run_stream(machine, prepare, interface=interface, channel=channel, log_dir=log_dir,
                      summary={"operation": what}, power_on=_power_on(machine), progress=progress,
                      realtime=realtime, simulated=simulated)


def _power_on(machine: Machine) -> np.ndarray:
    """Where simulated drives started here power up: the machine's home, else mid-travel."""
    return machine.home if machine.home is not None else (machine.lower + machine.upper) / 2


# ---------------------------------------------------------------- the bus, without a job
@contextmanager
def _drives(machine: Machine, interface: str, channel: str, simulated: SimulatedDrives | None,
            log_dir: str | Path | None = None, summary: dict | None = None, watchdog: bool = True):
    """The machine's `DriveGroup`, open on its bus (and simulated drives on the virtual bus),
    with a run log of the bus traffic and `summary` when `log_dir` is given."""
    with ExitStack() as stack:
        arguments = bus_arguments(machine, interface, channel)
        runlog = None
        if log_dir is not None:
            records, frames = CycleRecords(1), Ring(FRAME, CAPTURE_FRAMES)
            stack.callback(records.close)
            stack.callback(frames.close)
            runlog = RunLog(Path(log_dir), records)
            runlog.capture(frames, channel)
            header = {"machine": str(Path(machine.file).resolve()), "bus": arguments}
            stack.callback(lambda: runlog.close({**header, **(summary or {})}))     # as it is by then
        if interface == "virtual" and simulated is None:
            sims = SimulatedDrives(interface, channel, [d.node_id for d in machine.drives],
                                   positions=home_counts_of(machine, _power_on(machine)),
                                   eds=[d.eds for d in machine.drives])
            stack.enter_context(sims)
        elif simulated_here(machine, interface, channel):
            stack.enter_context(SimulatedDrivesProcess(interface, channel, [d.node_id for d in machine.drives],
                                                       positions=home_counts_of(machine, _power_on(machine)),
                                                       eds=[str(d.eds) for d in machine.drives]))
        bus = open_bus(arguments)
        if runlog is not None:
            bus = CapturedBus(bus, frames)
            runlog.start()
        stack.callback(bus.shutdown)
        group = drive_group(machine, bus, watchdog=watchdog)
        stack.enter_context(group)
        yield group


# ---------------------------------------------------------------- homing
def _meters(machine: Machine, axis: int, counts: int) -> float:
    """One drive's counts as its joint's position (m)."""
    drive = machine.drives[axis]
    return float(to_meters(np.array([counts]), drive.counts_per_meter, drive.sign, drive.offset)[0])


@dataclass(frozen=True)
class Homed:
    """One axis homed: where its drive says it is."""

    joint: str
    counts: int          # position actual value after homing
    position: float      # m


def homing_of(machine: Machine, axis: int) -> homing.Homing:
    """The machine file's homing of one drive, in the drive's counts."""
    drive, joint = machine.drives[axis], machine.joints[axis]
    h = drive.homing
    scale = drive.counts_per_meter
    offset = int(to_counts(np.array([h.position]), scale, drive.sign, drive.offset)[0])
    travel = int(math.ceil((joint.max - joint.min) * scale))
    timeout = HOMING_TIME_FACTOR * (joint.max - joint.min) / min(h.speeds) + HOMING_TIME_EXTRA
    return homing.Homing(h.method, offset, (round(h.speeds[0] * scale), round(h.speeds[1] * scale)),
                         round(h.acceleration * scale), travel, timeout)


def homing_axes(machine: Machine, axes: Sequence[str]) -> list[str]:
    """The axes to home, in the machine's homing order: `axes`, or every axis that homes."""
    for axis in axes:
        if axis not in JOINT_NAMES:
            raise RunRefused(f"unknown axis '{axis}': the axes are {', '.join(JOINT_NAMES)}")
        if axis not in machine.homing_order:
            raise RunRefused(f"{axis} has `homing: absolute` in {machine.file}: nothing to home")
    chosen = [a for a in machine.homing_order if not axes or a in axes]
    if not chosen:
        raise RunRefused(f"no drive of {machine.file} homes (every one is `homing: absolute`)")
    return chosen


def home_axes(machine: Machine, axes: Sequence[str] = (), *, interface: str, channel: str,
              log_dir: str | Path | None = None, simulated: SimulatedDrives | None = None,
              on_homed: Callable[[Homed], None] | None = None) -> list[Homed]:
    """Home `axes` (default: all that home) in the machine's `homing_order`; `RunFailed` on a fault.

    The drives are configured (NMT reset, nothing enabled), then each axis is homed alone
    while the others stay disabled; a homed axis whose position is outside its travel
    stops the rest. Whatever happens, every drive ends disabled.
    """
    chosen = homing_axes(machine, axes)
    summary = {"operation": "home " + " ".join(chosen), "outcome": "fault", "homed": []}
    with _drives(machine, interface, channel, simulated, log_dir, summary) as group:
        done: list[Homed] = []
        try:
            group.configure()
            for name in chosen:
                axis = JOINT_NAMES.index(name)
                joint = machine.joints[axis]
                counts = homing.home(group.drives[axis], homing_of(machine, axis))
                position = _meters(machine, axis, counts)
                homed = Homed(name, counts, position)
                done.append(homed)
                summary["homed"].append(asdict(homed))
                if not joint.min <= position <= joint.max:
                    raise RunFailed(f"{name} homed at {position:.6f} m, outside its travel {joint.min:g}..{joint.max:g} "
                                    f"m: check drives.{name}.homing")
                if on_homed is not None:
                    on_homed(homed)
            summary.update(outcome="completed")
        except DriveError as exc:
            summary["reason"] = str(exc)
            raise RunFailed(str(exc)) from None
        except RunFailed as exc:
            summary["reason"] = str(exc)
            raise
        finally:
            try:
                group.bring_down()
            except DriveError as exc:
                log.error("bring-down: %s", exc)
    return done


# ---------------------------------------------------------------- status
@dataclass(frozen=True)
class DriveStatus:
    """What one drive says about itself (None: it would not say)."""

    joint: str
    node_id: int
    nmt: str | None              # from its heartbeat
    state: str                   # CiA 402 state of the statusword, or why it is unknown
    statusword: int | None
    mode: int | None             # modes of operation display (0x6061)
    counts: int | None           # position actual value (0x6064)
    position: float | None       # m
    error_register: int | None   # 0x1001
    error_code: int | None       # 0x603F: the last error (EMCY) code
    referenced: str              # yes, no, absolute, or why it is unknown


@dataclass(frozen=True)
class MachineStatus:
    """Every drive's status and, when all gave their position, the pose they make."""

    drives: tuple[DriveStatus, ...]
    tool: tuple[float, float] | None       # m, C on the table (forward kinematics of the positions)
    assembly: int | None
    kappa: float | None
    parallel: float | None                 # singularity distances, as the margin measures them
    serial: float | None

    def as_dict(self) -> dict:
        return asdict(self)


def read_status(machine: Machine, *, interface: str, channel: str,
                simulated: SimulatedDrives | None = None) -> MachineStatus:
    """Every drive's state, by SDO and heartbeat, enabling nothing and resetting nothing.

    It produces no controller heartbeat (a drive that consumes one would fault when it
    stops). To learn whether a drive that homes is referenced it sets homing mode and
    back (0x6060), on a disabled drive only.
    """
    with _drives(machine, interface, channel, simulated, watchdog=False) as group:
        heard: dict[int, str] = {}
        for drive in group.drives:
            drive.node.nmt.add_heartbeat_callback(lambda state, n=drive.id: heard.__setitem__(n, state))
        drives = [_drive_status(machine, axis, drive) for axis, drive in enumerate(group.drives)]
        deadline = time.monotonic() + HEARTBEAT_WAIT * machine.bus.heartbeat_period
        while len(heard) < len(group.drives) and time.monotonic() < deadline:
            time.sleep(0.01)
    drives = [replace(d, nmt=ds.NMT_STATES.get(heard[d.node_id], f"0x{heard[d.node_id]:02X}")
                      if d.node_id in heard else None) for d in drives]
    if any(d.counts is None for d in drives):
        return MachineStatus(tuple(drives), None, None, None, None, None)
    rho = decode(machine, np.array([[d.counts for d in drives]]))
    assembly = kin.joint_assembly_mode(machine.geometry, rho)
    tool = kin.forward(machine.geometry, rho, assembly)
    if not np.isfinite(tool).all():
        return MachineStatus(tuple(drives), None, None, None, None, None)
    parallel, serial = kin.singularity_distances(machine.geometry, tool, rho)
    return MachineStatus(tuple(drives), (float(tool[0, 0]), float(tool[0, 1])), assembly,
                         float(kin.kappa(machine.geometry, tool, rho)[0]), float(parallel[0]), float(serial[0]))


def _drive_status(machine: Machine, axis: int, drive: Cia402Drive) -> DriveStatus:
    joint, config = machine.joints[axis], machine.drives[axis]
    values = dict.fromkeys(("statusword", "mode", "counts", "error_register", "error_code"))
    for name, entry in (("statusword", ds.STATUSWORD), ("mode", ds.MODES_OF_OPERATION_DISPLAY),
                        ("counts", ds.POSITION_ACTUAL_VALUE), ("error_register", ds.ERROR_REGISTER),
                        ("error_code", ds.ERROR_CODE)):
        try:
            values[name] = drive.read(entry) if drive.has(entry) else None
        except DriveError as exc:             # a drive that does not answer is not asked again
            log.warning("%s", exc)
            break
    statusword = values["statusword"]
    state = ds.state_of(statusword) if statusword is not None else "no answer"
    counts = values["counts"]
    position = None if counts is None else _meters(machine, axis, counts)
    if config.homing is None:
        referenced = "absolute"
    elif statusword is None:
        referenced = "unknown (no answer)"
    elif state in ("OPERATION ENABLED", "QUICK STOP ACTIVE"):
        referenced = "unknown (enabled)"
    else:
        mode = values["mode"]
        try:
            referenced = "yes" if homing.attained(drive, restore=mode or None) else "no"
        except DriveError as exc:
            referenced = f"unknown ({exc.detail})"
    return DriveStatus(joint.name, config.node_id, None, state, statusword, values["mode"], counts, position,
                       values["error_register"], values["error_code"], referenced)


# ---------------------------------------------------------------- fault reset
@dataclass(frozen=True)
class Reset:
    """One drive's fault reset: its state and error before, its state after."""

    joint: str
    before: str            # CiA 402 state before
    error_code: int        # 0x603F before the reset (0: none, or the drive has no 0x603F)
    after: str             # CiA 402 state after


def reset_faults(machine: Machine, axes: Sequence[str] = (), *, interface: str, channel: str,
                 simulated: SimulatedDrives | None = None) -> list[Reset]:
    """The fault reset edge (controlword 0, then bit 7) on each of `axes` (default all) in FAULT.

    Nothing else is changed: a drive not in FAULT is left as it is, and none is enabled.
    """
    for axis in axes:
        if axis not in JOINT_NAMES:
            raise RunRefused(f"unknown axis '{axis}': the axes are {', '.join(JOINT_NAMES)}")
    chosen = [n for n in JOINT_NAMES if not axes or n in axes]
    results = []
    with _drives(machine, interface, channel, simulated, watchdog=False) as group:
        for name in chosen:
            drive = group.drives[JOINT_NAMES.index(name)]
            try:
                before = drive.state()
                code = drive.read(ds.ERROR_CODE) if drive.has(ds.ERROR_CODE) else 0
                if before == 'FAULT':
                    for controlword in ds.ENABLE_PATH['FAULT']:
                        drive.write(ds.CONTROLWORD, controlword)
                after = _settled(drive, before)
            except DriveError as exc:
                raise RunFailed(str(exc)) from None
            results.append(Reset(name, before, code, after))
    return results


def _settled(drive: Cia402Drive, before: str, wait: float = 0.5) -> str:
    """The drive's state once it has left FAULT (or `wait` s have passed)."""
    deadline = time.monotonic() + wait
    state = drive.state()
    while before == 'FAULT' and state == 'FAULT' and time.monotonic() < deadline:
        time.sleep(0.01)
        state = drive.state()
    return state


def error_name(code: int | None) -> str:
    """An EMCY / 0x603F code as the drive layer names it."""
    if code is None:
        return "unknown"
    return f"0x{code:04X} ({ds.EMCY_NAMES.get(code, 'manufacturer or device specific')})"

