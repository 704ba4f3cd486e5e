"""The numbers of CiA 301 and CiA 402 that the drive layer uses, by their standard names.

This module owns every object index, controlword command, statusword state, state machine
transition, NMT code, EMCY error code and SDO abort code that the controller-side driver
and the simulated drive share, so that a person holding a drive's manual can check them
in one place and both sides of the bus can only disagree with the standard together.
It holds data and two small lookups (`state_of`, `command_of`); no I/O.

Naming follows the standards and python-canopen's `canopen.profiles.p402`: controlword
commands are `CW_*` constants, statusword states are (mask, value) pairs, and the drive's
state machine and the controller's way through it are tables, not chains of ifs.
"""

from __future__ import annotations

from typing import Final, NamedTuple


class Entry(NamedTuple):
    """One object dictionary entry and its size, as a PDO mapping names it."""

    index: int
    subindex: int
    bits: int

    @property
    def mapping(self) -> int:
        """The PDO mapping parameter value that maps this entry (CiA 301 7.5.2.36)."""
        return self.index << 16 | self.subindex << 8 | self.bits

    @classmethod
    def of_mapping(cls, value: int) -> Entry:
        """The entry a PDO mapping parameter value maps."""
        return cls(value >> 16 & 0xFFFF, value >> 8 & 0xFF, value & 0xFF)


# ---------------------------------------------------------------- object dictionary
#                                  index   sub  bits   CiA name (unit)
# CiA 301 communication profile
DEVICE_TYPE: Final =                Entry(0x1000, 0, 32)   # Device type
ERROR_REGISTER: Final =             Entry(0x1001, 0, 8)    # Error register
PRODUCER_HEARTBEAT_TIME: Final =    Entry(0x1017, 0, 16)   # Producer heartbeat time (ms)
VENDOR_ID: Final =                  Entry(0x1018, 1, 32)   # Identity object: vendor-ID
PRODUCT_CODE: Final =               Entry(0x1018, 2, 32)   # Identity object: product code
RPDO1_COB_ID: Final =               Entry(0x1400, 1, 32)   # RPDO1 communication: COB-ID
RPDO1_TRANSMISSION_TYPE: Final =    Entry(0x1400, 2, 8)    # RPDO1 communication: type
RPDO1_MAPPED_OBJECTS: Final =       Entry(0x1600, 0, 8)    # RPDO1 mapping: number of objects
TPDO1_COB_ID: Final =               Entry(0x1800, 1, 32)   # TPDO1 communication: COB-ID
TPDO1_TRANSMISSION_TYPE: Final =    Entry(0x1800, 2, 8)    # TPDO1 communication: type
TPDO1_MAPPED_OBJECTS: Final =       Entry(0x1A00, 0, 8)    # TPDO1 mapping: number of objects
RPDO1_MAPPING_PARAMETER: Final = 0x1600   # sub-index n (1..) maps the n-th object
TPDO1_MAPPING_PARAMETER: Final = 0x1A00
TPDO1_INHIBIT_TIME: Final =         Entry(0x1800, 3, 16)   # TPDO1 communication: inhibit time (100 us)
TPDO1_EVENT_TIMER: Final =          Entry(0x1800, 5, 16)   # TPDO1 communication: event timer (ms)
COMMUNICATION_CYCLE_PERIOD: Final = Entry(0x1006, 0, 32)   # Communication cycle period (us)
CONSUMER_HEARTBEAT_TIME: Final =    Entry(0x1016, 1, 32)   # Consumer heartbeat time 1: node << 16 | ms
ERROR_BEHAVIOUR: Final =            Entry(0x1029, 1, 8)    # Error behaviour: communication error
# PDO n's parameters: communication at base + n - 1 (sub 1 COB-ID, 2 transmission type,
# 3 inhibit time, 5 event timer), mapping at base + n - 1 (sub 0 count, sub k the k-th object)
RPDO_COMMUNICATION: Final = 0x1400
RPDO_MAPPING_PARAMETERS: Final = 0x1600
TPDO_COMMUNICATION: Final = 0x1800
TPDO_MAPPING_PARAMETERS: Final = 0x1A00
PDO_COB_ID: Final = 1
PDO_TRANSMISSION_TYPE: Final = 2
PDO_INHIBIT_TIME: Final = 3
PDO_EVENT_TIMER: Final = 5
# CiA 402 device profile
ABORT_CONNECTION_OPTION: Final =    Entry(0x6007, 0, 16)   # Abort connection option code
ERROR_CODE: Final =                 Entry(0x603F, 0, 16)   # Error code (last EMCY code)
CONTROLWORD: Final =                Entry(0x6040, 0, 16)   # Controlword
STATUSWORD: Final =                 Entry(0x6041, 0, 16)   # Statusword
QUICK_STOP_OPTION_CODE: Final =     Entry(0x605A, 0, 16)   # Quick stop option code (see QUICK_STOP_RAMPS)
MODES_OF_OPERATION: Final =         Entry(0x6060, 0, 8)    # Modes of operation
MODES_OF_OPERATION_DISPLAY: Final = Entry(0x6061, 0, 8)    # Modes of operation display
POSITION_ACTUAL_VALUE: Final =      Entry(0x6064, 0, 32)   # Position actual value (counts)
FOLLOWING_ERROR_WINDOW: Final =     Entry(0x6065, 0, 32)   # Following error window (counts)
TARGET_POSITION: Final =            Entry(0x607A, 0, 32)   # Target position (counts)
HOME_OFFSET: Final =                Entry(0x607C, 0, 32)   # Home offset (counts): position actual value at home
QUICK_STOP_DECELERATION: Final =    Entry(0x6085, 0, 32)   # Quick stop deceleration (counts/s^2)
HOMING_METHOD: Final =              Entry(0x6098, 0, 8)    # Homing method (see HOMING_METHODS)
HOMING_SPEED_SWITCH: Final =        Entry(0x6099, 1, 32)   # Homing speeds: during search for switch (counts/s)
HOMING_SPEED_ZERO: Final =          Entry(0x6099, 2, 32)   # Homing speeds: during search for zero (counts/s)
HOMING_ACCELERATION: Final =        Entry(0x609A, 0, 32)   # Homing acceleration (counts/s^2)
INTERPOLATION_PERIOD_VALUE: Final = Entry(0x60C2, 1, 8)    # Interpolation time period value
INTERPOLATION_PERIOD_INDEX: Final = Entry(0x60C2, 2, 8)    # Interpolation time index (10^i s)
FOLLOWING_ERROR_ACTUAL: Final =     Entry(0x60F4, 0, 32)   # Following error actual value
SUPPORTED_DRIVE_MODES: Final =      Entry(0x6502, 0, 32)   # Supported drive modes

