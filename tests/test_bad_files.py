"""Every kind of mistake in a job or machine file: exit 2 and one line FILE:LINE: key: what."""

import re

import pytest

from orthoglide.cli.main import main
from orthoglide.drivers import EDS_PATH

from conftest import MACHINE_FILE, PAPER_JOB_TEXT, ROOT, machine_text

NO_CSP = ROOT / "tests" / "data" / "eds" / "no-csp.eds"
IPOS = ROOT / "tests" / "data" / "eds" / "ipos-like.eds"
EPOS4 = ROOT / "tests" / "data" / "eds" / "maxon-epos4-50-15.dcf"
SLIDER_A = "slider_a: {node_id: 2, counts_per_meter: 100000000, following_error: 0.002, "

CIRCLE = "  - circle: {centre: [0.1, 0.55], diameter: 0.8, duration: 10.0}\n"
HEAD = "machine: machine.yaml\nstrategy: optimal\n"
POCKET = HEAD + "start: [0.0, 0.4]\npath:\n  - line: {to: [0.2, 0.4], feed: 0.05}\n"


def line_of(text: str, needle: str) -> int:
    hits = [i + 1 for i, line in enumerate(text.splitlines()) if needle in line]
    assert len(hits) == 1, (needle, hits)
    return hits[0]


