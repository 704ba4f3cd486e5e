"""The machine file: geometry, joint limits, drives, bus and motion settings, checked whole.

Everything downstream takes a `Machine`; nothing else reads the machine YAML. Joints are
always ordered (table, slider_a, slider_b), matching rho = (rho1, rho2, rho3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orthoglide.config.limits import MIN_CYCLE_TIME
from orthoglide.config.yamlfile import ConfigError, Section, load_section
from orthoglide.drivers import cia402
from orthoglide.drivers.scaling import ScalingError, to_counts
from orthoglide.model.kinematics import Geometry, unit
from orthoglide.model.path import Blend

JOINT_NAMES = ("table", "slider_a", "slider_b")
DEFAULT_WAYPOINT_INTERVAL = 0.005     # s, when the file does not say: rounded to whole cycles
#: the rule for a drive's scale: path_tolerance must span at least this many counts of
#: every drive, so that rounding to counts (half a count per joint) uses a small part of it
COUNTS_PER_PATH_TOLERANCE = 10


DEFAULT_SOFT_MARGIN = 10e-6   # m: soft limits this far inside the travel (see `Joint`)


@dataclass(frozen=True)
class Joint:
    """Travel and dynamic limits of one axis, in metres and seconds.

    `min` and `max` are the hard travel: no setpoint ever leaves it (the validation checks
    it exactly). The planner keeps every pose within the soft limits, `soft_margin` inside
    the travel, as LinuxCNC keeps its soft limits inside the machine's: the setpoint
    stage's interpolation between planned poses may pass a soft limit by a few tens of
    nanometres where a pose sits on it, never the travel.
    """

    name: str
    min: float
    max: float
    max_velocity: float
    max_acceleration: float
    max_jerk: float
    soft_margin: float = DEFAULT_SOFT_MARGIN

    @property
    def soft_min(self) -> float:
        return self.min + self.soft_margin

    @property
    def soft_max(self) -> float:
        return self.max - self.soft_margin


@dataclass(frozen=True)
class Drive:
    """How one axis is reached on the bus and how metres become drive counts."""

    name: str
    node_id: int
    counts_per_meter: float
    sign: int
    offset: float            # metres: the joint position at which the drive reads zero counts
    following_error: float   # metres: largest |actual - commanded| before the job stops


@dataclass(frozen=True)
class Bus:
    """Which CAN bus to use and how much of it the job may take."""

    interface: str
    channel: str
    bitrate: int
    load_ceiling: float
    heartbeat_period: float
    feedback_timeout_cycles: int


@dataclass(frozen=True)
class Motion:
    """Settings shared by the planner and the setpoint stage."""

    cycle_time: float
    waypoint_interval: float
    path_tolerance: float
    singularity_margin: float
    max_path_acceleration: float
    max_path_jerk: float
    blend_tolerance: float = 20e-6      # m: G64 P (and Q) where a program gives none
    engage_z: float = 0.0               # m: a program's Z at or below this is the tool cutting

    @property
    def blend(self) -> Blend:
        return Blend(self.blend_tolerance, self.blend_tolerance)


@dataclass(frozen=True)
class Machine:
    """A whole, validated machine file."""

    file: str
    geometry: Geometry
    joints: tuple[Joint, Joint, Joint]
    drives: tuple[Drive, Drive, Drive]
    bus: Bus
    motion: Motion
    home: np.ndarray | None = None   # (3,) m: where the machine rests between jobs, if known

    @property
    def lower(self) -> np.ndarray:
        return np.array([j.min for j in self.joints])

    @property
    def upper(self) -> np.ndarray:
        return np.array([j.max for j in self.joints])

    @property
    def soft_lower(self) -> np.ndarray:
        return np.array([j.soft_min for j in self.joints])

    @property
    def soft_upper(self) -> np.ndarray:
        return np.array([j.soft_max for j in self.joints])

    @property
    def max_velocity(self) -> np.ndarray:
        return np.array([j.max_velocity for j in self.joints])

    @property
    def max_acceleration(self) -> np.ndarray:
        return np.array([j.max_acceleration for j in self.joints])

    @property
    def max_jerk(self) -> np.ndarray:
        return np.array([j.max_jerk for j in self.joints])

    @property
    def limits(self) -> np.ndarray:
        """(3, 3): max velocity, acceleration and jerk (rows) of each joint (columns)."""
        return np.array([self.max_velocity, self.max_acceleration, self.max_jerk])


def _axis(section: Section, key: str) -> tuple[np.ndarray, np.ndarray]:
    axis = section.section(key)
    origin = np.array(axis.vector("origin", 2))
    direction = axis.number("direction_deg", min=-360.0, max=360.0, unit="degrees")
    axis.done()
    return origin, unit(direction)


def _geometry(root: Section) -> Geometry:
    geo = root.section("geometry")
    links = geo.vector("link_lengths", 2, check=lambda i, v: None if v > 0 else
                       f"item {i + 1} must be > 0 m, got {v:g}")
    a0, ua = _axis(geo, "slider_a")
    b0, ub = _axis(geo, "slider_b")
    t0, ut = _axis(geo, "table")
    mode = geo.vector("working_mode", 2, (1.0, 1.0), check=lambda i, v: None if v in (1.0, -1.0) else
                      f"item {i + 1} must be 1 or -1, got {v:g}")
    geo.done()
    return Geometry(links[0], links[1], a0, ua, b0, ub, t0, ut, (int(mode[0]), int(mode[1])))


def _joints(root: Section) -> tuple[Joint, ...]:
    joints = root.section("joints")
    result = []
    for name in JOINT_NAMES:
        j = joints.section(name)
        low = j.number("min", unit="m")
        high = j.number("max", unit="m")
        if not low < high:
            raise j.error("min", f"must be < max ({high:g} m), got {low:g}")
        result.append(Joint(
            name, low, high,
            j.number("max_velocity", above=0.0, unit="m/s"),
            j.number("max_acceleration", above=0.0, unit="m/s^2"),
            j.number("max_jerk", above=0.0, unit="m/s^3"),
            j.number("soft_margin", DEFAULT_SOFT_MARGIN, min=0.0, max=(high - low) / 4, unit="m"),
        ))
        j.done()
    joints.done()
    return tuple(result)


def _drives(root: Section) -> tuple[Drive, ...]:
    drives = root.section("drives")
    result = []
    for name in JOINT_NAMES:
        d = drives.section(name)
        result.append(Drive(
            name,
            d.integer("node_id", min=1, max=127),
            d.number("counts_per_meter", above=0.0),
            _sign(d),
            d.number("offset", 0.0, unit="m"),
            d.number("following_error", above=0.0, unit="m"),
        ))
        d.done()
    for key in drives.data:
        if key not in JOINT_NAMES:
            raise drives.error(str(key), f"unknown drive: the machine has exactly the drives "
                               f"{', '.join(JOINT_NAMES)}")
    ids = [d.node_id for d in result]
    for i, drive in enumerate(result):
        if ids.index(drive.node_id) != i:
            raise drives.section(drive.name).error("node_id", f"{drive.node_id} is already used by "
                                                   f"{result[ids.index(drive.node_id)].name}")
    drives.done()
    return tuple(result)


def _sign(section: Section) -> int:
    sign = section.integer("sign", 1)
    if sign not in (1, -1):
        raise section.error("sign", f"must be 1 or -1, got {sign}")
    return sign


def _bus(root: Section) -> Bus:
    bus = root.section("bus", None)
    result = Bus(
        bus.string("interface", "virtual", choices=("virtual", "socketcan")),
        bus.string("channel", "orthoglide"),
        bus.integer("bitrate", 1_000_000, min=10_000, max=1_000_000),
        bus.number("load_ceiling", 0.70, above=0.0, max=1.0),
        _heartbeat_period(bus),
        bus.integer("feedback_timeout_cycles", 5, min=1, max=1_000_000),
    )
    bus.done()
    return result


def _heartbeat_period(bus: Section) -> float:
    """The drives' heartbeat period, which 0x1017 carries as whole milliseconds (u16)."""
    most = (1 << cia402.PRODUCER_HEARTBEAT_TIME.bits) - 1
    period = bus.number("heartbeat_period", 0.1, above=0.0, unit="s")
    if not 1 <= round(period * 1000) <= most:
        raise bus.error("heartbeat_period", f"must be 0.001..{most / 1000:g} s (0x1017 holds 1..{most} ms), "
                        f"got {period:g} s")
    return period


