"""The machine file: geometry, joint limits, drives, bus and motion settings, checked whole.

Everything downstream takes a `Machine`; nothing else reads the machine YAML. Joints are
always ordered (table, slider_a, slider_b), matching rho = (rho1, rho2, rho3).
"""

from __future__ import annotations

import difflib
import functools
import math
import os
import stat
from dataclasses import dataclass, field, replace
from pathlib import Path

import can
import numpy as np

from orthoglide.config.limits import MAX_FILE_BYTES, MIN_CYCLE_TIME
from orthoglide.config.yamlfile import ConfigError, Section, load_section
from orthoglide.drivers import EDS_PATH, cia402
from orthoglide.drivers import eds as edsfile
from orthoglide.drivers import homing as drive_homing
from orthoglide.drivers.drive import NMT_RESETS, DriveError, csp_layouts, watchdog_configuration
from orthoglide.drivers.feedback import HEARTBEAT_TIMEOUT_PERIODS
from orthoglide.drivers.outputs import DIGITAL_OUTPUTS, EVENT_SIGNALS, SIGNALS, Output, output_entry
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
class Homing:
    """How a drive with an incremental encoder is referenced (CiA 402 homing mode), in metres."""

    method: int                      # 0x6098, one of cia402.HOMING_METHODS
    position: float                  # m: the joint's position at the home point (0x607C, as counts)
    speeds: tuple[float, float]      # m/s: search for the switch, search for zero (0x6099)
    acceleration: float              # m/s^2 (0x609A)


@dataclass(frozen=True)
class Drive:
    """How one axis is reached on the bus and how metres become drive counts."""

    name: str
    node_id: int
    counts_per_meter: float
    sign: int
    offset: float            # metres: the joint position at which the drive reads zero counts
    following_error: float   # metres: largest |actual - commanded| before the job stops
    eds: str = str(EDS_PATH)  # the drive's EDS or DCF (checked for CSP when the file is read)
    fatal_status_mask: int = 0   # statusword bits that stop the job when the drive sets them
    rpdo_bytes: int = 6      # RPDO1 (controlword, target position) and TPDO1 (statusword,
    tpdo_bytes: int = 6      # position actual value) payloads, as the drive's EDS types them
    homing: Homing | None = None   # None: `homing: absolute`, the position is trusted as it is
    quick_stop_deceleration: float | None = None   # m/s^2 (0x6085): an E-stop's ramp; None: the joint's
                                                   # max_acceleration, where the drive has 0x6085


@dataclass(frozen=True)
class ToolOutput:
    """One tool signal wired to an output bit, and how long the motion holds after it changes
    (a spindle's spin-up, a coolant valve's opening)."""

    output: Output
    settle: float = 0.0      # s


@dataclass(frozen=True)
class Bus:
    """Which CAN bus to use and how much of it the job may take."""

    interface: str
    channel: str
    bitrate: int
    load_ceiling: float
    heartbeat_period: float
    feedback_timeout_cycles: int
    options: dict = field(default_factory=dict)    # more keyword arguments for can.Bus
    controller_node_id: int | None = None           # the controller's heartbeat, None: none
    controller_heartbeat_period: float = 0.1        # s; each drive consumes it (0x1016)
    nmt_reset: str = "communication"                # at bring-up: communication, node or none
    simulated_drives: bool = False                  # on the local bus, `run` starts simulated drives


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
    rate_reserve: float = 0.2           # of the joints' acceleration and jerk, kept for hold and override ramps
    max_override: float = 1.5           # the feed override's ceiling (the job's own limits may lower it)

    @property
    def blend(self) -> Blend:
        return Blend(self.blend_tolerance, self.blend_tolerance)