# (name, job text, machine text or None, file that is wrong, needle for the line or None, key, message regex)
MACHINE_CASES = [
    ("home outside the travel", {"home:": "home: [0.0, 1.6, 0.75]"}, "home:", "home",
     r"slider_a at 1.6 m is outside 0..1.5 m"),
    ("feedback timeout of zero cycles", {"feedback_timeout_cycles:": "feedback_timeout_cycles: 0"},
     "feedback_timeout_cycles:", "bus.feedback_timeout_cycles", r"must be >= 1, got 0"),
    ("link length negative", {"link_lengths": "link_lengths: [-1.0, 1.0]"}, "link_lengths",
     "geometry.link_lengths", r"item 1 must be > 0 m, got -1"),
    ("link lengths a string", {"link_lengths": "link_lengths: one metre"}, "link_lengths",
     "geometry.link_lengths", r"must be a list of 2 numbers, got a string"),
    ("link lengths of three", {"link_lengths": "link_lengths: [1, 1, 1]"}, "link_lengths",
     "geometry.link_lengths", r"must be a list of 2 numbers, got a list of 3"),
    ("working mode 2", {"working_mode": "working_mode: [1, 2]"}, "working_mode",
     "geometry.working_mode", r"item 2 must be 1 or -1, got 2"),
    ("direction a string", {"slider_a: {origin": "slider_a: {origin: [0.0, 0.0], direction_deg: east}"},
     "slider_a: {origin",
     "geometry.slider_a.direction_deg", r"must be a number, got a string \('east'\)"),
    ("origin missing", {"slider_b: {origin": "slider_b: {direction_deg: 90.0}"}, "slider_b: {direction",
     "geometry.slider_b.origin", r"missing key"),
    ("table limits min > max", {"table:    {min": "table:    {min: 1.0, max: -1.0, max_velocity: 1.0, "
                                                 "max_acceleration: 5.0, max_jerk: 100.0}"},
     "table:    {min", "joints.table.min", r"must be < max \(-1 m\), got 1"),
    ("velocity limit missing", {"slider_a: {min": "slider_a: {min: 0.0, max: 1.5, max_acceleration: 20.0, "
                                                  "max_jerk: 500.0}"},
     "slider_a: {min", "joints.slider_a.max_velocity", r"missing key"),
    ("jerk limit negative", {"slider_b: {min": "slider_b: {min: 0.0, max: 1.5, max_velocity: 2.0, "
                                               "max_acceleration: 20.0, max_jerk: -500.0}"},
     "slider_b: {min", "joints.slider_b.max_jerk", r"must be > 0 m/s\^3, got -500"),
    ("misspelt joint key", {"slider_a: {min": "slider_a: {min: 0.0, max: 1.5, max_velocity: 2.0, "
                                              "max_acceleration: 20.0, max_jerk: 500.0, max_jerck: 1}"},
     "slider_a: {min", "joints.slider_a.max_jerck", r"unknown key \(did you mean 'max_jerk'\?\)"),
    ("duplicate node id", {"slider_a: {node_id": "slider_a: {node_id: 1, counts_per_meter: 100000000, "
                                                 "following_error: 0.002}"},
     "slider_a: {node_id", "drives.slider_a.node_id", r"1 is already used by table"),
    ("node id out of range", {"slider_b: {node_id": "slider_b: {node_id: 200, counts_per_meter: 100000000, "
                                                    "following_error: 0.002}"},
     "slider_b: {node_id", "drives.slider_b.node_id", r"must be <= 127, got 200"),
    ("a drive too few", {"slider_b: {node_id": "# no drive for slider_b"}, "drives:  ",
     "drives.slider_b", r"missing key"),
    ("a drive too many", {"slider_b: {node_id": "slider_b: {node_id: 3, counts_per_meter: 100000000, "
                                                "following_error: 0.002}\n  spindle: {node_id: 4}"},
     "spindle: {node_id: 4}", "drives.spindle", r"unknown drive: the machine has exactly the drives table, slider_a, slider_b"),
    ("unknown bus interface", {"interface:": "interface: pcann"}, "interface:",
     "bus.interface", r"must be one of canalystii, .*, virtual; got 'pcann' \(did you mean 'pcan'\?\)"),
    # the drives' EDS, the controller's heartbeat, the NMT reset and can.Bus's options (issue 10)
    ("a drive's EDS without CSP", {"slider_a: {node_id": "slider_a: {node_id: 2, counts_per_meter: 100000000, "
                                                         f"following_error: 0.002, eds: {NO_CSP}}}"},
     "slider_a: {node_id", "drives.slider_a.eds",
     r"drive 2 cannot run in CSP: its EDS no-csp.eds says supported drive modes \(0x6502\) = 0x00000001: "
     r"no Cyclic Synchronous Position \(bit 7\)"),
    ("a drive's EDS missing", {"table:    {node_id": "table:    {node_id: 1, counts_per_meter: 100000000, "
                                                     "following_error: 0.002, eds: nowhere.eds}"},
     "table:    {node_id", "drives.table.eds", r"nowhere.eds: file not found"),
    ("a drive's EDS not an EDS", {"table:    {node_id": "table:    {node_id: 1, counts_per_meter: 100000000, "
                                                        "following_error: 0.002, eds: machine.yaml}"},
     "table:    {node_id", "drives.table.eds",
     r".*machine.yaml: not a readable EDS: File contains no section headers.; file: 'machine.yaml.eds', line: 5"),
    ("a state bit marked fatal", {"table:    {node_id": "table:    {node_id: 1, counts_per_meter: 100000000, "
                                                        "following_error: 0.002, fatal_statusword_bits: [7, 3]}"},
     "table:    {node_id", "drives.table.fatal_statusword_bits", r"bit 3 cannot be marked fatal: the bits that can "
                                                               r"are 7, 8, 10, 11, 14, 15"),
    ("controller node id of a drive", {"controller_node_id:": "controller_node_id: 2"},
     "controller_node_id: 2", "bus.controller_node_id", r"2 is drive slider_a's node id"),
    ("controller node id 0", {"controller_node_id:": "controller_node_id: 0"},
     "controller_node_id: 0", "bus.controller_node_id", r"must be >= 1, got 0"),
    ("controller heartbeat too slow for 0x1016", {"controller_heartbeat_period:": "controller_heartbeat_period: 30"},
     "controller_heartbeat_period: 30", "bus.controller_heartbeat_period",
     r"the drives consume it with 3 periods in 0x1016 \(1..65535 ms\): it must be 0.001..21.845 s, got 30 s"),
    ("NMT reset misspelt", {"nmt_reset:": "nmt_reset: comunication"},
     "nmt_reset: comunication", "bus.nmt_reset", r"must be one of node, communication, none; got 'comunication' "
                                   r"\(did you mean 'communication'\?\)"),
    ("bus option that is bus.channel", {"interface:": "interface: virtual\n  options: {channel: can1}"},
     "options: {channel", "bus.options.channel", r"set bus.channel itself, not in options"),
    ("bus option of a mapping", {"interface:": "interface: virtual\n  options: {fd: {a: 1}}"},
     "options: {fd", "bus.options.fd", r"must be a number, a string, true/false or a list"),
    ("servo core awake not a boolean", {"keep_core_awake:": "keep_core_awake: yes please"}, "keep_core_awake:",
     "servo.keep_core_awake", r"must be true or false, got a string"),
    ("busy tail over half the cycle", {"# busy_tail:": "busy_tail: 0.0006"}, "busy_tail:",
     "servo.busy_tail", r"must be <= 0.0005 s, got 0.0006"),
    ("busy tail negative", {"# busy_tail:": "busy_tail: -1.0e-6"}, "busy_tail:",
     "servo.busy_tail", r"must be >= 0 s, got -1e-06"),
    ("cycle time negative", {"cycle_time:": "cycle_time: -0.001"}, "cycle_time:",
     "motion.cycle_time", r"must be >= 0.00025 s, got -0.001"),
    ("waypoints off the cycle grid", {"waypoint_interval:": "waypoint_interval: 0.0105"}, "waypoint_interval:",
     "motion.waypoint_interval", r"must be a whole number of cycles"),
    ("counts per metre a string", {"table:    {node_id": "table:    {node_id: 1, counts_per_meter: lots, "
                                                        "following_error: 0.002}"},
     "table:    {node_id", "drives.table.counts_per_meter", r"must be a number"),
    # what bring-up and encoding would refuse, refused with its key (issue 11, item 3)
    ("heartbeat under a millisecond", {"heartbeat_period:": "heartbeat_period: 0.0004"}, "  heartbeat_period:",
     "bus.heartbeat_period", r"must be 0.001..65.535 s \(0x1017 holds 1..65535 ms\), got 0.0004 s"),
    ("heartbeat over u16 ms", {"heartbeat_period:": "heartbeat_period: 70.0"}, "  heartbeat_period:",
     "bus.heartbeat_period", r"must be 0.001..65.535 s"),
    ("following-error window over u32", {"slider_a: {node_id": "slider_a: {node_id: 2, counts_per_meter: "
                                                                "100000000, following_error: 50.0}"},
     "slider_a: {node_id", "drives.slider_a.following_error",
     r"is 5000000000 counts: 0x6065 takes 1..4294967294 counts \(4294967295 switches the check off\)"),
    ("following-error window under a count", {"slider_a: {node_id": "slider_a: {node_id: 2, counts_per_meter: "
                                                                     "100000000, following_error: 1.0e-9}"},
     "slider_a: {node_id", "drives.slider_a.following_error", r"is 0 counts: 0x6065 takes 1.."),
    ("cycle time 0x60C2 cannot express", {"cycle_time:": "cycle_time: 0.000256"}, "cycle_time:",
     "motion.cycle_time", r"0x60C2 cannot express 0.000256 s"),
    ("cycle time of a nanosecond", {"cycle_time:": "cycle_time: 1.0e-9"}, "cycle_time:",
     "motion.cycle_time", r"must be >= 0.00025 s, got 1e-09"),
    ("travel beyond int32 counts", {"table:    {node_id": "table:    {node_id: 1, counts_per_meter: 3000000000, "
                                                         "following_error: 0.0002}"},
     "table:    {node_id", "drives.table.counts_per_meter",
     r"the travel -1..1 m is -3e\+09..3e\+09 counts, outside int32"),
    ("offset puts the travel beyond int32", {"slider_b: {node_id": "slider_b: {node_id: 3, counts_per_meter: "
                                                                    "100000000, following_error: 0.002, offset: -25}"},
     "slider_b: {node_id", "drives.slider_b.counts_per_meter", r"the travel 0..1.5 m is 2.5e\+09..2.65e\+09 counts, outside int32 \(offset -25 m\)"),
    ("scale too coarse for the path tolerance", {"slider_b: {node_id": "slider_b: {node_id: 3, counts_per_meter: "
                                                                        "10, following_error: 0.2}"},
     "slider_b: {node_id", "drives.slider_b.counts_per_meter",
     r"one count is 0.1 m: motion.path_tolerance \(1e-05 m\) must span at least 10 counts, "
     r"so counts_per_meter must be >= 1e\+06"),
    ("waypoints off a 2 ms cycle", {"cycle_time:": "cycle_time: 0.002"}, "waypoint_interval:",
     "motion.waypoint_interval", r"must be a whole number of cycles \(0.002 s\), got 0.005 s: "
                                 r"set 0.004 or 0.006 s \(or leave it out\)"),
    ("a 400-digit link length", {"link_lengths": "link_lengths: [" + "1" * 400 + ", 1.0]"}, "link_lengths",
     "geometry.link_lengths", r"item 1 must be a finite number within \+-1e\+12, got a number of 400 digits"),
    ("a 400-digit feedback timeout", {"feedback_timeout_cycles:": "feedback_timeout_cycles: " + "9" * 400},
     "feedback_timeout_cycles:", "bus.feedback_timeout_cycles", r"must be <= 1000000, got a number of 400 digits"),
    ("an unknown homing method", {"slider_a: {node_id": SLIDER_A + "homing: {method: 2, position: 0.0, "
                                  "speeds: [0.5, 0.05], acceleration: 5.0}}", "home:": "home: [0.0, 0.75, 0.75]\n"
                                  "homing_order: [slider_a]"},
     "slider_a: {node_id", "drives.slider_a.homing.method",
     r"2 is not a homing method the controller knows: 3, 4, 5, 6, 19, 20, 21, 22, 33, 34, 35, 37"),
    ("a home point off the axis", {"slider_a: {node_id": SLIDER_A + "homing: {method: 37, position: 1.6, "
                                   "speeds: [0.5, 0.05], acceleration: 5.0}}",
                                   "home:": "home: [0.0, 0.75, 0.75]\nhoming_order: [slider_a]"},
     "slider_a: {node_id", "drives.slider_a.homing.position",
     r"1.6 m is outside the travel of slider_a 0..1.5 m"),
    ("a homing speed above the joint's", {"slider_a: {node_id": SLIDER_A + "homing: {method: 37, position: 0.0, "
                                          "speeds: [3.0, 0.05], acceleration: 5.0}}",
                                          "home:": "home: [0.0, 0.75, 0.75]\nhoming_order: [slider_a]"},
     "slider_a: {node_id", "drives.slider_a.homing.speeds",
     r"item 1 must be > 0 and at most max_velocity \(2 m/s\), got 3"),
    ("homing as a word", {"slider_a: {node_id": SLIDER_A + "homing: incremental}"},
     "slider_a: {node_id", "drives.slider_a.homing", r"must be `absolute` or \{method, position, speeds, "
                                                     r"acceleration\}, got 'incremental'"),
    ("homing without an order", {"slider_a: {node_id": SLIDER_A + "homing: {method: 37, position: 0.0, "
                                 "speeds: [0.5, 0.05], acceleration: 5.0}}"},
     "drives:      ", "drives", r"slider_a homes: give homing_order, the order in which the axes home"),
    ("an absolute drive in the homing order", {"slider_a: {node_id": SLIDER_A + "homing: {method: 37, "
                                               "position: 0.0, speeds: [0.5, 0.05], acceleration: 5.0}}",
                                               "home:": "home: [0.0, 0.75, 0.75]\nhoming_order: [slider_a, table]"},
     "homing_order: [slider_a, table]", "homing_order", r"table has no homing \(it is absolute\): nothing to home"),
    ("a drive whose EDS cannot home", {"slider_a: {node_id": SLIDER_A + f"eds: {IPOS}, homing: {{method: 37, "
                                       "position: 0.0, speeds: [0.5, 0.05], acceleration: 5.0}}",
                                       "home:": "home: [0.0, 0.75, 0.75]\nhoming_order: [slider_a]"},
     "slider_a: {node_id", "drives.slider_a.homing",
     r"drive 2 cannot home: its EDS ipos-like.eds has no 0x607C:0, 0x6098:0, 0x6099:1, 0x6099:2, 0x609A:0"),
    # tool outputs (issue 12)
    ("an unknown output signal", {"home:": "home: [0.0, 0.75, 0.75]\noutputs:\n  spindel: {node_id: 2, object: "
                                           "'0x60FE:1', bit: 16}"},
     "spindel", "outputs.spindel", r"unknown signal \(did you mean 'spindle'\?\): the signals are spindle, "),
    ("a drive's outputs on a node that is no drive", {"home:": "home: [0.0, 0.75, 0.75]\noutputs:\n  spindle: "
                                                               "{node_id: 9, object: '0x60FE:1', bit: 16}"},
     "{node_id: 9, object", "outputs.spindle.node_id", r"9 is no drive of the machine: 0x60FE:1 is a drive's digital outputs"),
    ("the brake bit of a drive's outputs", {"home:": "home: [0.0, 0.75, 0.75]\noutputs:\n  spindle: "
                                                     "{node_id: 2, object: '0x60FE:1', bit: 0}"},
     "bit: 0}", "outputs.spindle.bit", r"must be >= 16, got 0"),
    ("an I/O node on a drive's node id", {"home:": "home: [0.0, 0.75, 0.75]\noutputs:\n  coolant_flood: "
                                                   "{node_id: 3, object: '0x6200:1', bit: 0}"},
     "coolant_flood", "outputs.coolant_flood.node_id", r"3 is the slider_b drive: a CiA 401 I/O node needs"),
    ("an output bit wired twice", {"home:": "home: [0.0, 0.75, 0.75]\noutputs:\n  coolant_flood: {node_id: 20, "
                                            "object: '0x6200:1', bit: 2}\n  coolant_mist: {node_id: 20, "
                                            "object: '0x6200:1', bit: 2}"},
     "coolant_mist", "outputs.coolant_mist.bit", r"bit 2 of 0x6200:1 on node 20 is coolant_flood's already"),
    ("an output object of another kind", {"home:": "home: [0.0, 0.75, 0.75]\noutputs:\n  spindle: "
                                                   "{node_id: 2, object: '0x6041:0', bit: 16}"},
     "0x6041:0", "outputs.spindle.object", r"0x6041:0: the outputs are 0x60FE:1 \(a drive's\) or 0x6200:1..254"),
    # the E-stop's ramp (issue 14)
    ("a quick stop deceleration for a drive with units of its own", {"table:    {node_id": "table:    {node_id: 1, "
                                                                     "counts_per_meter: 100000000, following_error: "
                                                                     f"0.002, eds: {EPOS4}, quick_stop_deceleration: 5}}"},
     "table:    {node_id", "drives.table.quick_stop_deceleration",
     r"drive 1's EDS maxon-epos4-50-15.dcf gives accelerations in units of its own \(0x60AA\)"),
    ("a negative quick stop deceleration", {"slider_a: {node_id": SLIDER_A + "quick_stop_deceleration: -5}"},
     "slider_a: {node_id", "drives.slider_a.quick_stop_deceleration", r"must be > 0 m/s\^2, got -5"),
    ("a quick stop deceleration past 0x6085's range", {"slider_a: {node_id": SLIDER_A + "quick_stop_deceleration: 50}"},
     "slider_a: {node_id", "drives.slider_a.quick_stop_deceleration",
     r"is 5000000000 counts/s\^2: 0x6085 takes 1..4294967295"),
    ("a quick stop deceleration for a drive without 0x6085", {"slider_a: {node_id": SLIDER_A +
                                                              f"eds: {IPOS}, quick_stop_deceleration: 10}}"},
     "slider_a: {node_id", "drives.slider_a.quick_stop_deceleration",
     r"drive 2's EDS ipos-like.eds has no quick stop deceleration \(0x6085\): the drive's own ramp"),
]

