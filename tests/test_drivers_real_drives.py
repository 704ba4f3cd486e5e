"""The drive layer against drives with real drives' manners, built from vendor EDS files.

Real parts only, on python-can's virtual bus: simulated drives loading maxon's EPOS4 DCF
and an iPOS-like EDS (cp1252, TPDO2 on every SYNC, no 0x603F), a `DriveGroup` on the
controller's own connection and a capture connection that sees every frame.
"""

import time
import uuid
from pathlib import Path

import can
import canopen
import numpy as np
import pytest

from orthoglide.drivers import EDS_PATH
from orthoglide.drivers import cia402 as ds
from orthoglide.drivers import eds, frames
from orthoglide.drivers.busload import cycle_bits, frame_bits
from orthoglide.drivers.drive import DriveError, DriveGroup
from orthoglide.drivers.pdo import PdoLayout
from orthoglide.drivers.sim_drive import SimulatedDrives

DATA = Path(__file__).parent / "data" / "eds"
EPOS4 = DATA / "maxon-epos4-50-15.dcf"        # node 1's DCF: its COB-IDs are node 1's
IPOS = DATA / "ipos-like.eds"
NO_CSP = DATA / "no-csp.eds"
NODES = (1, 2)
CONTROLLER = 100
SYNC = frames.sync_message()


class Bench:
    def __init__(self, sim_eds, group_eds=None, **sim_options):
        self.channel = f"real-{uuid.uuid4().hex}"
        self.capture = can.Bus(interface="virtual", channel=self.channel)
        self.sims = SimulatedDrives("virtual", self.channel, NODES, positions=[100, -200], eds=sim_eds,
                                    **sim_options).start()
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.group_eds = sim_eds if group_eds is None else group_eds
        self.group = None

    def open_group(self, **options):
        options = {"controller_node_id": CONTROLLER, "controller_heartbeat_period": 0.02, **options}
        self.group = DriveGroup(self.bus, NODES, cycle_time=0.001, heartbeat_period=0.05,
                                following_error_windows=[100_000] * 2, eds=self.group_eds,
                                timeout=0.5, boot_timeout=0.5, **options).open()
        return self.group

    def cycles(self, n, targets=None):
        """n cycles of SYNC, and with `targets` (counts) the group's RPDO1s holding them."""
        for _ in range(n):
            if targets is None:
                self.bus.send(SYNC)
            else:
                self.group.send_targets(targets)
            time.sleep(0.001)

    def frames(self):
        """Every frame so far (heartbeats keep coming: what is queued after a short settle)."""
        time.sleep(0.05)
        seen = []
        while (msg := self.capture.recv(0)) is not None:
            seen.append((msg.arbitration_id, bytes(msg.data), msg.timestamp))
        return seen

    def close(self):
        if self.group is not None:
            self.group.close()
        self.bus.shutdown()
        self.sims.stop()
        self.capture.shutdown()
        assert self.sims.failure is None


@pytest.fixture
def benches():
    made = []
    yield lambda *a, **k: made.append(Bench(*a, **k)) or made[-1]
    for bench in made:
        bench.close()


def sdo_downloads(seen, node):
    return [(int.from_bytes(d[1:3], "little"), d[3], int.from_bytes(d[4:8], "little"))
            for cob, d, _ in seen if cob == frames.SDO_REQUEST + node and d[0] & 0xE0 == 0x20]


# ---------------------------------------------------------------- EDS files as vendors ship them

def test_a_cp1252_eds_without_default_values_loads_where_plain_canopen_fails():
    with pytest.raises(UnicodeDecodeError):
        canopen.import_od(str(IPOS), 1)
    od = eds.load(IPOS, 3)
    assert ds.ERROR_CODE.index not in od                        # no 0x603F, as the drive has none
    assert eds.value(od, ds.COMMUNICATION_CYCLE_PERIOD) == 0    # no DefaultValue: the zero of its type
    assert eds.value(od, ds.Entry(0x1801, 1, 32)) == 0x280 + 3  # $NODEID resolved
    assert [p.name for p in eds.pdos(od)] == [f"{d}PDO{n}" for d in "RT" for n in (1, 2, 3, 4)]


def test_a_utf8_file_with_a_byte_order_mark_loads(tmp_path):
    path = tmp_path / "bom.eds"
    path.write_bytes(b"\xef\xbb\xbf" + EDS_PATH.read_bytes())
    assert eds.value(eds.load(path, 1), ds.DEVICE_TYPE) == eds.value(eds.load(EDS_PATH, 1), ds.DEVICE_TYPE)


