"""Worst-case CAN bus load: exact bit counts and the refusal above the ceiling."""

import pytest

from orthoglide.drivers.busload import (BusLoadError, check_load, csp_payload_sizes, cycle_bits,
                             frame_bits, load)


def test_frame_bits_follow_the_worst_case_stuffing_formula():
    assert frame_bits(0) == 47 + 0 + 33 // 4 == 55
    assert frame_bits(6) == 47 + 48 + 81 // 4 == 115
    assert frame_bits(8) == 47 + 64 + 97 // 4 == 135


@pytest.mark.parametrize("n_bytes", [-1, 9, 2.0, True])
def test_frame_bits_rejects_what_a_classical_frame_cannot_carry(n_bytes):
    with pytest.raises(ValueError):
        frame_bits(n_bytes)


def test_csp_frame_set_is_sync_then_one_rpdo_and_one_tpdo_per_drive():
    assert csp_payload_sizes(3) == (0, 6, 6, 6, 6, 6, 6)
    assert csp_payload_sizes(0) == (0,)


def test_three_drive_csp_cycle_is_745_bits_and_74_5_percent_at_1_mbit_1_ms():
    sizes = csp_payload_sizes(3)
    assert cycle_bits(sizes) == 745
    assert load(sizes, 1_000_000, 0.001) == pytest.approx(0.745)


def test_default_machine_is_refused_with_the_numbers_and_what_would_fit():
    with pytest.raises(BusLoadError) as caught:
        check_load(csp_payload_sizes(3), 1_000_000, 0.001)
    message = str(caught.value)
    for figure in ("745 bits", "74.5 %", "70 % ceiling", "allows 700",
                   "at least 1.065 ms",            # 745 / (0.7 * 1 Mbit/s) = 1.0643 ms, rounded up
                   "at least 1064286 bit/s", "beyond the 1000 kbit/s", "45 fewer bits"):
        assert figure in message


def test_check_passes_under_and_exactly_at_the_ceiling():
    assert check_load(csp_payload_sizes(2), 1_000_000, 0.001) == pytest.approx(0.515)
    assert check_load(csp_payload_sizes(3), 1_000_000, 0.001, ceiling=0.745) == pytest.approx(0.745)
    assert check_load(csp_payload_sizes(3), 1_000_000, 0.001065) <= 0.70


def test_suggested_bitrate_fits_when_it_is_within_classical_can():
    with pytest.raises(BusLoadError, match="at least 532143 bit/s, or"):
        check_load(csp_payload_sizes(3), 500_000, 0.002)
    assert check_load(csp_payload_sizes(3), 532_143, 0.002) <= 0.70