def _motion(root: Section) -> Motion:
    motion = root.section("motion", None)
    cycle = motion.number("cycle_time", 0.001, min=MIN_CYCLE_TIME, max=0.1, unit="s")
    try:
        cia402.interpolation_period(cycle)
    except ValueError:
        raise motion.error("cycle_time", f"0x60C2 cannot express {cycle:g} s: it must be n * 10^-k s "
                           "with n 1..255 and k 0..6, e.g. 0.001 or 0.0025") from None
    if "waypoint_interval" in motion:
        waypoint = motion.number("waypoint_interval", above=0.0, max=1.0, unit="s")
    else:                   # the default follows the cycle: the whole number of cycles nearest 5 ms
        waypoint = max(1, round(DEFAULT_WAYPOINT_INTERVAL / cycle)) * cycle
    ratio = waypoint / cycle
    if abs(ratio - round(ratio)) > 1e-9 * ratio:
        near = sorted({max(1, math.floor(ratio)), math.ceil(ratio)})
        raise motion.error("waypoint_interval", f"must be a whole number of cycles ({cycle:g} s), got "
                           f"{waypoint:g} s: set {' or '.join(f'{n * cycle:g}' for n in near)} s "
                           "(or leave it out)")
    result = Motion(
        cycle, waypoint,
        motion.number("path_tolerance", 10e-6, above=0.0, unit="m"),
        motion.number("singularity_margin", 0.02, min=0.0, max=1.0),
        motion.number("max_path_acceleration", 2.0, above=0.0, unit="m/s^2"),
        motion.number("max_path_jerk", 50.0, above=0.0, unit="m/s^3"),
        motion.number("blend_tolerance", 20e-6, min=0.0, max=0.01, unit="m"),
        motion.number("engage_z", 0.0, min=-1.0, max=1.0, unit="m"),
    )
    motion.done()
    return result


