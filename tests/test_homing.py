"""Homing mode on the virtual bus: the drive layer's `homing.home` against the simulated drive.

Where each method must end is found here by brute force (stepping count by count from
the edge or the start to the first index pulse), not by the simulation's formula.
"""

import uuid

import can
import pytest

from orthoglide.drivers import cia402 as ds
from orthoglide.drivers import homing
from orthoglide.drivers.drive import DriveError, DriveGroup
from orthoglide.drivers.sim_drive import SimulatedDrives

PITCH = 10_000           # counts between index pulses
SWITCH = 50_000          # the home switch's edge, counts of power-on
OFFSET = -1234           # 0x607C


@pytest.fixture
def bench(request):
    start = getattr(request, "param", 20_000)
    channel = f"homing-{uuid.uuid4().hex}"
    sims = SimulatedDrives("virtual", channel, [1], positions=[start], home_switches=[SWITCH],
                           index_pitch=PITCH).start()
    bus = can.Bus(interface="virtual", channel=channel)
    group = DriveGroup(bus, [1], cycle_time=0.001, heartbeat_period=0.05, following_error_windows=[100_000],
                       timeout=0.5, boot_timeout=0.5, controller_node_id=100, controller_heartbeat_period=0.02).open()
    group.configure()
    yield sims, group.drives[0], start
    group.close()
    bus.shutdown()
    sims.stop()


def settings(method, travel=1_000_000, speeds=(2_000_000, 500_000), timeout=5.0):
    return homing.Homing(method, OFFSET, speeds, 100_000_000, travel, timeout)


def first_pulse(at: int, direction: int, strictly: bool = True) -> int:
    """The first index pulse met going `direction` from `at`, by stepping one count at a time."""
    k = at + direction if strictly else at
    while k % PITCH:
        k += direction
    return k


def physical(sims) -> float:
    drive = sims.drives[1]
    return drive.position - drive.shift


@pytest.mark.parametrize("bench", [20_000, 80_000], indirect=True)
@pytest.mark.parametrize("method", [3, 4, 5, 6, 19, 20, 21, 22])
def test_home_switch_methods_end_at_the_edge_or_the_index_beyond_it_at_the_offset(bench, method):
    sims, drive, start = bench
    assert not homing.attained(drive)
    position = homing.home(drive, settings(method))
    found = ds.HOMING_METHODS[method]
    expected = first_pulse(SWITCH, found.direction) if found.index else SWITCH
    assert position == OFFSET
    assert physical(sims) == pytest.approx(expected, abs=1e-6)
    assert homing.attained(drive)
    assert drive.state() == 'SWITCH ON DISABLED'


@pytest.mark.parametrize("method, direction", [(33, -1), (34, +1)])
def test_index_pulse_methods_end_at_the_next_pulse(bench, method, direction):
    sims, drive, start = bench
    assert homing.home(drive, settings(method)) == OFFSET
    assert physical(sims) == pytest.approx(first_pulse(start, direction), abs=1e-6)


@pytest.mark.parametrize("method", [35, 37])
def test_current_position_methods_do_not_move(bench, method):
    sims, drive, start = bench
    assert homing.home(drive, settings(method)) == OFFSET
    assert physical(sims) == start
    assert homing.attained(drive, restore=ds.MODE_CYCLIC_SYNCHRONOUS_POSITION)
    assert drive.read(ds.MODES_OF_OPERATION_DISPLAY) == ds.MODE_CYCLIC_SYNCHRONOUS_POSITION


def test_a_homing_move_farther_than_the_travel_is_halted_and_the_drive_disabled(bench):
    sims, drive, start = bench
    with pytest.raises(DriveError, match="more than the joint's whole travel"):
        homing.home(drive, settings(20, travel=10_000))
    assert drive.state() == 'SWITCH ON DISABLED'
    assert not homing.attained(drive)
    assert physical(sims) < start + 10_000 + 2_000_000 * 0.05      # stopped within a few polls


def test_a_method_the_drive_cannot_do_is_a_homing_error(bench):
    sims, drive, start = bench
    sims.drives[1].index_pitch = None
    with pytest.raises(DriveError, match="homing error"):
        homing.home(drive, settings(34))
    assert drive.state() == 'SWITCH ON DISABLED'


def test_homing_that_takes_too_long_times_out_disabled(bench):
    sims, drive, start = bench
    with pytest.raises(DriveError, match="did not end within 0.1 s"):
        homing.home(drive, settings(20, speeds=(1000, 1000), timeout=0.1))
    assert drive.state() == 'SWITCH ON DISABLED'


def test_the_reference_survives_reset_communication_but_not_reset_node(bench):
    sims, drive, start = bench
    homing.home(drive, settings(37))
    with sims._lock:
        sims.drives[1].on_nmt(ds.NMT_RESET_COMMUNICATION)
    assert homing.attained(drive)
    with sims._lock:
        sims.drives[1].on_nmt(ds.NMT_RESET_NODE)
    assert not homing.attained(drive)


def test_the_homing_state_is_not_asked_of_an_enabled_drive(bench):
    sims, drive, start = bench
    drive.start()
    drive.enable(drive.position())
    with pytest.raises(DriveError, match="is enabled"):
        homing.attained(drive)
    assert drive.read(ds.MODES_OF_OPERATION_DISPLAY) == ds.MODE_CYCLIC_SYNCHRONOUS_POSITION
