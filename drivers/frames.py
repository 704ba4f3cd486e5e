"""The bytes on the wire: CiA 301 COB-IDs and the payloads of the frames the CSP loop uses.

This module owns the layout of every frame the drive layer builds or reads by hand
(NMT, SYNC, heartbeat, EMCY, RPDO1, TPDO1), so that the controller side, the simulated
drive and the tests encode them one way. SDO frames are left to python-canopen.

RPDO1 is controlword (0x6040, u16) + target position (0x607A, i32), TPDO1 is statusword
(0x6041, u16) + position actual value (0x6064, i32): 6 bytes each, little-endian. Their
layouts are `pdo.PdoLayout`s read from the object dictionary (the project's EDS by
default, a drive's own when given), so a cycle's RPDOs are encoded by assigning the
targets to a record array of the layout's dtype and a TPDO is decoded by copying its
bytes into one.

Messages carry `bytes`, not `bytearray`: python-can's virtual bus deep-copies each
message for each receiver, and copying `bytes` is free where a `bytearray` costs about
2.5 us more.
"""

from __future__ import annotations

import struct
from typing import Final

import can
import numpy as np

from .pdo import shipped_layouts

# ---------------------------------------------------------------- COB-IDs (CiA 301 pre-defined set)
NMT: Final = 0x000
SYNC: Final = 0x080
EMCY: Final = 0x080          # + node id
TPDO1: Final = 0x180         # + node id
RPDO1: Final = 0x200         # + node id
SDO_RESPONSE: Final = 0x580  # + node id, server to client
SDO_REQUEST: Final = 0x600   # + node id, client to server
HEARTBEAT: Final = 0x700     # + node id

# ---------------------------------------------------------------- payload layouts
RPDO1_LAYOUT, TPDO1_LAYOUT = shipped_layouts()
RPDO1_DTYPE: Final = RPDO1_LAYOUT.dtype
TPDO1_DTYPE: Final = TPDO1_LAYOUT.dtype
PDO1_BYTES: Final = RPDO1_LAYOUT.nbytes
_PDO1: Final = RPDO1_LAYOUT.struct
_EMCY: Final = struct.Struct("<HB5s")    # error code, error register, manufacturer data

INT32: Final = np.iinfo(np.int32)


def encode_rpdo1(controlword: int, target_position: int) -> bytes:
    """RPDO1 payload: controlword u16 + target position i32."""
    return _PDO1.pack(controlword, target_position)


def decode_rpdo1(data: bytes) -> tuple[int, int]:
    """(controlword, target position) of an RPDO1 payload."""
    return _PDO1.unpack(data)


def encode_tpdo1(statusword: int, position_actual_value: int) -> bytes:
    """TPDO1 payload: statusword u16 + position actual value i32."""
    return _PDO1.pack(statusword, position_actual_value)


def decode_tpdo1(data: bytes) -> tuple[int, int]:
    """(statusword, position actual value) of a TPDO1 payload."""
    return _PDO1.unpack(data)


def encode_nmt(command: int, node_id: int) -> bytes:
    """NMT node control: command specifier, node id (0 = all nodes)."""
    return bytes((command, node_id))


def encode_heartbeat(nmt_state: int) -> bytes:
    """Heartbeat (and boot-up, state 0) payload: the NMT state."""
    return bytes((nmt_state,))


def encode_emcy(error_code: int, error_register: int) -> bytes:
    """EMCY payload: error code u16, error register u8, 5 bytes of zeros."""
    return _EMCY.pack(error_code, error_register, b"")


def decode_emcy(data: bytes) -> tuple[int, int]:
    """(error code, error register) of an EMCY payload."""
    code, register, _ = _EMCY.unpack(data)
    return code, register


def message(cob_id: int, data: bytes = b"") -> can.Message:
    """A standard-identifier data frame whose data stays `bytes` (cheap to copy)."""
    msg = can.Message(arbitration_id=cob_id, is_extended_id=False, dlc=len(data))
    msg.data = bytes(data)
    return msg


def sync_message() -> can.Message:
    """The SYNC frame (no counter: 0x1019 absent), to send as it is every cycle."""
    return message(SYNC)