def test_pdo_layout_is_read_from_the_mapping_parameters():
    od = eds.load(EPOS4, 1)
    layout = PdoLayout.from_od(od, 0x1A00)                      # maxon's TPDO1: statusword + 0x6061
    assert layout.entries == (ds.STATUSWORD, ds.Entry(0x6061, 0, 8))
    assert layout.dtype.names == ("statusword", "modes_of_operation_display") and layout.nbytes == 3
    assert layout.decode(layout.struct.pack(0x1237, -3)).tolist() == (0x1237, -3)
    ours = PdoLayout.of(od, ds.TPDO1_MAPPING)
    assert ours.nbytes == 6 and ours.dtype == frames.TPDO1_DTYPE


# ---------------------------------------------------------------- the simulated drive's manners

def test_simulated_drive_sends_its_default_pdos_until_they_are_disabled(benches):
    bench = benches(IPOS)
    bench.bus.send(frames.message(frames.NMT, frames.encode_nmt(ds.NMT_START, 0)))
    time.sleep(0.05)
    bench.frames()
    bench.cycles(10)
    ids = [cob for cob, _, _ in bench.frames()]
    for node in NODES:                                          # TPDO1 and TPDO2 on every SYNC
        assert ids.count(frames.TPDO1 + node) == 10 and ids.count(0x280 + node) == 10


def test_epos4_dcf_sends_three_tpdos_per_sync_out_of_the_box(benches):
    bench = benches([EPOS4, IPOS])
    bench.bus.send(frames.message(frames.NMT, frames.encode_nmt(ds.NMT_START, 0)))
    time.sleep(0.05)
    bench.frames()
    bench.cycles(5)
    ids = [cob for cob, _, _ in bench.frames()]
    assert [ids.count(base + 1) for base in (0x180, 0x280, 0x380, 0x480)] == [5, 5, 5, 0]


# ---------------------------------------------------------------- bring-up leaves nothing to chance

@pytest.mark.parametrize("path", [[EPOS4, IPOS], IPOS], ids=["epos4+ipos-like", "ipos-like"])
def test_bring_up_disables_every_other_pdo_and_the_bus_carries_what_the_load_counts(benches, path):
    bench = benches(path)
    # a consumer time of 0.3 s: a collector pause of the whole test run must not lose a beat here
    group = bench.open_group(controller_heartbeat_period=0.1)
    counts = group.bring_up()
    group.feedback.reset()
    bench.frames()
    bench.cycles(600, targets=counts)
    seen = bench.frames()
    group.bring_down()
    window = [f for f in seen if f[0] != frames.NMT and f[0] & 0x780 != frames.SDO_REQUEST
              and f[0] & 0x780 != frames.SDO_RESPONSE]
    ids = {cob for cob, _, _ in window}
    expected = {frames.SYNC, *(frames.RPDO1 + n for n in NODES), *(frames.TPDO1 + n for n in NODES),
                *(frames.HEARTBEAT + n for n in NODES), frames.HEARTBEAT + CONTROLLER}
    assert ids == expected
    # per cycle: SYNC, an RPDO1 and a TPDO1 per drive, exactly; heartbeats by their periods
    cyclic = [f for f in window if f[0] & 0x780 != frames.HEARTBEAT]
    per_cycle = group.frames_per_cycle()
    assert sum(frame_bits(len(d)) for _, d, _ in cyclic) == 600 * cycle_bits(per_cycle[:1 + 2 * len(NODES)])
    elapsed = window[-1][2] - window[0][2]
    for cob_id, period in [(frames.HEARTBEAT + n, 0.05) for n in NODES] + [(frames.HEARTBEAT + CONTROLLER, 0.1)]:
        beats = sum(f[0] == cob_id for f in window)
        # the producers are threads: a late wake-up loses a beat now and then, never the period
        assert abs(beats - elapsed / period) <= max(2, 0.1 * elapsed / period), (cob_id, beats, elapsed)
    assert [rate for _, rate in per_cycle[1 + 2 * len(NODES):]] == pytest.approx([0.02, 0.02, 0.01])
    assert group.feedback.received_cycle.tolist() == [599, 599]