#: What the cyclic loop exchanges with each drive: RPDO1 in, TPDO1 out (6 bytes each).
RPDO1_MAPPING: Final = (CONTROLWORD, TARGET_POSITION)
TPDO1_MAPPING: Final = (STATUSWORD, POSITION_ACTUAL_VALUE)

# PDO communication parameter, sub-index 1 (COB-ID) bits
PDO_INVALID: Final = 1 << 31          # 1: the PDO does not exist (set while remapping)
PDO_NO_RTR: Final = 1 << 30
TRANSMISSION_SYNC_EVERY: Final = 1    # transmission type 1: on every SYNC
TRANSMISSION_SYNC_MAX: Final = 240    # 0..240: synchronous (an RPDO acts on the next SYNC)
TRANSMISSION_EVENT_MANUFACTURER: Final = 254   # event-driven (manufacturer-specific)
TRANSMISSION_EVENT_PROFILE: Final = 255        # event-driven (device profile)

# Error behaviour (0x1029 sub 1) on a communication error, e.g. a lost heartbeat
ERROR_BEHAVIOUR_PRE_OPERATIONAL: Final = 0   # NMT pre-operational (if operational)
ERROR_BEHAVIOUR_NO_CHANGE: Final = 1
ERROR_BEHAVIOUR_STOPPED: Final = 2
# Abort connection option code (0x6007): what the drive does when the master is lost
ABORT_CONNECTION_NONE: Final = 0
ABORT_CONNECTION_FAULT: Final = 1
ABORT_CONNECTION_DISABLE_VOLTAGE: Final = 2
ABORT_CONNECTION_QUICK_STOP: Final = 3
# Quick stop option code (0x605A): the codes that decelerate on the quick stop ramp (0x6085),
# then go to SWITCH ON DISABLED (2) or stay in QUICK STOP ACTIVE, holding the position (6)
QUICK_STOP_RAMP_THEN_DISABLE: Final = 2
QUICK_STOP_RAMP_THEN_HOLD: Final = 6
QUICK_STOP_RAMPS: Final = (QUICK_STOP_RAMP_THEN_DISABLE, QUICK_STOP_RAMP_THEN_HOLD)

DEVICE_PROFILE_DRIVES: Final = 402   # device type (0x1000) bits 0..15 of a CiA 402 drive

