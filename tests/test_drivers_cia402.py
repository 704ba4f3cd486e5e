"""CiA 402 / CiA 301 tables against the standard, and the drive's EDS against the tables."""

import canopen
import pytest
from canopen.objectdictionary import ODVariable

from orthoglide.drivers import EDS_PATH
from orthoglide.drivers import cia402 as ds

SOD, RTSO, SO, OE = 'SWITCH ON DISABLED', 'READY TO SWITCH ON', 'SWITCHED ON', 'OPERATION ENABLED'
QSA, FRA, FAULT, NRTSO = 'QUICK STOP ACTIVE', 'FAULT REACTION ACTIVE', 'FAULT', 'NOT READY TO SWITCH ON'

# CiA 402 (IEC 61800-7-201) state machine, transition number: (from, controlword, to),
# written with the standard's bit patterns rather than the module's constants.
STANDARD_TRANSITIONS = {
    '2': (SOD, 0x06, RTSO), '3': (RTSO, 0x07, SO), '3+4': (RTSO, 0x0F, OE), '4': (SO, 0x0F, OE),
    '5': (OE, 0x07, SO), '6': (SO, 0x06, RTSO), '7 dv': (RTSO, 0x00, SOD), '7 qs': (RTSO, 0x02, SOD),
    '8': (OE, 0x06, RTSO), '9': (OE, 0x00, SOD), '10 dv': (SO, 0x00, SOD), '10 qs': (SO, 0x02, SOD),
    '11': (OE, 0x02, QSA), '12': (QSA, 0x00, SOD), '15': (FAULT, 0x80, SOD), '16': (QSA, 0x0F, OE),
}
# Statusword patterns (bits 6, 5, 3, 2, 1, 0) of CiA 402 table "state coding".
STANDARD_STATUSWORDS = {
    0x0000: NRTSO, 0x0040: SOD, 0x0060: SOD, 0x0021: RTSO, 0x0023: SO, 0x0027: OE,
    0x0007: QSA, 0x000F: FRA, 0x002F: FRA, 0x0008: FAULT, 0x0028: FAULT,
}


def test_transition_table_is_exactly_the_standards():
    expected = {(frm, ds.command_of(cw, 0)): to for frm, cw, to in STANDARD_TRANSITIONS.values()}
    assert ds.TRANSITIONS == expected
    assert ds.AUTOMATIC == {NRTSO: SOD, FRA: FAULT}


@pytest.mark.parametrize("number", STANDARD_TRANSITIONS)
def test_each_transition_goes_where_the_standard_says(number):
    frm, controlword, to = STANDARD_TRANSITIONS[number]
    assert ds.TRANSITIONS[frm, ds.command_of(controlword, previous=0)] == to


@pytest.mark.parametrize("statusword, state", STANDARD_STATUSWORDS.items())
def test_state_of_decodes_the_standard_patterns_whatever_the_other_bits(statusword, state):
    assert ds.state_of(statusword) == state
    assert ds.state_of(statusword | 0xFF90) == state          # bits 4, 7, 8..15 do not matter


def test_each_states_own_statusword_decodes_to_it():
    for state, (mask, value) in ds.SW_STATES.items():
        assert ds.state_of(value) == state


@pytest.mark.parametrize("controlword, command", [
    (0x0006, ds.CW_SHUTDOWN), (0x0016, ds.CW_SHUTDOWN), (0x0106, ds.CW_SHUTDOWN),
    (0x0007, ds.CW_SWITCH_ON), (0x000F, ds.CW_ENABLE_OPERATION), (0x010F, ds.CW_ENABLE_OPERATION),
    (0x0000, ds.CW_DISABLE_VOLTAGE), (0x0004, ds.CW_DISABLE_VOLTAGE), (0x000D, ds.CW_DISABLE_VOLTAGE),
    (0x0002, ds.CW_QUICK_STOP), (0x000B, ds.CW_QUICK_STOP),
])
def test_command_of_follows_the_controlword_bit_table(controlword, command):
    assert ds.command_of(controlword, previous=0) == command


def test_fault_reset_acts_on_the_rising_edge_of_bit_7_only():
    assert ds.command_of(0x0080, previous=0x0000) == ds.CW_FAULT_RESET
    assert ds.command_of(0x008F, previous=0x000F) == ds.CW_FAULT_RESET
    for low_bits in (0x00, 0x02, 0x06, 0x07, 0x0F):              # held high: no command at all
        assert ds.command_of(0x0080 | low_bits, previous=0x0080) is None


