"""Checks of a run's log directory from the frames on the bus: shared by the virtual and vcan tests.

Everything here reads what was really on the bus (bus.log, candump format) and what the
run said it validated (setpoints.csv) or measured (feedback.csv), never the controller's
own bookkeeping.
"""

from __future__ import annotations

import struct
from pathlib import Path

import can
import numpy as np

SYNC, NMT = 0x080, 0x000
RPDO1, TPDO1, SDO_RX, BOOT = 0x200, 0x180, 0x600, 0x700


def read_frames(run: Path, capture: Path | None = None) -> list[tuple[int, bytes]]:
    """The frames of a candump-format log: the run's own bus.log, or another capture."""
    path = capture if capture is not None else run / "bus.log"
    return [(m.arbitration_id, bytes(m.data)) for m in can.CanutilsLogReader(str(path))]


def read_setpoint_counts(run: Path) -> np.ndarray:
    return np.loadtxt(run / "setpoints.csv", delimiter=",", skiprows=1, usecols=(4, 5, 6), ndmin=2).astype(np.int64)


def read_feedback(run: Path) -> np.ndarray:
    return np.genfromtxt(run / "feedback.csv", delimiter=",", skip_header=1, ndmin=2)


def sdo_download(frame: tuple[int, bytes], node: int, index: int) -> int | None:
    """The value of an expedited SDO download of `index` to `node`, else None."""
    cob, data = frame
    if cob != SDO_RX + node or len(data) != 8 or data[0] & 0xE0 != 0x20:
        return None
    if struct.unpack_from("<H", data, 1)[0] != index:
        return None
    return struct.unpack_from("<I", data, 4)[0]


def check_startup_sequence(frames, node: int) -> None:
    """NMT reset communication, boot-up, CSP configured by SDO, NMT start, 402 enable, then RPDOs and SYNC."""
    def first(predicate, after: int = -1) -> int:
        for i in range(after + 1, len(frames)):
            if predicate(frames[i]):
                return i
        raise AssertionError(f"drive {node}: expected frame not found after frame {after}")

    reset = first(lambda f: f == (NMT, bytes([0x82, node])))          # reset communication
    boot = first(lambda f: f == (BOOT + node, b"\x00"), reset)
    mode = first(lambda f: sdo_download(f, node, 0x6060) == 8, boot)
    period = first(lambda f: sdo_download(f, node, 0x60C2) is not None, boot)
    heartbeat = first(lambda f: sdo_download(f, node, 0x1017) is not None, boot)
    mapping = first(lambda f: sdo_download(f, node, 0x1600) is not None, boot)
    start = first(lambda f: f == (NMT, bytes([0x01, node])), max(mode, period, heartbeat, mapping))
    shutdown = first(lambda f: sdo_download(f, node, 0x6040) == 0x06, boot)
    switch_on = first(lambda f: sdo_download(f, node, 0x6040) == 0x07, shutdown)
    enable = first(lambda f: sdo_download(f, node, 0x6040) == 0x0F, switch_on)
    rpdo = first(lambda f: f[0] == RPDO1 + node)
    sync = first(lambda f: f[0] == SYNC)
    assert max(start, enable) < rpdo < sync, (start, enable, rpdo, sync)


def rpdo_targets(frames, nodes) -> np.ndarray:
    """(cycles, drives) targets of the RPDO1s, checking that each SYNC follows one RPDO per drive."""
    targets, pending = [], {}
    for cob, data in frames:
        if RPDO1 < cob <= RPDO1 + 0x7F and cob - RPDO1 in nodes:
            node = cob - RPDO1
            assert node not in pending, f"two RPDOs to drive {node} without a SYNC between"
            controlword, target = struct.unpack("<Hi", data)
            assert controlword == 0x000F
            pending[node] = target
        elif cob == SYNC:
            assert sorted(pending) == sorted(nodes), f"SYNC after RPDOs of {sorted(pending)} only"
            targets.append([pending[n] for n in nodes])
            pending = {}
    assert not pending, "RPDOs after the last SYNC"
    return np.array(targets, dtype=np.int64)


def check_targets_are_the_validated_setpoints(run: Path, nodes, capture: Path | None = None) -> np.ndarray:
    """Every RPDO target equals the validated setpoint of its cycle, in counts; returns them."""
    sent = rpdo_targets(read_frames(run, capture), nodes)
    setpoints = read_setpoint_counts(run)
    stream = len(setpoints)
    assert len(sent) >= min(stream, 10)
    np.testing.assert_array_equal(sent[:min(len(sent), stream)], setpoints[:min(len(sent), stream)])
    if len(sent) > stream:                     # the hold at the end: the last setpoint, repeated
        assert np.all(sent[stream:] == setpoints[-1])
    return sent


def tpdo_positions(frames, nodes) -> list[np.ndarray]:
    """Each drive's reported positions, in order: the n-th TPDO1 answers the n-th SYNC."""
    reported = {n: [] for n in nodes}
    for cob, data in frames:
        if cob - TPDO1 in reported and len(data) == 6:
            reported[cob - TPDO1].append(struct.unpack("<Hi", data)[1])
    return [np.array(reported[n], dtype=np.int64) for n in nodes]


def check_feedback_followed(run: Path, limits_m, counts_per_meter, capture: Path | None = None) -> float:
    """The drives' actual positions followed the targets within the following-error limit.

    From the frames alone: the position in a drive's n-th TPDO1 (sampled at SYNC n)
    against the target it was following, the one sent with SYNC n - 1. Returns the
    largest following error in metres.
    """
    frames = read_frames(run, capture)
    nodes = sorted({cob - RPDO1 for cob, _ in frames if RPDO1 < cob <= RPDO1 + 0x7F})
    targets = rpdo_targets(frames, nodes)
    worst = 0.0
    for axis, reported in enumerate(tpdo_positions(frames, nodes)):
        count = min(len(reported), len(targets))
        assert count >= len(targets) - 2, f"drive {nodes[axis]} answered {len(reported)} of {len(targets)} SYNCs"
        error = np.abs(reported[1:count] - targets[:count - 1, axis]) / counts_per_meter[axis]
        assert np.all(error <= limits_m[axis]), (nodes[axis], error.max())
        worst = max(worst, float(error.max()))
    feedback = read_feedback(run)
    assert np.all(feedback[np.isfinite(feedback[:, 0]), 11:14] <= np.asarray(limits_m))
    return worst