# Modes of operation (0x6060); supported drive modes (0x6502) has bit (mode - 1) set
MODE_HOMING: Final = 6
MODE_CYCLIC_SYNCHRONOUS_POSITION: Final = 8
FOLLOWING_ERROR_WINDOW_OFF: Final = 0xFFFFFFFF


def interpolation_period(seconds: float) -> tuple[int, int]:
    """0x60C2 (value, index) for a period of value * 10**index s; raises ValueError."""
    for index in range(0, -7, -1):
        value = seconds / 10.0 ** index
        if 1 <= round(value) <= 255 and abs(value - round(value)) <= 1e-9 * value:
            return round(value), index
    raise ValueError(f"{seconds!r} s is not value * 10^index s with value 1..255, index 0..-6")


def period_of(value: int, index: int) -> float:
    """Seconds of the 0x60C2 interpolation time period (value, index)."""
    return value * 10.0 ** index


# ---------------------------------------------------------------- controlword (0x6040)
CW_DISABLE_VOLTAGE: Final = 0x0000
CW_QUICK_STOP: Final = 0x0002
CW_SHUTDOWN: Final = 0x0006
CW_SWITCH_ON: Final = 0x0007
CW_DISABLE_OPERATION: Final = 0x0007   # the same bits as switch on (transition 5)
CW_ENABLE_OPERATION: Final = 0x000F
CW_FAULT_RESET: Final = 0x0080         # acts on the rising edge of bit 7
CW_HOMING_START: Final = 0x0010        # bit 4 in homing mode: its rising edge starts homing, 0 halts it

#: Command of a controlword: (mask, value) over bits 7, 3, 2, 1, 0, as CiA 402 tabulates them.
#: Bit 7 is in every mask, so a held fault reset bit is no command; its rising edge is.
CW_COMMANDS: Final = {
    CW_DISABLE_VOLTAGE:  (0x82, 0x00),   # 0xxx xx0x
    CW_QUICK_STOP:       (0x86, 0x02),   # 0xxx x01x
    CW_SHUTDOWN:         (0x87, 0x06),   # 0xxx x110
    CW_SWITCH_ON:        (0x8F, 0x07),   # 0xxx 0111, also disable operation
    CW_ENABLE_OPERATION: (0x8F, 0x0F),   # 0xxx 1111, also switch on + enable operation
}
CW_FAULT_RESET_BIT: Final = 0x0080


def command_of(controlword: int, previous: int) -> int | None:
    """The command a controlword gives a drive that last saw `previous`, or None."""
    if controlword & CW_FAULT_RESET_BIT and not previous & CW_FAULT_RESET_BIT:
        return CW_FAULT_RESET
    for command, (mask, value) in CW_COMMANDS.items():
        if controlword & mask == value:
            return command
    return None


# ---------------------------------------------------------------- statusword (0x6041)
#: State of a statusword: (mask, value); the value is also the state's own statusword.
SW_STATES: Final = {
    'NOT READY TO SWITCH ON': (0x4F, 0x00),
    'SWITCH ON DISABLED':     (0x4F, 0x40),
    'READY TO SWITCH ON':     (0x6F, 0x21),
    'SWITCHED ON':            (0x6F, 0x23),
    'OPERATION ENABLED':      (0x6F, 0x27),
    'QUICK STOP ACTIVE':      (0x6F, 0x07),
    'FAULT REACTION ACTIVE':  (0x4F, 0x0F),
    'FAULT':                  (0x4F, 0x08),
}
SW_FAULT: Final = 0x0008                 # bit 3
SW_QUICK_STOP: Final = 0x0020            # bit 5, active low: 0 = quick stop active
SW_WARNING: Final = 0x0080               # bit 7
SW_VOLTAGE_ENABLED: Final = 0x0010       # bit 4
SW_REMOTE: Final = 0x0200                # bit 9: the controlword is obeyed
SW_CSP_FOLLOWING: Final = 0x1000         # bit 12 in CSP: the drive follows the target
SW_CSP_FOLLOWING_ERROR: Final = 0x2000   # bit 13 in CSP: following error
SW_TARGET_REACHED: Final = 0x0400        # bit 10: in homing mode, homing finished, halted or not started
SW_HOMING_ATTAINED: Final = 0x1000       # bit 12 in homing mode: homing completed, the position is referenced
SW_HOMING_ERROR: Final = 0x2000          # bit 13 in homing mode: homing failed