@dataclass(frozen=True)
class Servo:
    """How this computer runs the servo loop: its core's idle states and its clock's busy tail."""

    keep_core_awake: bool = False      # the servo's core kept out of its halting idle states while it runs
    busy_tail: float | None = None     # s, spun before each deadline; None: the clock's for the core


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
    homing_order: tuple[str, ...] = ()   # the joints that need homing, in the order they home
    outputs: tuple[ToolOutput, ...] = ()  # where the tool events go; none: they are logged only
    servo: Servo = Servo()

    def settle_time(self, kind: str) -> float:
        """s the motion holds after a tool event of `kind` for the outputs it switches."""
        signals = {signal for signal, _ in EVENT_SIGNALS.get(kind, ())}
        return max((o.settle for o in self.outputs if o.output.signal in signals), default=0.0)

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

    def reserved(self) -> Machine:
        """The machine whose acceleration and jerk limits the stream is generated at: the rest,
        `motion.rate_reserve` of them, is the hold and override ramps' (`orthoglide.stream.rate`)."""
        keep = 1.0 - self.motion.rate_reserve
        return replace(self, joints=tuple(replace(j, max_acceleration=j.max_acceleration * keep,
                                                  max_jerk=j.max_jerk * keep) for j in self.joints))

    @property
    def quick_stop_time(self) -> float:
        """s: the longest an E-stop's quick stop ramp can take, from a joint's max velocity
        (a drive with its own ramp counted at its joint's max acceleration)."""
        return max(j.max_velocity / (d.quick_stop_deceleration or j.max_acceleration)
                   for j, d in zip(self.joints, self.drives))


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


