"""Frame codec: exact bytes, round trips, the vectorised pre-encoder; metres <-> counts."""

import numpy as np
import pytest

from orthoglide.drivers import frames
from orthoglide.drivers.scaling import ScalingError, to_counts, to_meters


def test_cob_ids_are_the_cia301_predefined_set():
    node = 3
    assert (frames.NMT, frames.SYNC, frames.EMCY + node, frames.TPDO1 + node, frames.RPDO1 + node,
            frames.SDO_RESPONSE + node, frames.SDO_REQUEST + node, frames.HEARTBEAT + node) == \
           (0x000, 0x080, 0x083, 0x183, 0x203, 0x583, 0x603, 0x703)


def test_rpdo1_is_controlword_then_target_little_endian():
    assert frames.encode_rpdo1(0x000F, 0x12345678) == bytes.fromhex("0f00 78563412")
    assert frames.encode_rpdo1(0x0006, -2) == bytes.fromhex("0600 feffffff")
    assert frames.decode_rpdo1(bytes.fromhex("0f00 78563412")) == (0x000F, 0x12345678)


def test_tpdo1_is_statusword_then_position_little_endian():
    assert frames.encode_tpdo1(0x1237, -1000) == bytes.fromhex("3712 18fcffff")
    assert frames.decode_tpdo1(bytes.fromhex("3712 18fcffff")) == (0x1237, -1000)


def test_nmt_heartbeat_and_emcy_payloads():
    assert frames.encode_nmt(0x81, 2) == b"\x81\x02"
    assert frames.encode_heartbeat(0x05) == b"\x05"
    assert frames.encode_emcy(0x8611, 0x21) == bytes.fromhex("1186 21 0000000000")
    assert frames.decode_emcy(bytes.fromhex("1023 03 0000000000")) == (0x2310, 0x03)


def test_dtypes_are_the_pdo_layouts():
    assert frames.RPDO1_DTYPE.itemsize == frames.TPDO1_DTYPE.itemsize == frames.PDO1_BYTES == 6
    record = np.zeros(1, frames.TPDO1_DTYPE)
    record.view(np.uint8)[:] = np.frombuffer(frames.encode_tpdo1(0x0237, -5), np.uint8)
    assert (record["statusword"][0], record["position_actual_value"][0]) == (0x0237, -5)


def test_sync_is_an_empty_frame_at_0x080():
    sync = frames.sync_message()
    assert (sync.arbitration_id, sync.dlc, bytes(sync.data), sync.is_extended_id) == (0x080, 0, b"", False)


# ---------------------------------------------------------------- scaling

CPM = np.array([1e8, 1e8, 5e7])
SIGN = np.array([1, -1, 1])
OFFSET = np.array([0.0, 0.25, -0.5])


def test_counts_are_sign_times_position_minus_offset_times_scale():
    position = np.array([[0.1, 0.5, 0.0], [-1.0, 0.25, 1.5]])
    counts = to_counts(position, CPM, SIGN, OFFSET)
    assert counts.dtype == np.int32
    assert counts.tolist() == [[10_000_000, -25_000_000, 25_000_000], [-100_000_000, 0, 100_000_000]]


def test_meters_to_counts_and_back_is_exact_to_a_count():
    rng = np.random.default_rng(1)
    position = rng.uniform(-1.0, 1.5, (1000, 3))
    back = to_meters(to_counts(position, CPM, SIGN, OFFSET), CPM, SIGN, OFFSET)
    assert np.all(np.abs(back - position) <= 0.5 / CPM + 1e-15)


def test_counts_round_to_the_nearest():
    assert to_counts(np.array([1.4e-8, 1.6e-8, -1.6e-8]), 1e8, 1, 0.0).tolist() == [1, 2, -2]


@pytest.mark.parametrize("position", [21.48, -21.48, np.nan, np.inf])
def test_positions_beyond_int32_counts_are_refused(position):
    with pytest.raises(ScalingError):
        to_counts(np.array([0.0, position]), 1e8, 1, 0.0)


def test_the_int32_limits_themselves_are_accepted():
    counts = to_counts(np.array([2**31 - 1, -2**31]) / 1e8, 1e8, 1, 0.0)
    assert counts.tolist() == [2**31 - 1, -2**31]