class HomingMethod(NamedTuple):
    """What a CiA 402 homing method (0x6098) looks for: the home switch (+1 active on its
    positive side, -1 on its negative side, 0 none), the direction in which the home point is
    finally approached (0: no motion), and whether the home point is the next index pulse."""

    switch: int
    direction: int
    index: bool


#: The homing methods the controller and the simulated drive know (CiA 402 homing mode):
#: 3..6 the index pulse beyond the home switch's edge, 19..22 the edge itself, 33/34 the
#: next index pulse, 35 (its old number) and 37 the current position.
HOMING_METHODS: Final = {
    3: HomingMethod(+1, -1, True), 4: HomingMethod(+1, +1, True),
    5: HomingMethod(-1, -1, True), 6: HomingMethod(-1, +1, True),
    19: HomingMethod(+1, -1, False), 20: HomingMethod(+1, +1, False),
    21: HomingMethod(-1, -1, False), 22: HomingMethod(-1, +1, False),
    33: HomingMethod(0, -1, True), 34: HomingMethod(0, +1, True),
    35: HomingMethod(0, 0, False), 37: HomingMethod(0, 0, False),
}


def state_of(statusword: int) -> str:
    """The CiA 402 state a statusword reports; 'UNKNOWN' for a pattern of none."""
    for state, (mask, value) in SW_STATES.items():
        if statusword & mask == value:
            return state
    return 'UNKNOWN'


# ---------------------------------------------------------------- state machine
#: The drive's state machine, CiA 402 figure "state machine": (state, command) -> next state.
#: Any pair not listed leaves the state as it is.
TRANSITIONS: Final = {
    ('SWITCH ON DISABLED', CW_SHUTDOWN):         'READY TO SWITCH ON',   # 2
    ('READY TO SWITCH ON', CW_SWITCH_ON):        'SWITCHED ON',          # 3
    ('READY TO SWITCH ON', CW_ENABLE_OPERATION): 'OPERATION ENABLED',    # 3 + 4
    ('SWITCHED ON', CW_ENABLE_OPERATION):        'OPERATION ENABLED',    # 4
    ('OPERATION ENABLED', CW_DISABLE_OPERATION): 'SWITCHED ON',          # 5
    ('SWITCHED ON', CW_SHUTDOWN):                'READY TO SWITCH ON',   # 6
    ('READY TO SWITCH ON', CW_DISABLE_VOLTAGE):  'SWITCH ON DISABLED',   # 7
    ('READY TO SWITCH ON', CW_QUICK_STOP):       'SWITCH ON DISABLED',   # 7
    ('OPERATION ENABLED', CW_SHUTDOWN):          'READY TO SWITCH ON',   # 8
    ('OPERATION ENABLED', CW_DISABLE_VOLTAGE):   'SWITCH ON DISABLED',   # 9
    ('SWITCHED ON', CW_DISABLE_VOLTAGE):         'SWITCH ON DISABLED',   # 10
    ('SWITCHED ON', CW_QUICK_STOP):              'SWITCH ON DISABLED',   # 10
    ('OPERATION ENABLED', CW_QUICK_STOP):        'QUICK STOP ACTIVE',    # 11
    ('QUICK STOP ACTIVE', CW_DISABLE_VOLTAGE):   'SWITCH ON DISABLED',   # 12
    ('FAULT', CW_FAULT_RESET):                   'SWITCH ON DISABLED',   # 15
    ('QUICK STOP ACTIVE', CW_ENABLE_OPERATION):  'OPERATION ENABLED',    # 16 (option code 5..8)
}
#: Transitions the drive makes by itself (0 + 1 after power-on or reset, 14 after a fault).
AUTOMATIC: Final = {
    'NOT READY TO SWITCH ON': 'SWITCH ON DISABLED',   # 1
    'FAULT REACTION ACTIVE':  'FAULT',                # 14
}
FAULT_REACTION: Final = 'FAULT REACTION ACTIVE'       # 13: from any state, on a fault

