"""Electronic data sheets (CiA 306) as drives ship them, loaded tolerantly.

Vendors' EDS and DCF files come in whatever encoding the tool that wrote them used
(cp1252 and latin-1 as often as UTF-8, sometimes with a byte-order mark) and leave
`DefaultValue` out of objects they fill in at run time. python-canopen reads them as
text in the locale's encoding and leaves such objects without a value, so that a
`LocalNode` cannot serve them. `load` decodes the bytes itself (UTF-8, with or without
BOM, else cp1252, else latin-1, which decodes anything) and gives every variable with
neither `DefaultValue` nor `ParameterValue` the zero of its type, so the simulated drive
can serve any vendor's file and the controller knows which objects a drive has.

`value` reads what the file says an object holds (ParameterValue, else DefaultValue);
`has` says whether the drive has an object at all; `pdos` lists the drive's PDOs.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import NamedTuple

import canopen
from canopen.objectdictionary import ODVariable, datatypes

from . import cia402 as ds

_ENCODINGS = ("utf-8-sig", "cp1252", "latin-1")


class EdsError(ValueError):
    """An EDS file that cannot be read as one (names the file)."""


def load(path: str | Path, node_id: int) -> canopen.ObjectDictionary:
    """The object dictionary of an EDS or DCF file, for `node_id` ($NODEID resolved)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise EdsError(f"{path}: cannot read the EDS: {exc.strerror or exc}") from None
    for encoding in _ENCODINGS:
        try:
            text = raw.decode(encoding)
            break
        except UnicodeDecodeError:
            continue
    source = io.StringIO(text)
    source.name = path.name if path.suffix.lower() in (".eds", ".dcf") else path.name + ".eds"
    try:
        od = canopen.import_od(source, node_id)
    except Exception as exc:          # configparser and canopen raise many kinds
        detail = "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())
        raise EdsError(f"{path}: not a readable EDS: {detail}") from None
    for variable in _variables(od):
        if variable.default is None and variable.value is None:
            variable.default = _zero(variable)
    return od


def _variables(od: canopen.ObjectDictionary):
    for obj in od.values():
        if isinstance(obj, ODVariable):
            yield obj
        else:
            yield from (v for v in obj.subindices.values())


def _zero(variable: ODVariable):
    if variable.data_type in datatypes.DATA_TYPES:        # strings and domains
        return b"" if variable.data_type in (datatypes.OCTET_STRING, datatypes.DOMAIN) else ""
    if variable.data_type in datatypes.FLOAT_TYPES:
        return 0.0
    return 0


def has(od: canopen.ObjectDictionary, entry: ds.Entry) -> bool:
    """Whether the object dictionary has this entry (index and sub-index)."""
    obj = od.get(entry.index)
    if obj is None:
        return False
    if isinstance(obj, ODVariable):
        return entry.subindex == 0
    return entry.subindex in obj.subindices


def value(od: canopen.ObjectDictionary, entry: ds.Entry):
    """What the file says the entry holds: ParameterValue (a DCF's), else DefaultValue."""
    variable = od.get_variable(entry.index, entry.subindex)
    if variable is None:
        raise KeyError(f"0x{entry.index:04X}:{entry.subindex}")
    return variable.value if variable.value is not None else variable.default


class Pdo(NamedTuple):
    """One PDO a drive has: its communication and mapping parameter indices."""

    receive: bool            # RPDO (the drive receives) or TPDO (the drive transmits)
    number: int              # 1-based, as CiA 301 numbers them
    communication: int       # 0x1400 + n - 1 or 0x1800 + n - 1
    mapping: int             # 0x1600 + n - 1 or 0x1A00 + n - 1

    @property
    def name(self) -> str:
        return f"{'R' if self.receive else 'T'}PDO{self.number}"

    def entry(self, subindex: int, bits: int) -> ds.Entry:
        """An entry of the communication parameter (1 COB-ID, 2 type, 3 inhibit, 5 event timer)."""
        return ds.Entry(self.communication, subindex, bits)


def pdos(od: canopen.ObjectDictionary) -> tuple[Pdo, ...]:
    """Every PDO the drive has (RPDOs then TPDOs, in order), up to CiA 301's 512 each."""
    found = []
    for receive, communication, mapping in ((True, ds.RPDO_COMMUNICATION, ds.RPDO_MAPPING_PARAMETERS),
                                            (False, ds.TPDO_COMMUNICATION, ds.TPDO_MAPPING_PARAMETERS)):
        for n in range(512):
            if communication + n in od:
                found.append(Pdo(receive, n + 1, communication + n, mapping + n))
    return tuple(found)