JOB_CASES = [
    ("machine key missing", "strategy: optimal\npath:\n" + CIRCLE, None, "machine", r"missing key"),
    ("machine file missing", "machine: nowhere.yaml\npath:\n" + CIRCLE, "machine:", "machine",
     r"file not found: .*nowhere.yaml"),
    ("unknown strategy", "machine: machine.yaml\nstrategy: optimum\npath:\n" + CIRCLE, "strategy:", "strategy",
     r"must be one of fixed, least_norm, optimal, global; got 'optimum' \(did you mean 'optimal'\?\)"),
    ("unknown objective", HEAD + "objective: kapa\npath:\n" + CIRCLE, "objective:", "objective",
     r"must be one of kappa, manipulability, weighted; got 'kapa' \(did you mean 'kappa'\?\)"),
    ("weights without weighted", HEAD + "objective: kappa\nobjective_weights: {limits: 1}\npath:\n" + CIRCLE,
     "objective_weights:", "objective_weights", r"only applies to objective: weighted, not kappa"),
    ("negative weight", HEAD + "objective: weighted\nobjective_weights: {limits: -1}\npath:\n" + CIRCLE,
     "objective_weights:", "objective_weights.limits", r"must be >= 0, got -1"),
    ("placement scale zero", HEAD + "placement: {offset: [0.1, 0], scale: 0}\npath:\n" + CIRCLE,
     "placement:", "placement.scale", r"must be > 0, got 0"),
    ("placement offset of one", HEAD + "placement: {offset: [0.1]}\npath:\n" + CIRCLE,
     "placement:", "placement.offset", r"must be a list of 2 numbers, got a list of 1"),
    ("placement misspelt key", HEAD + "placement: {rotate: 30}\npath:\n" + CIRCLE,
     "placement:", "placement.rotate", r"unknown key \(did you mean 'rotate_deg'\?\)"),
    ("misspelt top-level key", HEAD + "pth:\n" + CIRCLE, "pth:", "pth", r"unknown key \(did you mean 'path'\?\)"),
    ("empty path", HEAD + "path: []\n", "path:", "path", r"must not be empty"),
    ("path not a list", HEAD + "path: circle\n", "path:", "path", r"must be a list, got a string"),
    ("unknown segment kind", HEAD + "path:\n  - cirle: {centre: [0.1, 0.55], diameter: 0.8, duration: 10}\n",
     "cirle", "path[0].cirle", r"unknown segment kind \(did you mean 'circle'\?\)"),
    ("negative feed", POCKET + "  - arc: {centre: [0.2, 0.5], sweep_deg: 90, feed: -5}\n", "arc:",
     "path[1].arc.feed", r"must be > 0 m/s, got -5"),
    ("zero diameter", HEAD + "path:\n  - circle: {centre: [0.1, 0.55], diameter: 0, duration: 10}\n",
     "circle", "path[0].circle.diameter", r"must be > 0 m, got 0"),
    ("line with no start", HEAD + "path:\n  - line: {to: [0.2, 0.4], feed: 0.05}\n", None, "start",
     r"is needed: path\[0\] is a line"),
    ("table start outside travel", HEAD + "initial_table_position: 3\npath:\n" + CIRCLE,
     "initial_table_position", "initial_table_position", r"must be within the table's soft limits -0.99999..0.99999 m, got 3"),
    ("circle too fast", HEAD + "path:\n  - circle: {centre: [0.1, 0.55], diameter: 0.8, duration: 0.5}\n",
     "circle", "path[0].circle.duration", r"cannot be done in 0.5 s"),
    ("target of three numbers", POCKET + "  - line: {to: [0.2, 0.5, 0.0], feed: 0.05}\n", "[0.2, 0.5, 0.0]",
     "path[1].line.to", r"must be a list of 2 numbers, got a list of 3"),
    ("feed and duration both", HEAD + "path:\n  - circle: {centre: [0.1, 0.55], diameter: 0.8, "
                                      "duration: 10, feed: 0.2}\n",
     "circle", "path[0].circle.duration", r"give either feed or duration, not both"),
    ("arc end off the circle", POCKET + "  - arc: {centre: [0.2, 0.5], end: [0.5, 0.5], feed: 0.05}\n", "arc:",
     "path[1].arc.end", r"is 0.3 m from the centre but the start is 0.1 m from it"),
    ("arc direction unknown", POCKET + "  - arc: {centre: [0.2, 0.5], sweep_deg: 90, direction: left, "
                                       "feed: 0.05}\n", "arc:",
     "path[1].arc.direction", r"must be one of ccw, cw; got 'left'"),
    ("not a mapping", "- machine.yaml\n", None, "", r"must be a mapping of keys to values at the top level"),
    ("YAML syntax", HEAD + "path:\n  - circle: {centre: [0.1, 0.55}\n", "circle", "", r"not valid YAML"),
    ("segment with two kinds", HEAD + "path:\n  - {line: {to: [0, 0], feed: 1}, arc: {}}\n", "line", "path[0]",
     r"must be one of line, arc, circle"),
    # absurd but possible numbers: refused at once, with the limit on input named (issue 11, item 4)
    ("a 400-digit feed", POCKET + "  - line: {to: [0.2, 0.5], feed: " + "1" * 400 + "}\n", "[0.2, 0.5]",
     "path[1].line.feed", r"must be a finite number within \+-1e\+12, got a number of 400 digits"),
    ("a 400-digit coordinate", POCKET + "  - line: {to: [" + "1" * 400 + ", 0.5], feed: 0.05}\n", "1111",
     "path[1].line.to", r"item 1 must be a finite number within \+-1e\+12"),
    ("a 5000-digit number", POCKET + "  - line: {to: [0.2, 0.5], feed: " + "1" * 5000 + "}\n", None, "",
     r"not valid YAML: an integer of more digits than Python reads"),
    ("a feed of a nanometre a second", POCKET + "  - line: {to: [0.2, 0.5], feed: 1.0e-9}\n", "[0.2, 0.5]",
     "path[1].line", r"the path takes at least 1e\+08 s up to here: more than MAX_JOB_DURATION, 28800 s"),
    ("a line of 1e8 m", HEAD + "start: [0.0, 0.4]\npath:\n  - line: {to: [1.0e+8, 0.4], feed: 1000.0}\n",
     "line:", "path[0].line", r"the path takes at least 100000 s up to here: more than MAX_JOB_DURATION"),
    ("a line of 1e8 m at a feed it never reaches", HEAD + "start: [0.0, 0.4]\npath:\n"
                                                          "  - line: {to: [1.0e+8, 0.4], feed: 1.0e+11}\n",
     "line:", "path[0].line", r"the path takes at least 14142.1 s up to here: 1.41e\+07 cycles of 1 ms, more than "
                              r"MAX_CYCLES, 2,000,000, that plan, setpoints and compare hold whole; check and run take "
                              r"it in chunks \(up to 30,000,000\)"),
    ("a duration of 1e9 s", HEAD + "path:\n  - circle: {centre: [0.1, 0.55], diameter: 0.8, duration: 1.0e+9}\n",
     "circle", "path[0].circle.duration", r"must be <= 28800 s, got 1e\+09"),
    ("more cycles than MAX_CYCLES", POCKET + "  - line: {to: [0.2, 0.6], feed: 0.0001}\n", "[0.2, 0.6]",
     "path[1].line", r"the path takes at least 2004 s up to here: 2e\+06 cycles of 1 ms, more than MAX_CYCLES, "
                     r"2,000,000"),
]


