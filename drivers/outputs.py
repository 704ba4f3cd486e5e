"""Tool outputs: spindle, coolant and tool-engaged signals as bits of an output object.

A signal is one bit of either a CiA 402 drive's digital outputs (0x60FE:1, u32, the
physical outputs in bits 16..31; bring-up sets the bit in the bitmask 0x60FE:2 too) or a
CiA 401 I/O node's 8-bit output block (0x6200:n). The tool events of a job switch them
(`EVENT_SIGNALS`); every event happens with the tool at rest, a few per job.

They are written by expedited SDO download, one frame each, not by PDO: the drives'
RPDO1 is the controlword and the target, and events are too rare to spend a PDO on.
The servo loop sends an event's frames, built before the job (`event_writes`), in the
cycle the event is due, and `OutputAnswers` checks that each is answered (0x580 + node,
"download done") within `ANSWER_TIMEOUT`: an abort or silence is a fault like any other.
`OutputNodes.switch_off` writes every object to 0 (all signals off) by blocking SDO: at
bring-up, and at bring-down whatever ended the run.
"""

from __future__ import annotations

import struct
import logging
from dataclasses import dataclass
from typing import Iterable, Sequence

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from . import cia402 as ds
from . import frames

DIGITAL_OUTPUTS = ds.Entry(0x60FE, 1, 32)          # a CiA 402 drive's physical outputs
DIGITAL_OUTPUTS_MASK = ds.Entry(0x60FE, 2, 32)     # which of them the controller drives
IO_OUTPUT_BLOCK = 0x6200                           # a CiA 401 node's 8-bit output blocks, sub 1..
ERROR_MODE, ERROR_VALUE = 0x6206, 0x6207           # per block: which outputs take the error value on a fault
DEVICE_PROFILE_IO = 401
ANSWER_TIMEOUT = 0.05                              # s an output write may wait for its answer

#: The signals a machine file can wire, and what each event does to them.
SIGNALS = ("spindle", "spindle_reverse", "coolant_flood", "coolant_mist", "tool_engaged")
EVENT_SIGNALS: dict[str, tuple[tuple[str, bool], ...]] = {
    "spindle_cw": (("spindle", True), ("spindle_reverse", False)),
    "spindle_ccw": (("spindle", True), ("spindle_reverse", True)),
    "spindle_stop": (("spindle", False), ("spindle_reverse", False)),
    "coolant_flood": (("coolant_flood", True),),
    "coolant_mist": (("coolant_mist", True),),
    "coolant_off": (("coolant_flood", False), ("coolant_mist", False)),
    "engage": (("tool_engaged", True),),
    "retract": (("tool_engaged", False),),
}
_DOWNLOAD = {8: 0x2F, 16: 0x2B, 32: 0x23}           # expedited download, 1, 2 or 4 bytes given
_DOWNLOAD_DONE, _ABORT = 0x60, 0x80

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Output:
    """Where one signal goes: bit `bit` of `entry` on node `node_id`."""

    signal: str
    node_id: int
    entry: ds.Entry
    bit: int


class OutputError(Exception):
    """An output node missing, of the wrong kind, or refusing a write."""

    def __init__(self, node_id: int, detail: str):
        super().__init__(f"output node {node_id}: {detail}")
        self.node_id, self.detail = node_id, detail


def output_entry(object_name: str) -> ds.Entry:
    """'0x60FE:1' (a drive's digital outputs) or '0x6200:N' (a CiA 401 block, N = 1..254)."""
    index, _, sub = object_name.partition(":")
    index, sub = int(index, 16), int(sub)
    if (index, sub) == DIGITAL_OUTPUTS[:2]:
        return DIGITAL_OUTPUTS
    if index == IO_OUTPUT_BLOCK and 1 <= sub <= 254:
        return ds.Entry(IO_OUTPUT_BLOCK, sub, 8)
    raise ValueError(f"{object_name}: the outputs are 0x60FE:1 (a drive's) or 0x6200:1..254 (a CiA 401 node's)")


def download_frame(node_id: int, entry: ds.Entry, value: int) -> can.Message:
    """The expedited SDO download of `value` to `entry` on `node_id`: one frame."""
    data = struct.pack("<BHBI", _DOWNLOAD[entry.bits], entry.index, entry.subindex, value)
    return frames.message(frames.SDO_REQUEST + node_id, data)


def output_write_words(msg: can.Message) -> str:
    """A write frame of `download_frame`, in words for the run log: node 2 0x60FE:1 = 0x00010000."""
    _, index, subindex, value = struct.unpack("<BHBI", msg.data)
    return f"node {msg.arbitration_id - frames.SDO_REQUEST} 0x{index:04X}:{subindex} = 0x{value:X}"


def _objects(outputs: Iterable[Output]) -> list[tuple[int, ds.Entry]]:
    return sorted({(o.node_id, o.entry) for o in outputs})


def _bits(outputs: Iterable[Output], key: tuple[int, ds.Entry], on) -> int:
    """The value of the object `key` (node, entry) with the bits of its outputs for which `on(output)`."""
    return sum(1 << o.bit for o in outputs if (o.node_id, o.entry) == key and on(o))


def event_writes(outputs: Sequence[Output], kinds: Sequence[str]) -> list[tuple[can.Message, ...]]:
    """For each event of a job, in order, the writes it makes (none where it changes no wired
    object): every object's whole value follows from all signals so far, all off at the start."""
    state = dict.fromkeys(SIGNALS, False)
    values = dict.fromkeys(_objects(outputs), 0)
    writes = []
    for kind in kinds:
        for signal, on in EVENT_SIGNALS.get(kind, ()):
            state[signal] = on
        changed = []
        for key in values:
            value = _bits(outputs, key, lambda o: state[o.signal])
            if value != values[key]:
                values[key] = value
                changed.append(download_frame(key[0], key[1], value))
        writes.append(tuple(changed))
    return writes