def load_machine(path: str | Path) -> Machine:
    """Read and check a machine file; raises `ConfigError` naming file, line and key."""
    root = load_section(path)
    joints = _joints(root)
    machine = Machine(str(path), _geometry(root), joints, _drives(root), _bus(root), _motion(root),
                      _home(root, joints))
    _check_encoding(root, machine)
    root.done()
    return machine


def _check_encoding(root: Section, machine: Machine) -> None:
    """What bring-up and encoding will enforce, refused here with its key: every position
    of the travel in int32 counts, the following-error window in 0x6065 (u32, below the
    value that switches the drive's check off, and at least a count), and a scale fine
    enough for `path_tolerance` (`COUNTS_PER_PATH_TOLERANCE`)."""
    drives = root.section("drives")
    tolerance = machine.motion.path_tolerance
    for joint, drive in zip(machine.joints, machine.drives):
        section = drives.section(drive.name)
        try:
            to_counts(np.array([joint.min, joint.max]), drive.counts_per_meter, drive.sign, drive.offset)
        except ScalingError:
            ends = [drive.sign * (x - drive.offset) * drive.counts_per_meter for x in (joint.min, joint.max)]
            raise section.error("counts_per_meter", f"the travel {joint.min:g}..{joint.max:g} m is "
                                f"{min(ends):.6g}..{max(ends):.6g} counts, outside int32 (offset {drive.offset:g} m): "
                                "counts_per_meter or offset is wrong") from None
        window = round(drive.following_error * drive.counts_per_meter)
        if not 1 <= window < cia402.FOLLOWING_ERROR_WINDOW_OFF:
            raise section.error("following_error", f"is {window} counts: 0x6065 takes 1.."
                                f"{cia402.FOLLOWING_ERROR_WINDOW_OFF - 1} counts "
                                f"({cia402.FOLLOWING_ERROR_WINDOW_OFF} switches the check off)")
        if tolerance * drive.counts_per_meter < COUNTS_PER_PATH_TOLERANCE:
            raise section.error("counts_per_meter", f"one count is {1 / drive.counts_per_meter:.3g} m: "
                                f"motion.path_tolerance ({tolerance:g} m) must span at least "
                                f"{COUNTS_PER_PATH_TOLERANCE} counts, so counts_per_meter must be >= "
                                f"{COUNTS_PER_PATH_TOLERANCE / tolerance:g}")


def _home(root: Section, joints: tuple[Joint, ...]) -> np.ndarray | None:
    def inside(i: int, value: float) -> str | None:
        j = joints[i]
        return None if j.min <= value <= j.max else f"{j.name} at {value:g} m is outside {j.min:g}..{j.max:g} m"

    home = root.vector("home", 3, None, check=inside)
    return None if home is None else np.array(home)


__all__ = ["Machine", "Joint", "Drive", "Bus", "Motion", "JOINT_NAMES", "load_machine", "ConfigError"]