def run_plan(capsys, path) -> tuple[int, str]:
    code = main(["plan", str(path)])
    err = capsys.readouterr().err
    return code, err


def check_error(code, err, file, line, key, message):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    where = re.escape(str(file)) + (f":{line}" if line else r"(:\d+)?")
    pattern = f"^error: {where}: " + (re.escape(key) + ": " if key else "") + message
    assert re.search(pattern, lines[0]), (pattern, lines[0])
    assert "Traceback" not in err


@pytest.mark.parametrize("name,replace,needle,key,message", MACHINE_CASES, ids=[c[0] for c in MACHINE_CASES])
def test_machine_mistake(capsys, job_files, name, replace, needle, key, message):
    text = machine_text(**replace)
    path = job_files(PAPER_JOB_TEXT, text)
    code, err = run_plan(capsys, path)
    check_error(code, err, path.parent / "machine.yaml", line_of(text, needle), key, message)


@pytest.mark.parametrize("name,job,needle,key,message", JOB_CASES, ids=[c[0] for c in JOB_CASES])
def test_job_mistake(capsys, job_files, name, job, needle, key, message):
    path = job_files(job)
    code, err = run_plan(capsys, path)
    check_error(code, err, path, line_of(job, needle) if needle else None, key, message)


def test_missing_job_file(capsys, tmp_path):
    code, err = run_plan(capsys, tmp_path / "none.yaml")
    check_error(code, err, tmp_path / "none.yaml", None, "", "file not found")


