"""One PDO's layout, read from the object dictionary: the one description of its bytes.

A PDO carries its mapped objects back to back, little-endian, in mapping order. This
module owns that layout, so that framing (`frames`), bus load (`busload`), feedback
decoding (`feedback`) and the simulated drive all take the same value instead of each
typing it: `PdoLayout` holds the mapped entries and one structured numpy dtype whose
fields are the objects (named by their CiA 402 names where the profile names them), so
that encoding a whole job and decoding one frame are views of the same bytes. It is
built the way canopen's `PdoMap.read` builds its map: from the mapping parameter's
objects (`from_od`), or from the entries the controller maps (`of`), with each object's
data type taken from the object dictionary.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Sequence

import canopen
import numpy as np
from canopen.objectdictionary import datatypes

from . import cia402 as ds
from . import eds

#: numpy type of each CiA 301 integer data type that fits a PDO (little-endian).
_NUMPY_TYPES = {
    datatypes.BOOLEAN: "u1", datatypes.INTEGER8: "i1", datatypes.UNSIGNED8: "u1",
    datatypes.INTEGER16: "<i2", datatypes.UNSIGNED16: "<u2",
    datatypes.INTEGER32: "<i4", datatypes.UNSIGNED32: "<u4",
    datatypes.INTEGER64: "<i8", datatypes.UNSIGNED64: "<u8",
    datatypes.REAL32: "<f4", datatypes.REAL64: "<f8",
}
#: Field names of the objects the CSP loop exchanges (others get "obj6061_0" and so on).
NAMES = {
    ds.CONTROLWORD[:2]: "controlword",
    ds.TARGET_POSITION[:2]: "target_position",
    ds.STATUSWORD[:2]: "statusword",
    ds.POSITION_ACTUAL_VALUE[:2]: "position_actual_value",
    ds.MODES_OF_OPERATION[:2]: "modes_of_operation",
    ds.MODES_OF_OPERATION_DISPLAY[:2]: "modes_of_operation_display",
}
MAX_PDO_BITS = 64                      # a classical CAN frame's 8 bytes


class PdoLayoutError(ValueError):
    """A mapping that no PDO can carry: an unknown object, a type or size it cannot hold."""

    def __init__(self, abort: int, message: str):
        self.abort = abort            # the CiA 301 SDO abort code a drive would answer
        super().__init__(message)


@dataclass(frozen=True)
class PdoLayout:
    """The mapped entries of one PDO and the structured dtype of its payload."""

    entries: tuple[ds.Entry, ...]
    dtype: np.dtype = field(compare=False)

    @classmethod
    def of(cls, od: canopen.ObjectDictionary, entries: Sequence[ds.Entry]) -> PdoLayout:
        """The layout of `entries` mapped in this order, typed by the object dictionary."""
        fields, bits = [], 0
        for entry in entries:
            if not eds.has(od, entry):
                raise PdoLayoutError(ds.ABORT_CANNOT_MAP,
                                     f"0x{entry.index:04X}:{entry.subindex} is not in the object dictionary")
            variable = od.get_variable(entry.index, entry.subindex)
            code = _NUMPY_TYPES.get(variable.data_type)
            if code is None or np.dtype(code).itemsize * 8 != entry.bits:
                raise PdoLayoutError(ds.ABORT_CANNOT_MAP,
                                     f"0x{entry.index:04X}:{entry.subindex} cannot be mapped with {entry.bits} bits")
            bits += entry.bits
            fields.append((NAMES.get(entry[:2], f"obj{entry.index:04X}_{entry.subindex}"), code))
        if bits > MAX_PDO_BITS:
            raise PdoLayoutError(ds.ABORT_PDO_LENGTH, f"{bits} bits mapped, a PDO carries {MAX_PDO_BITS}")
        return cls(tuple(entries), np.dtype(fields))

    @classmethod
    def from_od(cls, od: canopen.ObjectDictionary, mapping_index: int) -> PdoLayout:
        """The layout a mapping parameter (0x1600.., 0x1A00..) holds in the file."""
        count = eds.value(od, ds.Entry(mapping_index, 0, 8)) or 0
        return cls.of(od, [ds.Entry.of_mapping(eds.value(od, ds.Entry(mapping_index, n, 32)))
                           for n in range(1, count + 1)])

    @property
    def nbytes(self) -> int:
        return self.dtype.itemsize

    @property
    def struct(self) -> struct.Struct:
        """The same layout for one frame at a time (cheaper than numpy for a single record)."""
        return struct.Struct("<" + "".join(self.dtype[i].char for i in range(len(self.dtype))))

    def encode(self, columns: dict[str, np.ndarray]) -> bytes:
        """The payloads of N frames at once, frame k at [k * nbytes, (k + 1) * nbytes)."""
        lengths = {np.shape(v)[0] for v in columns.values() if np.ndim(v)}
        payloads = np.zeros(lengths.pop() if lengths else 1, self.dtype)
        for name, values in columns.items():
            payloads[name] = values
        return payloads.tobytes()

    def decode(self, data: bytes) -> np.void:
        """One frame's payload as a record of this dtype."""
        return np.frombuffer(data, self.dtype, count=1)[0]


def shipped_layouts() -> tuple[PdoLayout, PdoLayout]:
    """The controller's RPDO1 and TPDO1, typed by the project's own EDS."""
    from . import EDS_PATH
    od = eds.load(EDS_PATH, 1)
    return PdoLayout.of(od, ds.RPDO1_MAPPING), PdoLayout.of(od, ds.TPDO1_MAPPING)