#: The controller's way to OPERATION ENABLED: controlwords to write in each state, in order.
#: () means wait: the drive leaves that state by itself. From FAULT, bit 7 must rise.
ENABLE_PATH: Final = {
    'NOT READY TO SWITCH ON': (),
    'SWITCH ON DISABLED':     (CW_SHUTDOWN,),
    'READY TO SWITCH ON':     (CW_SWITCH_ON,),
    'SWITCHED ON':            (CW_ENABLE_OPERATION,),
    'QUICK STOP ACTIVE':      (CW_DISABLE_VOLTAGE,),
    'FAULT REACTION ACTIVE':  (),
    'FAULT':                  (CW_DISABLE_VOLTAGE, CW_FAULT_RESET),
}
#: The controller's way back to SWITCH ON DISABLED (power stage off, brake on).
DISABLE_PATH: Final = {
    'NOT READY TO SWITCH ON': (),
    'READY TO SWITCH ON':     (CW_DISABLE_VOLTAGE,),
    'SWITCHED ON':            (CW_DISABLE_VOLTAGE,),
    'OPERATION ENABLED':      (CW_DISABLE_VOLTAGE,),
    'QUICK STOP ACTIVE':      (CW_DISABLE_VOLTAGE,),
    'FAULT REACTION ACTIVE':  (),
    'FAULT':                  (CW_DISABLE_VOLTAGE, CW_FAULT_RESET),
}

# ---------------------------------------------------------------- NMT (CiA 301 7.2.8)
NMT_START: Final = 0x01                     # start remote node
NMT_STOP: Final = 0x02                      # stop remote node
NMT_ENTER_PRE_OPERATIONAL: Final = 0x80
NMT_RESET_NODE: Final = 0x81
NMT_RESET_COMMUNICATION: Final = 0x82

NMT_INITIALISING: Final = 0x00              # the boot-up message's state
NMT_STOPPED: Final = 0x04
NMT_OPERATIONAL: Final = 0x05
NMT_PRE_OPERATIONAL: Final = 0x7F
NMT_STATES: Final = {
    NMT_INITIALISING: 'INITIALISING',
    NMT_STOPPED: 'STOPPED',
    NMT_OPERATIONAL: 'OPERATIONAL',
    NMT_PRE_OPERATIONAL: 'PRE-OPERATIONAL',
}
#: NMT command -> the state it puts a node in (the resets pass through INITIALISING).
NMT_TRANSITIONS: Final = {
    NMT_START: NMT_OPERATIONAL,
    NMT_STOP: NMT_STOPPED,
    NMT_ENTER_PRE_OPERATIONAL: NMT_PRE_OPERATIONAL,
    NMT_RESET_NODE: NMT_INITIALISING,
    NMT_RESET_COMMUNICATION: NMT_INITIALISING,
}

# ---------------------------------------------------------------- EMCY (CiA 301 7.2.7)
EMCY_NO_ERROR: Final = 0x0000               # error reset
EMCY_GENERIC: Final = 0x1000
EMCY_CONTINUOUS_OVERCURRENT: Final = 0x2310
EMCY_COMMUNICATION: Final = 0x8100
EMCY_HEARTBEAT: Final = 0x8130              # life guard or heartbeat error
EMCY_FOLLOWING_ERROR: Final = 0x8611        # CiA 402: following error
EMCY_NAMES: Final = {
    EMCY_NO_ERROR: 'no error',
    EMCY_GENERIC: 'generic error',
    EMCY_CONTINUOUS_OVERCURRENT: 'continuous over-current',
    EMCY_COMMUNICATION: 'communication error',
    EMCY_HEARTBEAT: 'life guard or heartbeat error',
    EMCY_FOLLOWING_ERROR: 'following error',
}
# Error register (0x1001) bits
ER_GENERIC: Final = 0x01
ER_CURRENT: Final = 0x02
ER_COMMUNICATION: Final = 0x10
ER_DEVICE_PROFILE: Final = 0x20
#: Error register bits an EMCY code sets, besides ER_GENERIC.
EMCY_REGISTER: Final = {
    EMCY_GENERIC: 0,
    EMCY_CONTINUOUS_OVERCURRENT: ER_CURRENT,
    EMCY_COMMUNICATION: ER_COMMUNICATION,
    EMCY_HEARTBEAT: ER_COMMUNICATION,
    EMCY_FOLLOWING_ERROR: ER_DEVICE_PROFILE,
}

# ---------------------------------------------------------------- SDO abort codes (CiA 301 7.2.4.3.17)
ABORT_NO_OBJECT: Final = 0x06020000         # object does not exist in the object dictionary
ABORT_NO_SUBINDEX: Final = 0x06090011       # sub-index does not exist
ABORT_CANNOT_MAP: Final = 0x06040041        # object cannot be mapped to the PDO
ABORT_PDO_LENGTH: Final = 0x06040042        # number and length of mapped objects too long
ABORT_INCOMPATIBLE: Final = 0x06040043      # general parameter incompatibility
ABORT_VALUE_RANGE: Final = 0x06090030       # value range of parameter exceeded
ABORT_DEVICE_STATE: Final = 0x08000022      # not possible in the present device state