def test_the_controllers_heartbeat_keeps_its_period_on_the_grid_when_the_loop_misses_cycles(benches):
    """In the cyclic phase the loop sends the heartbeat in the first cycle it sends of each
    period of the clock's grid: missed cycles do not stretch the period (a slow loop is not
    a dead one), and cycles that are never sent carry no beat."""
    bench = benches([EPOS4, IPOS])
    group = bench.open_group(controller_heartbeat_period=0.01)           # 10 cycles of 1 ms
    counts = group.bring_up()
    bench.frames()
    sent = [0, 1, 2, 9, 10, 25, 26, 47, 50, 51]                          # grid cycles a slow loop sent
    with group.cyclic():
        for cycle in sent:
            group.send_targets(counts, cycle=cycle)
    seen = [cob for cob, _, _ in bench.frames()]
    group.bring_down()
    syncs = [i for i, cob in enumerate(seen) if cob == frames.SYNC]
    assert len(syncs) == len(sent)
    beats = [i for i, cob in enumerate(seen[:syncs[-1]]) if cob == frames.HEARTBEAT + CONTROLLER]
    beaten = [sent[max(k for k, at in enumerate(syncs) if at < beat)] for beat in beats]
    assert beaten == [0, 10, 25, 47, 50]


def test_bring_up_writes_the_disables_the_tpdo1_timers_and_the_watchdogs(benches):
    bench = benches([EPOS4, IPOS])
    group = bench.open_group()
    group.configure()
    seen = bench.frames()
    for node in NODES[:1]:
        writes = sdo_downloads(seen, node)
        for cob in (0x300, 0x400, 0x500):                       # RPDO2..4
            assert (0x1401 + (cob - 0x300) // 0x100, 1, 0x80000000 | cob + node) in writes
        for n, cob in enumerate((0x280, 0x380, 0x480), start=1):     # TPDO2..4
            assert (0x1800 + n, 1, 0x80000000 | cob + node) in writes
        assert (0x1800, 3, 0) in writes                         # maxon's TPDO1 has no event timer
        assert not any(w[:2] == (0x1800, 5) for w in writes)
        assert (0x1016, 1, CONTROLLER << 16 | 60) in writes     # 3 controller periods of 20 ms
        assert (0x1029, 1, 0) in writes and (0x6007, 0, 1) in writes
        assert (0x6060, 0, 8) in writes
    ipos = sdo_downloads(seen, 2)
    assert (0x1800, 3, 0) in ipos and (0x1800, 5, 0) in ipos
    assert ipos.index((0x1800, 5, 0)) < ipos.index((0x1800, 1, 0x40000182))   # while TPDO1 is invalid


def test_bring_up_sets_the_quick_stop_ramp_where_the_drive_lets_it(benches):
    """EPOS4: 0x6085 and 0x605A writable, both written; iPOS-like: no 0x6085, 0x605A read-only
    (6, a ramp), only read."""
    bench = benches([EPOS4, IPOS])
    bench.open_group(quick_stop_decelerations=[2_000_000, None]).configure()
    seen = bench.frames()
    epos = sdo_downloads(seen, 1)
    assert (0x6085, 0, 2_000_000) in epos and (0x605A, 0, ds.QUICK_STOP_RAMP_THEN_HOLD) in epos
    assert epos.index((0x605A, 0, 6)) < epos.index((0x6060, 0, 8))
    assert not any(w[0] in (0x6085, 0x605A) for w in sdo_downloads(seen, 2))
    assert bench.sims.drives[1].node.sdo[0x6085].raw == 2_000_000


def with_quick_stop_option(source: Path, code: int, path: Path) -> Path:
    """A copy of an EDS whose read-only 0x605A (6 in both files used here) holds `code`, in the
    source's own encoding (the iPOS-like file is cp1252)."""
    text = source.read_bytes().decode("cp1252")
    default = text.index("DefaultValue=6", text.index("[605A]"))
    path.write_bytes((text[:default] + f"DefaultValue={code}" + text[default + len("DefaultValue=6"):]).encode("cp1252"))
    return path


def test_a_read_only_quick_stop_option_that_would_not_ramp_is_refused_before_any_write(benches, tmp_path):
    coasting = with_quick_stop_option(IPOS, 0, tmp_path / "coasting.eds")     # disable drive: it would coast
    bench = benches(coasting)
    with pytest.raises(DriveError, match=r"drive 1 .*quick stop option code \(0x605A, read-only\) is 0: an E-stop "
                                         r"would not decelerate on the quick stop ramp"):
        bench.open_group().configure()
    assert sdo_downloads(bench.frames(), 1) == []


def test_a_drive_that_disables_after_its_quick_stop_ramp_is_accepted_and_ramps(benches, tmp_path):
    """Quick stop option code 2 (read-only): the drive ramps at 0x6085, then SWITCH ON DISABLED."""
    ramping = with_quick_stop_option(Path(EDS_PATH), 2, tmp_path / "ramp-then-disable.eds")
    bench = benches(ramping)
    group = bench.open_group(quick_stop_decelerations=[1_000_000, 1_000_000])
    start = group.bring_up()
    targets = start.astype(np.int64)
    for k in range(1, 41):                  # accelerate at 10^6 counts/s^2 for 40 ms: 40,000 counts/s
        targets = start + round(1e6 * (k * 0.001) ** 2 / 2)
        bench.cycles(1, targets)
    time.sleep(0.01)
    sim = bench.sims.drives[1]
    moving = sim.velocity
    for _ in range(80):                     # 40 ms of ramp at the same rate, then at rest
        group.send_targets(targets, ds.CW_QUICK_STOP)
        time.sleep(0.001)
    time.sleep(0.05)
    assert 30_000 < moving < 45_000
    assert sim.velocity == 0.0 and sim.state == 'SWITCH ON DISABLED'
    travelled = sim.position - (start[0] + round(1e6 * 0.04 ** 2 / 2))
    assert abs(travelled - moving ** 2 / 2e6) < 0.1 * moving ** 2 / 2e6      # v^2 / 2a on the ramp (+ the lag)
    group.bring_down()


def test_modes_of_operation_display_is_polled_until_it_shows_csp(benches):
    bench = benches(IPOS, mode_switch_delay=0.1)
    assert bench.open_group().configure().tolist() == [100, -200]


def test_a_drive_that_never_shows_csp_is_refused_naming_0x6061(benches):
    bench = benches(IPOS, mode_switch_delay=5.0)
    with pytest.raises(DriveError, match=r"drive 1 .*0x6061.* not CSP, 0.2 s after"):
        bench.open_group(mode_timeout=0.2).configure()


def test_a_drive_powering_up_in_fault_is_reset_without_0x603f(benches):
    bench = benches(IPOS, power_on_fault=ds.EMCY_GENERIC)
    assert {d.state for d in bench.sims.drives.values()} == {'FAULT'}
    group = bench.open_group()
    group.bring_up()
    assert {d.state for d in bench.sims.drives.values()} == {'OPERATION ENABLED'}
    group.bring_down()


def test_an_eds_without_csp_is_refused_before_the_bus_is_touched(benches):
    bench = benches(EDS_PATH, group_eds=NO_CSP)
    with pytest.raises(DriveError, match=r"drive 1 .*no-csp.eds says supported drive modes \(0x6502\) "
                                         r"= 0x00000001: no Cyclic Synchronous Position"):
        bench.open_group()
    assert bench.frames() == [] or all(cob & 0x780 == frames.HEARTBEAT for cob, _, _ in bench.frames())


def test_a_drive_whose_0x6502_says_no_csp_gets_no_sdo_write(benches):
    bench = benches(NO_CSP, group_eds=EDS_PATH)
    with pytest.raises(DriveError, match=r"drive 1 .*0x6502 read from the drive says .* no Cyclic"):
        bench.open_group().configure()
    assert sdo_downloads(bench.frames(), 1) == []


@pytest.mark.parametrize("reset, command", [("node", 0x81), ("communication", 0x82), ("none", 0x80)])
def test_nmt_reset_is_what_the_machine_file_asks(benches, reset, command):
    bench = benches(EDS_PATH)
    bench.open_group(nmt_reset=reset).configure()
    nmt = [d for cob, d, _ in bench.frames() if cob == frames.NMT]
    assert nmt == [bytes([command, n]) for n in NODES]


def test_drives_leave_operation_enabled_when_the_controllers_heartbeat_stops(benches):
    bench = benches(IPOS)
    group = bench.open_group()
    counts = group.bring_up()
    bench.cycles(200, targets=counts)
    assert {d.state for d in bench.sims.drives.values()} == {'OPERATION ENABLED'}
    group._heartbeat.stop()                                     # the controller dies
    stopped = time.monotonic()
    while time.monotonic() - stopped < 1.0 and any(d.state == 'OPERATION ENABLED'
                                                    for d in bench.sims.drives.values()):
        time.sleep(0.005)
    assert time.monotonic() - stopped < 0.06 + 0.1              # consumer time 60 ms, one late beat
    assert {d.state for d in bench.sims.drives.values()} == {'FAULT'}
    assert {d.nmt_state for d in bench.sims.drives.values()} == {ds.NMT_PRE_OPERATIONAL}
    assert {d.error_code for d in bench.sims.drives.values()} == {ds.EMCY_HEARTBEAT}
