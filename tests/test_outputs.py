"""Tool outputs: which writes each event makes, their answers, and bring-up on real SDO servers.

The nodes are real: simulated drives (canopen's SDO server on the project's EDS, which has
0x60FE) and a CiA 401 I/O node (canopen's `LocalNode` with 0x1000 and 0x6200), on
python-can's virtual bus.
"""

import struct
import uuid

import can
import canopen
import pytest

from orthoglide.drivers import cia402 as ds
from orthoglide.drivers import frames
from orthoglide.drivers.outputs import (ANSWER_TIMEOUT, DIGITAL_OUTPUTS, Output, OutputAnswers, OutputError,
                                        OutputNodes, download_frame, event_writes, output_entry)
from orthoglide.drivers.sim_drive import SimulatedDrives

IO = ds.Entry(0x6200, 1, 8)
WIRING = (Output("spindle", 2, DIGITAL_OUTPUTS, 16), Output("spindle_reverse", 2, DIGITAL_OUTPUTS, 17),
          Output("coolant_flood", 10, IO, 0), Output("coolant_mist", 10, IO, 3))


def writes_of(messages):
    """(node, index, subindex, value) of expedited download frames."""
    out = []
    for msg in messages:
        command, index, subindex, value = struct.unpack("<BHBI", msg.data)
        size = {0x2F: 1, 0x2B: 2, 0x23: 4}[command]
        out.append((msg.arbitration_id - 0x600, index, subindex, value & ((1 << 8 * size) - 1)))
    return out


def test_each_event_writes_the_whole_value_of_the_objects_it_changes():
    kinds = ["spindle_speed", "spindle_cw", "coolant_flood", "spindle_ccw", "coolant_mist", "coolant_off",
             "spindle_stop", "dwell", "spindle_stop"]
    writes = [writes_of(w) for w in event_writes(WIRING, kinds)]
    assert writes == [
        [],                                                   # S: no output
        [(2, 0x60FE, 1, 1 << 16)],                            # M3: spindle on, forward
        [(10, 0x6200, 1, 0b0001)],                            # M8
        [(2, 0x60FE, 1, 1 << 16 | 1 << 17)],                  # M4: on, reverse
        [(10, 0x6200, 1, 0b1001)],                            # M7 with M8 on
        [(10, 0x6200, 1, 0)],                                 # M9: both off
        [(2, 0x60FE, 1, 0)],                                  # M5
        [],
        [],                                                   # M5 again: nothing changes
    ]
    assert [m.data[0] for w in event_writes(WIRING, kinds) for m in w] == [0x23, 0x2F, 0x23, 0x2F, 0x2F, 0x23]


def test_only_the_two_kinds_of_output_object_are_taken():
    assert output_entry("0x60FE:1") == DIGITAL_OUTPUTS and output_entry("0x6200:4") == ds.Entry(0x6200, 4, 8)
    for wrong in ("0x60FE:2", "0x6200:0", "0x6300:1", "0x6041:0"):
        with pytest.raises(ValueError, match="the outputs are 0x60FE:1"):
            output_entry(wrong)


def answer(node, command, index, subindex, code=0):
    return frames.message(0x580 + node, struct.pack("<BHBI", command, index, subindex, code))


def test_every_write_must_be_answered_in_time_and_an_abort_is_a_fault():
    write = download_frame(10, IO, 1)
    answers = OutputAnswers([2, 10])
    answers.sent(write, 100.0)
    answers.on_message(answer(10, 0x60, 0x6200, 1))
    assert answers.poll(101.0) is None                                        # answered: nothing pending
    answers.sent(write, 200.0)
    answers.on_message(answer(10, 0x60, 0x6200, 2))                           # another object's answer
    assert answers.poll(200.0 + ANSWER_TIMEOUT) is None
    assert answers.poll(200.0 + ANSWER_TIMEOUT + 1e-3) == ("output node 10: no answer to the write of 0x6200:1 "
                                                           "within 50 ms")
    aborted = OutputAnswers([10])
    aborted.sent(write, 0.0)
    aborted.on_message(answer(10, 0x80, 0x6200, 1, 0x06090011))
    assert aborted.poll(0.001) == "output node 10: the write of 0x6200:1 aborted, code 0x06090011"