def test_a_path_leaving_the_workspace_names_point_and_time(capsys, job_files):
    path = job_files(HEAD + "path:\n  - circle: {centre: [2.5, 0.55], diameter: 0.8, duration: 10.0}\n")
    code, err = run_plan(capsys, path)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert re.match(rf"^error: {re.escape(str(path))}: path point 0 \(t = 0.0000 s\) at \(2.9, 0.55\) m", err), err


def test_the_shipped_machine_file_is_valid():
    from orthoglide.config.machine import load_machine
    assert load_machine(MACHINE_FILE).drives[0].node_id == 1


def test_the_quick_stop_deceleration_is_the_joints_max_acceleration_unless_given(tmp_path):
    """Where the drive has 0x6085 the E-stop ramp is set, by default at the joint's max
    acceleration; where it has none it is the drive's own; the E-stop lasts the longest ramp."""
    from orthoglide.config.machine import load_machine, quick_stop_counts
    path = tmp_path / "machine.yaml"
    path.write_text(machine_text(**{"slider_a: {node_id": SLIDER_A + "quick_stop_deceleration: 40}",
                                    "slider_b: {node_id": f"slider_b: {{node_id: 3, counts_per_meter: 100000000, "
                                                          f"following_error: 0.002, eds: {IPOS}}}"}))
    machine = load_machine(path)
    assert [d.quick_stop_deceleration for d in machine.drives] == [5.0, 40.0, None]
    path.write_text(machine_text(**{"table:    {node_id": "table:    {node_id: 1, counts_per_meter: 100000000, "
                                                          f"following_error: 0.002, eds: {EPOS4}}}"}))
    assert load_machine(path).drives[0].quick_stop_deceleration is None       # 0x60AA: the drive's own ramp
    assert [quick_stop_counts(d) for d in machine.drives] == [500_000_000, 4_000_000_000, None]
    assert machine.quick_stop_time == max(1.0 / 5.0, 2.0 / 40.0, 2.0 / 20.0)