def _drives(root: Section, joints: tuple[Joint, ...]) -> tuple[Drive, ...]:
    drives = root.section("drives")
    result = []
    for name, joint in zip(JOINT_NAMES, joints):
        d = drives.section(name)
        node_id = d.integer("node_id", min=1, max=127)
        eds, rpdo_bytes, tpdo_bytes = _eds(d, node_id)
        homing = _homing(d, joint, node_id, eds)
        result.append(Drive(
            name,
            node_id,
            d.number("counts_per_meter", above=0.0),
            _sign(d),
            d.number("offset", 0.0, unit="m"),
            d.number("following_error", above=0.0, unit="m"),
            eds, _fatal_status_mask(d), rpdo_bytes, tpdo_bytes, homing,
            _quick_stop_deceleration(d, joint, node_id, eds),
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


#: Statusword bits a machine file may mark fatal: the warning (7), the manufacturer's (8, 14,
#: 15), 10 and internal limit active (11). The state bits, bit 13 (following error) and
#: the bits set in normal operation (4 voltage enabled, 9 remote, 12 following the target)
#: are checked by the loop anyway.
FATAL_STATUS_BITS = (7, 8, 10, 11, 14, 15)


def _fatal_status_mask(section: Section) -> int:
    """`fatal_statusword_bits: [7, 11]`: the loop stops the job when the drive sets one."""
    bits = section.raw("fatal_statusword_bits", [])
    if not isinstance(bits, list):
        raise section.error("fatal_statusword_bits", "must be a list of bit numbers, e.g. [7, 11]")
    mask = 0
    for bit in bits:
        if isinstance(bit, bool) or bit not in FATAL_STATUS_BITS:
            raise section.error("fatal_statusword_bits", f"bit {bit!r} cannot be marked fatal: the bits that can are "
                                f"{', '.join(map(str, FATAL_STATUS_BITS))} (the state and bit 13 are always checked)")
        mask |= 1 << bit
    return mask


#: A drive's own velocity and acceleration units (CiA 402 "SI unit velocity / acceleration"):
#: the project's drive, in counts, has neither, so they are not among `cia402`'s objects.
SI_UNIT_VELOCITY = cia402.Entry(0x60A9, 0, 32)
SI_UNIT_ACCELERATION = cia402.Entry(0x60AA, 0, 32)


def _homing(section: Section, joint: Joint, node_id: int, eds: str) -> Homing | None:
    """`homing: absolute` (the default) or `{method, position, speeds, acceleration}`, each
    within the joint's travel and limits, on a drive whose EDS has homing mode."""
    value = section.raw("homing", "absolute")
    if value == "absolute":
        return None
    if not isinstance(value, dict):
        raise section.error("homing", "must be `absolute` or {method, position, speeds, acceleration}, "
                            f"got {value!r}")
    h = section.section("homing")
    method = h.integer("method")
    if method not in cia402.HOMING_METHODS:
        raise h.error("method", f"{method} is not a homing method the controller knows: "
                      f"{', '.join(map(str, cia402.HOMING_METHODS))} (or give `homing: absolute`)")
    position = h.number("position", unit="m")
    if not joint.min <= position <= joint.max:
        raise h.error("position", f"{position:g} m is outside the travel of {joint.name} "
                      f"{joint.min:g}..{joint.max:g} m: the home point is on the axis")
    speeds = h.vector("speeds", 2, check=lambda i, v: None if 0 < v <= joint.max_velocity else
                      f"item {i + 1} must be > 0 and at most max_velocity ({joint.max_velocity:g} m/s), got {v:g}")
    acceleration = h.number("acceleration", above=0.0, max=joint.max_acceleration, unit="m/s^2")
    od = _object_dictionary(*_version(eds))
    try:
        drive_homing.check_objects(od, node_id, Path(eds).name)
    except DriveError as exc:
        raise section.error("homing", f"drive {node_id} cannot home: {exc.detail}") from None
    own = [f"0x{e.index:04X}" for e in (SI_UNIT_VELOCITY, SI_UNIT_ACCELERATION) if edsfile.has(od, e)]
    if own:
        raise section.error("homing", f"drive {node_id}'s EDS {Path(eds).name} gives speeds and accelerations in "
                            f"units of its own ({', '.join(own)}), which the controller cannot convert m/s to (it "
                            "writes 0x6099 and 0x609A in counts): home it with its own tools and give `homing: absolute`")
    h.done()
    return Homing(method, position, (speeds[0], speeds[1]), acceleration)


def quick_stop_counts(drive: Drive) -> int | None:
    """The drive's quick stop deceleration in counts/s^2 (0x6085), None: the drive's own."""
    if drive.quick_stop_deceleration is None:
        return None
    return round(drive.quick_stop_deceleration * drive.counts_per_meter)


def _quick_stop_deceleration(section: Section, joint: Joint, node_id: int, eds: str) -> float | None:
    """`quick_stop_deceleration` (m/s^2, 0x6085, written in counts/s^2), by default the joint's
    max_acceleration; None (the drive's own ramp) where the drive has no 0x6085, or declares
    accelerations in units of its own (0x60AA, e.g. maxon's rpm/s), and none is asked for."""
    od = _object_dictionary(*_version(eds))
    has_object = edsfile.has(od, cia402.QUICK_STOP_DECELERATION)
    own_units = edsfile.has(od, SI_UNIT_ACCELERATION)
    if "quick_stop_deceleration" not in section:
        return joint.max_acceleration if has_object and not own_units else None
    deceleration = section.number("quick_stop_deceleration", above=0.0, unit="m/s^2")
    if not has_object:
        raise section.error("quick_stop_deceleration", f"drive {node_id}'s EDS {Path(eds).name} has no "
                            "quick stop deceleration (0x6085): the drive's own ramp is all an E-stop can use")
    if own_units:
        raise section.error("quick_stop_deceleration", f"drive {node_id}'s EDS {Path(eds).name} gives accelerations "
                            "in units of its own (0x60AA), which the controller cannot convert m/s^2 to: leave "
                            "the key out and set the drive's quick stop ramp (0x6085) with its own tools")
    return deceleration


def _version(path: str) -> tuple[str, int, int]:
    info = os.stat(path)
    return path, info.st_mtime_ns, info.st_size


def _homing_order(root: Section, drives: tuple[Drive, ...]) -> tuple[str, ...]:
    """`homing_order: [slider_a, slider_b, table]`: every drive that homes, once, in the order
    that keeps the table and the sliders clear of each other; required when one homes."""
    homed = [d.name for d in drives if d.homing is not None]
    if "homing_order" not in root:
        if homed:
            raise root.error("drives", f"{', '.join(homed)} home{'s' if len(homed) == 1 else ''}: give "
                             "homing_order, the order in which the axes home (e.g. [slider_a, slider_b, table])")
        root.raw("homing_order", None)
        return ()
    order = root.raw("homing_order")
    if not isinstance(order, list) or not all(isinstance(n, str) for n in order):
        raise root.error("homing_order", "must be a list of joint names, e.g. [slider_a, slider_b, table]")
    for name in order:
        if name not in JOINT_NAMES:
            raise root.error("homing_order", f"unknown joint '{name}': the joints are {', '.join(JOINT_NAMES)}")
        if order.count(name) > 1:
            raise root.error("homing_order", f"{name} is listed twice")
        if name not in homed:
            raise root.error("homing_order", f"{name} has no homing (it is absolute): nothing to home")
    missing = [n for n in homed if n not in order]
    if missing:
        raise root.error("homing_order", f"{', '.join(missing)} must home too: list every drive with homing")
    return tuple(order)


def _eds(section: Section, node_id: int) -> tuple[str, int, int]:
    """The drive's EDS (relative to the machine file; default the project's), checked for CSP
    now, so that `check` refuses what bring-up would: (path, RPDO1 bytes, TPDO1 bytes)."""
    if "eds" not in section:
        section.raw("eds", None)
        path = written = Path(EDS_PATH)
    else:
        written = section.string("eds")
        path = Path(section.file).parent / written
    try:
        info = os.stat(path)
    except OSError as exc:
        raise section.error("eds", f"{written}: "
                            + ("file not found" if isinstance(exc, FileNotFoundError) else exc.strerror)) from None
    if not stat.S_ISREG(info.st_mode) or info.st_size > MAX_FILE_BYTES:
        raise section.error("eds", f"{written}: not a regular file of at most {MAX_FILE_BYTES // 2**20} MiB")
    try:
        od = _object_dictionary(str(path), info.st_mtime_ns, info.st_size)
        rpdo, tpdo = csp_layouts(od, node_id, path.name)
    except edsfile.EdsError as exc:
        raise section.error("eds", str(exc)) from None
    except DriveError as exc:
        raise section.error("eds", f"drive {node_id} cannot run in CSP: {exc.detail}") from None
    return str(path), rpdo.nbytes, tpdo.nbytes


@functools.lru_cache(maxsize=16)
def _object_dictionary(path: str, mtime_ns: int, size: int):
    """An EDS read once per version of the file (three drives often share one)."""
    return edsfile.load(path, 1)


def _sign(section: Section) -> int:
    sign = section.integer("sign", 1)
    if sign not in (1, -1):
        raise section.error("sign", f"must be 1 or -1, got {sign}")
    return sign


def _bus(root: Section, drives: tuple[Drive, ...]) -> Bus:
    bus = root.section("bus", None)
    result = Bus(
        bus.string("interface", "virtual", choices=tuple(sorted(can.interfaces.VALID_INTERFACES))),
        _channel(bus),
        bus.integer("bitrate", 1_000_000, min=10_000, max=1_000_000),
        bus.number("load_ceiling", 0.70, above=0.0, max=1.0),
        _heartbeat_period(bus),
        bus.integer("feedback_timeout_cycles", 5, min=1, max=1_000_000),
        _options(bus),
        _controller_node_id(bus, drives),
        bus.number("controller_heartbeat_period", 0.1, above=0.0, unit="s"),
        bus.string("nmt_reset", "communication", choices=tuple(NMT_RESETS)),
        bus.boolean("simulated_drives", False),
    )
    try:
        watchdog_configuration(result.controller_node_id, HEARTBEAT_TIMEOUT_PERIODS * result.controller_heartbeat_period)
    except ValueError:
        raise bus.error("controller_heartbeat_period", f"the drives consume it with {HEARTBEAT_TIMEOUT_PERIODS} "
                        f"periods in 0x1016 (1..65535 ms): it must be 0.001..{65.535 / HEARTBEAT_TIMEOUT_PERIODS:g} s, "
                        f"got {result.controller_heartbeat_period:g} s") from None
    bus.done()
    return result


def _channel(bus: Section) -> str | int:
    """A name (can0, PCAN_USBBUS1) or a number (Kvaser's, Vector's channel 0)."""
    value = bus.raw("channel", "orthoglide")
    if isinstance(value, bool) or not isinstance(value, (str, int)) or value == "":
        raise bus.error("channel", f"must be a channel name or number, got {value!r}")
    return value


def _options(bus: Section) -> dict:
    """`options:` more keyword arguments for python-can's `can.Bus` (e.g. PCAN's `fd`, slcan's `tty_baudrate`)."""
    options = bus.section("options", None)
    result = {}
    for key, value in options.data.items():
        options.raw(key)
        if key in ("interface", "channel", "bitrate"):
            raise options.error(str(key), f"set bus.{key} itself, not in options")
        if not isinstance(key, str) or not key.isidentifier():
            raise options.error(str(key), "must be a python-can keyword argument name")
        if not (value is None or isinstance(value, (str, int, float, bool, list))):
            raise options.error(str(key), "must be a number, a string, true/false or a list")
        result[key] = value
    return result


def _controller_node_id(bus: Section, drives: tuple[Drive, ...]) -> int | None:
    """The node id of the controller's heartbeat, which every drive watches; none if absent."""
    if "controller_node_id" not in bus:
        bus.raw("controller_node_id", None)
        return None
    node_id = bus.integer("controller_node_id", min=1, max=127)
    for drive in drives:
        if drive.node_id == node_id:
            raise bus.error("controller_node_id", f"{node_id} is drive {drive.name}'s node id")
    return node_id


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
        motion.number("rate_reserve", 0.2, above=0.0, max=0.9),
        motion.number("max_override", 1.5, min=1.0, max=10.0),
    )
    motion.done()
    return result


def _servo(root: Section, cycle_time: float) -> Servo:
    servo = root.section("servo", None)
    result = Servo(servo.boolean("keep_core_awake", False),
                   servo.number("busy_tail", None, min=0.0, max=cycle_time / 2, unit="s"))
    servo.done()
    return result


def load_machine(path: str | Path) -> Machine:
    """Read and check a machine file; raises `ConfigError` naming file, line and key."""
    root = load_section(path)
    joints = _joints(root)
    drives = _drives(root, joints)
    motion = _motion(root)
    machine = Machine(str(path), _geometry(root), joints, drives, _bus(root, drives), motion,
                      _home(root, joints), _homing_order(root, drives), _outputs(root, drives),
                      _servo(root, motion.cycle_time))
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
        if drive.quick_stop_deceleration is not None and not 1 <= quick_stop_counts(drive) <= 0xFFFFFFFF:
            raise section.error("quick_stop_deceleration", f"is {quick_stop_counts(drive)} counts/s^2: "
                                "0x6085 takes 1..4294967295")
        if tolerance * drive.counts_per_meter < COUNTS_PER_PATH_TOLERANCE:
            raise section.error("counts_per_meter", f"one count is {1 / drive.counts_per_meter:.3g} m: "
                                f"motion.path_tolerance ({tolerance:g} m) must span at least "
                                f"{COUNTS_PER_PATH_TOLERANCE} counts, so counts_per_meter must be >= "
                                f"{COUNTS_PER_PATH_TOLERANCE / tolerance:g}")


def _outputs(root: Section, drives: tuple[Drive, ...]) -> tuple[ToolOutput, ...]:
    """`outputs: {spindle: {node_id, object, bit, settle}, ...}`: each signal a bit of a drive's
    digital outputs (0x60FE:1, bits 16..31, the physical outputs; bit 0 is the brake) or of a
    CiA 401 node's output block (0x6200:n, bits 0..7), no bit wired twice."""
    if "outputs" not in root:
        return ()
    section = root.section("outputs")
    by_node = {d.node_id: d for d in drives}
    result, wired = [], {}
    for signal in section.data:
        if signal not in SIGNALS:
            close = difflib.get_close_matches(str(signal), SIGNALS, n=1)
            raise section.error(str(signal), "unknown signal" + (f" (did you mean '{close[0]}'?)" if close else "")
                                + f": the signals are {', '.join(SIGNALS)}")
        o = section.section(signal)
        node_id = o.integer("node_id", min=1, max=127)
        name = o.string("object")
        try:
            entry = output_entry(name)
        except ValueError as exc:
            raise o.error("object", str(exc)) from None
        drive = by_node.get(node_id)
        if entry == DIGITAL_OUTPUTS:
            if drive is None:
                raise o.error("node_id", f"{node_id} is no drive of the machine: 0x60FE:1 is a drive's digital "
                                         "outputs (a CiA 401 node's are 0x6200:n)")
            if not edsfile.has(_object_dictionary(*_version(drive.eds)), DIGITAL_OUTPUTS):
                raise o.error("object", f"drive {node_id}'s EDS {Path(drive.eds).name} has no digital outputs (0x60FE:1)")
            bit = o.integer("bit", min=16, max=31)
        else:
            if drive is not None:
                raise o.error("node_id", f"{node_id} is the {drive.name} drive: a CiA 401 I/O node needs a node id "
                                         "of its own (a drive's outputs are 0x60FE:1)")
            bit = o.integer("bit", min=0, max=7)
        if (node_id, entry, bit) in wired:
            raise o.error("bit", f"bit {bit} of {name} on node {node_id} is {wired[node_id, entry, bit]}'s already")
        wired[node_id, entry, bit] = signal
        result.append(ToolOutput(Output(str(signal), node_id, entry, bit), o.number("settle", 0.0, min=0.0, max=60.0,
                                                                                    unit="s")))
        o.done()
    section.done()
    return tuple(result)


def _home(root: Section, joints: tuple[Joint, ...]) -> np.ndarray | None:
    def inside(i: int, value: float) -> str | None:
        j = joints[i]
        return None if j.min <= value <= j.max else f"{j.name} at {value:g} m is outside {j.min:g}..{j.max:g} m"

    home = root.vector("home", 3, None, check=inside)
    return None if home is None else np.array(home)


__all__ = ["Machine", "Joint", "Drive", "Homing", "Bus", "Motion", "JOINT_NAMES", "load_machine", "ConfigError"]