def io_node(network, node_id, device_type=0x00000191):
    """A CiA 401 node: device type and one 8-bit output block, served by canopen."""
    od = canopen.ObjectDictionary()
    device = canopen.objectdictionary.ODVariable("Device type", 0x1000, 0)
    device.data_type, device.access_type, device.default = canopen.objectdictionary.UNSIGNED32, "ro", device_type
    od.add_object(device)
    block = canopen.objectdictionary.ODArray("Write outputs 8-bit", 0x6200)
    count = canopen.objectdictionary.ODVariable("Number of blocks", 0x6200, 0)
    count.data_type, count.access_type, count.default = canopen.objectdictionary.UNSIGNED8, "ro", 1
    first = canopen.objectdictionary.ODVariable("Outputs 1-8", 0x6200, 1)
    first.data_type, first.access_type, first.default = canopen.objectdictionary.UNSIGNED8, "rw", 0xFF
    block.add_member(count)
    block.add_member(first)
    od.add_object(block)
    return network.create_node(node_id, od)


@pytest.fixture
def bus_with_nodes():
    channel = f"outputs-{uuid.uuid4().hex}"
    sims = SimulatedDrives("virtual", channel, [2]).start()
    io_bus = can.Bus(interface="virtual", channel=channel)
    io_network = canopen.Network(io_bus)
    io_network.notifier = can.Notifier(io_bus, io_network.listeners, 0.01)
    made = {}
    bus = can.Bus(interface="virtual", channel=channel)
    network = canopen.Network(bus)
    network.notifier = can.Notifier(bus, network.listeners, 0.01)

    def make(device_type=0x00000191):
        made["io"] = io_node(io_network, 10, device_type)
        return network, sims, made["io"]
    yield make
    network.notifier.stop()
    io_network.notifier.stop()
    bus.shutdown()
    io_bus.shutdown()
    sims.stop()
    assert sims.failure is None


def test_bring_up_enables_the_drives_output_bits_and_switches_everything_off(bus_with_nodes):
    network, sims, io = bus_with_nodes()
    sims.drives[2].node.sdo[0x60FE][1].raw = 0xFFFF0000            # whatever the drive had on
    sims.drives[2].node.sdo[0x60FE][2].raw = 1 << 20                 # and a bit someone else drives
    nodes = OutputNodes(network, WIRING, drive_ids=[2])
    nodes.configure()
    assert sims.drives[2].node.sdo[0x60FE][2].raw == 1 << 20 | 1 << 16 | 1 << 17
    assert sims.drives[2].node.sdo[0x60FE][1].raw == 0
    assert io.sdo[0x6200][1].raw == 0
    io.sdo[0x6200][1].raw = 0b1001
    nodes.switch_off()
    assert io.sdo[0x6200][1].raw == 0


def test_an_output_node_that_is_no_io_node_is_refused(bus_with_nodes):
    network, sims, io = bus_with_nodes(device_type=0x00020192)        # a CiA 402 drive's device type
    with pytest.raises(OutputError, match=r"output node 10: device type 0x00020192 is not a CiA 401 I/O node"):
        OutputNodes(network, WIRING, drive_ids=[2]).configure()


def test_switching_off_tries_every_node_and_names_the_one_that_does_not_answer(bus_with_nodes):
    network, sims, io = bus_with_nodes()
    io.sdo[0x6200][1].raw = 0b1001
    wiring = (Output("coolant_mist", 11, IO, 0),) + WIRING                    # node 11 is not on the bus
    with pytest.raises(OutputError, match=r"output node 11: write of 0x6200:1 = 0 failed: No SDO response"):
        OutputNodes(network, wiring, drive_ids=[2]).switch_off()
    assert io.sdo[0x6200][1].raw == 0                                       # the others were switched off