def test_wired_outputs_hold_the_motion_for_their_settle_time_at_the_events_that_switch_them(job_files):
    """M3 and M5 wait for the spindle to spin up and down, M8 and M9 for the coolant valve, a
    new S (no output switched) and G4 for nothing more than the program says."""
    from orthoglide.config.job import load_job
    from orthoglide.drivers.outputs import DIGITAL_OUTPUTS
    machine = machine_text(**{"home:": "home: [0.0, 0.75, 0.75]\noutputs:\n"
                                       "  spindle: {node_id: 2, object: '0x60FE:1', bit: 16, settle: 2.5}\n"
                                       "  coolant_flood: {node_id: 20, object: '0x6200:1', bit: 0, settle: 0.5}"})
    program = "G21 G90\nG0 X100 Y550\nS8000 M3\nG1 X130 F3000\nS9000\nM8\nG4 P1\nM9\nM5\nM30\n"
    job = load_job(job_files("machine: machine.yaml\nstrategy: optimal\ngcode:\n  program: |\n"
                             + "".join(f"    {line}\n" for line in program.splitlines()), machine))
    assert [(o.output.signal, o.output.node_id, o.output.entry, o.output.bit, o.settle) for o in job.machine.outputs] \
        == [("spindle", 2, DIGITAL_OUTPUTS, 16, 2.5), ("coolant_flood", 20, (0x6200, 1, 8), 0, 0.5)]
    holds = {e.kind: e.hold for e in job.path.events}
    assert holds["spindle_cw"] == 2.5 and holds["coolant_flood"] == 0.5 and holds["dwell"] == 1.0
    assert holds["spindle_speed"] == 0.0 and holds["coolant_off"] == 0.5 and holds["spindle_stop"] == 2.5