class OutputAnswers:
    """The answers to output writes the loop sent: each must come within `ANSWER_TIMEOUT`."""

    def __init__(self, node_ids: Iterable[int]):
        self.cob_ids = frozenset(frames.SDO_RESPONSE + n for n in node_ids)
        self._pending: dict[int, tuple[int, int, float]] = {}   # cob -> (index, subindex, deadline)
        self.fault: str | None = None

    def sent(self, msg: can.Message, now: float) -> None:
        """`msg` went out at `now` (time.monotonic)."""
        _, index, subindex = struct.unpack_from("<BHB", msg.data)
        self._pending[msg.arbitration_id - frames.SDO_REQUEST + frames.SDO_RESPONSE] = (index, subindex,
                                                                                       now + ANSWER_TIMEOUT)

    def on_message(self, msg: can.Message) -> None:
        pending = self._pending.get(msg.arbitration_id)
        if pending is None or len(msg.data) < 8:
            return
        command, index, subindex, code = struct.unpack_from("<BHBI", msg.data)
        if (index, subindex) != pending[:2]:
            return
        del self._pending[msg.arbitration_id]
        if command != _DOWNLOAD_DONE and self.fault is None:
            node = msg.arbitration_id - frames.SDO_RESPONSE
            reason = f"aborted, code 0x{code:08X}" if command == _ABORT else f"answered 0x{command:02X}"
            self.fault = f"output node {node}: the write of 0x{index:04X}:{subindex} {reason}"

    def poll(self, now: float) -> str | None:
        """A fault: a write aborted, or one unanswered past its deadline."""
        if self.fault is None and self._pending:
            for cob, (index, subindex, deadline) in self._pending.items():
                if now > deadline:
                    self.fault = (f"output node {cob - frames.SDO_RESPONSE}: no answer to the write of "
                                  f"0x{index:04X}:{subindex} within {ANSWER_TIMEOUT * 1e3:g} ms")
                    break
        return self.fault


class OutputNodes:
    """The output objects' nodes on a canopen network, for bring-up and bring-down by SDO."""

    def __init__(self, network: canopen.Network, outputs: Sequence[Output], drive_ids: Iterable[int]):
        self.outputs = tuple(outputs)
        self._drives = frozenset(drive_ids)
        self._nodes = {}
        for node_id, _ in _objects(self.outputs):
            if node_id not in self._nodes:
                self._nodes[node_id] = (network.nodes.get(node_id)
                                        or network.add_node(node_id, canopen.ObjectDictionary()))

    def configure(self, watchdog: tuple[ds.Entry, int] | None = None) -> None:
        """Check each node is what its objects need, enable the drives' output bits, all off.

        An I/O node is also set to switch its outputs off by itself when the controller is
        lost, where it has the objects: `watchdog` (its heartbeat consumer of the
        controller, as the drives get it), error mode 0x6206:n = 0xFF and error value
        0x6207:n = 0. A drive's outputs after a fault are the drive's own (its manual says).
        """
        for node_id, entry in _objects(self.outputs):
            if entry == DIGITAL_OUTPUTS:
                if node_id not in self._drives:
                    raise OutputError(node_id, f"0x60FE:1 is a drive's, and node {node_id} is no drive")
                mask = _bits(self.outputs, (node_id, entry), lambda o: True)
                self._write(node_id, DIGITAL_OUTPUTS_MASK, self._read(node_id, DIGITAL_OUTPUTS_MASK) | mask)
                continue
            device = self._read(node_id, ds.DEVICE_TYPE)
            if device & 0xFFFF != DEVICE_PROFILE_IO:
                raise OutputError(node_id, f"device type 0x{device:08X} is not a CiA 401 I/O node")
            fail_safe = [(ds.Entry(ERROR_MODE, entry.subindex, 8), 0xFF), (ds.Entry(ERROR_VALUE, entry.subindex, 8), 0)]
            for safe_entry, value in ([watchdog] if watchdog else []) + fail_safe:
                try:
                    self._write(node_id, safe_entry, value)
                except OutputError as exc:
                    logger.warning("%s: its outputs stay as they are if the controller is lost", exc)
        self.switch_off()

    def switch_off(self) -> None:
        """Every output object written 0: every signal off. Tries them all; raises the first error."""
        first = None
        for node_id, entry in _objects(self.outputs):
            try:
                self._write(node_id, entry, 0)
            except OutputError as exc:
                first = first or exc
        if first is not None:
            raise first

    def _read(self, node_id: int, entry: ds.Entry) -> int:
        try:
            data = self._nodes[node_id].sdo.upload(entry.index, entry.subindex)
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
            raise OutputError(node_id, f"read of 0x{entry.index:04X}:{entry.subindex} failed: {exc}") from exc
        return int.from_bytes(data[:entry.bits // 8].ljust(entry.bits // 8, b"\0"), "little")

    def _write(self, node_id: int, entry: ds.Entry, value: int) -> None:
        try:
            self._nodes[node_id].sdo.download(entry.index, entry.subindex, value.to_bytes(entry.bits // 8, "little"))
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
            raise OutputError(node_id, f"write of 0x{entry.index:04X}:{entry.subindex} = {value} failed: {exc}") from exc