def _walk(state, path, target):
    """Follow a controller path through the drive's tables; the states visited."""
    seen, previous = [state], 0
    while state != target:
        assert len(seen) < 10, seen
        for controlword in path[state]:
            state = ds.TRANSITIONS.get((state, ds.command_of(controlword, previous)), state)
            previous = controlword
        state = ds.AUTOMATIC.get(state, state)
        seen.append(state)
    return seen


@pytest.mark.parametrize("start", list(ds.SW_STATES))
def test_enable_path_reaches_operation_enabled_from_every_state(start):
    assert _walk(start, ds.ENABLE_PATH, OE)[-1] == OE


@pytest.mark.parametrize("start", list(ds.SW_STATES))
def test_disable_path_reaches_switch_on_disabled_from_every_state(start):
    assert _walk(start, ds.DISABLE_PATH, SOD)[-1] == SOD


def test_enable_path_from_switch_on_disabled_is_shutdown_switch_on_enable():
    assert _walk(SOD, ds.ENABLE_PATH, OE) == [SOD, RTSO, SO, OE]


def test_nmt_codes_are_the_standards():
    assert (ds.NMT_START, ds.NMT_STOP, ds.NMT_ENTER_PRE_OPERATIONAL, ds.NMT_RESET_NODE,
            ds.NMT_RESET_COMMUNICATION) == (0x01, 0x02, 0x80, 0x81, 0x82)
    assert (ds.NMT_INITIALISING, ds.NMT_STOPPED, ds.NMT_OPERATIONAL, ds.NMT_PRE_OPERATIONAL) == (0, 4, 5, 0x7F)


@pytest.mark.parametrize("seconds, value_index", [
    (0.001, (1, -3)), (0.002, (2, -3)), (0.0025, (25, -4)), (0.0125, (125, -4)), (0.01, (1, -2)),
    (0.5, (5, -1)), (2.0, (2, 0)), (255.0, (255, 0)),
])
def test_interpolation_period_is_value_times_ten_to_the_index(seconds, value_index):
    assert ds.interpolation_period(seconds) == value_index
    assert ds.period_of(*value_index) == pytest.approx(seconds)


@pytest.mark.parametrize("seconds", [0.0, 256.0, 1e-7, 0.00123456])
def test_interpolation_period_refuses_what_0x60C2_cannot_say(seconds):
    with pytest.raises(ValueError):
        ds.interpolation_period(seconds)


def test_mapping_entries_are_index_subindex_length():
    assert [e.mapping for e in ds.RPDO1_MAPPING] == [0x60400010, 0x607A0020]
    assert [e.mapping for e in ds.TPDO1_MAPPING] == [0x60410010, 0x60640020]


# ---------------------------------------------------------------- the EDS

def _entries():
    return {name: value for name, value in vars(ds).items() if isinstance(value, ds.Entry)}


def test_eds_loads_in_canopen_with_node_id_substituted():
    od = canopen.import_od(str(EDS_PATH), 5)
    assert od[0x1000].default == 0x00020192                       # CiA 402 servo drive
    assert od[0x1400][1].default == 0x205 and od[0x1800][1].default == 0x185
    assert od[0x1014].default == 0x85 and od[0x1200][2].default == 0x585
    assert od[0x6502].default >> 7 & 1                             # CSP supported


def test_eds_has_every_object_of_the_table_with_its_size():
    od = canopen.import_od(str(EDS_PATH), 1)
    for name, entry in _entries().items():
        variable = od.get_variable(entry.index, entry.subindex)
        assert isinstance(variable, ODVariable), name
        assert len(variable) == entry.bits, name


def test_eds_has_the_mandatory_objects_and_the_pdo_defaults_are_the_loops_mapping():
    od = canopen.import_od(str(EDS_PATH), 1)
    for index in (0x1000, 0x1001, 0x1018, 0x1017):
        assert index in od
    assert [od[0x1600][n].default for n in (1, 2)] == [e.mapping for e in ds.RPDO1_MAPPING]
    assert [od[0x1A00][n].default for n in (1, 2)] == [e.mapping for e in ds.TPDO1_MAPPING]
    assert od[0x1800][2].default == 1
    for entry in ds.RPDO1_MAPPING + ds.TPDO1_MAPPING:
        assert od.get_variable(entry.index, entry.subindex).pdo_mappable