def test_homing_a_drive_whose_eds_gives_units_of_its_own_is_refused(capsys, job_files, tmp_path):
    """The project's drive with 0x60A9 added (as a Nanotec or maxon declares its velocity in
    rpm): homing speeds and acceleration written in counts would be wrong numbers there."""
    text = EDS_PATH.read_text()
    nl = "\r\n" if "\r\n" in text else "\n"
    own = tmp_path / "own-units.eds"
    own.write_text(text + nl.join(["", "[60A9]", "ParameterName=SI unit velocity", "ObjectType=0x7",
                                   "DataType=0x0007", "AccessType=rw", "DefaultValue=0x00B44700", "PDOMapping=0", ""]))
    machine = machine_text(**{"table:    {node_id": f"table:    {{node_id: 1, counts_per_meter: 100000000, following_error: "
                                                  f"0.002, eds: {own}, homing: {{method: 37, position: 0.0, "
                                                  "speeds: [0.5, 0.05], acceleration: 4.0}}",
                              "home:": "home: [0.0, 0.75, 0.75]\nhoming_order: [table]"})
    path = job_files(PAPER_JOB_TEXT, machine)
    code, err = run_plan(capsys, path)
    check_error(code, err, path.parent / "machine.yaml", line_of(machine, "table:    {node_id"), "drives.table.homing",
                r"drive 1's EDS own-units.eds gives speeds and accelerations in units of its own \(0x60A9\)")
