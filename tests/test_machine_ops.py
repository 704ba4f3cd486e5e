"""Machine operations on python-can's virtual bus: status, homing, move and jog, fault reset.

The simulated drives run in this process, started once per test and kept between
operations, as `orthoglide sim-drives` keeps them between commands.
"""

import json
import re
import uuid

import numpy as np
import pytest

from orthoglide.cli.main import main
from orthoglide.config.job import load_job
from orthoglide.config.machine import load_machine
from orthoglide.data import DEFAULT_MACHINE, shipped
from orthoglide.drivers import cia402 as ds
from orthoglide.drivers.sim_drive import INJECTED_FAULT_CODE, SimulatedDrives
from orthoglide.drivers.scaling import to_counts
from orthoglide.model import kinematics as kin
from orthoglide.run import machine_ops as op
from orthoglide.run.run import RunRefused, home_counts_of, run_job
from orthoglide.stream.validate import decode, encode

from conftest import HOMING, machine_text

NODES = (1, 2, 3)
PITCH = 1_000_000                 # counts between index pulses
SWITCH_A = 70_000_000             # slider_a's home switch edge, counts of power-on (0.70 m)
ORDER = ["slider_b", "slider_a", "table"]
SHORT_JOB = """machine: machine.yaml
strategy: optimal
path:
  - circle: {centre: [0.1, 0.55], diameter: 0.2, duration: 2.0}
"""


class Machine:
    """A machine file in tmp_path, its simulated drives on a channel of its own, and what to call with."""

    def __init__(self, tmp_path, text, positions=None):
        self.path = tmp_path / "machine.yaml"
        self.path.write_text(text)
        self.machine = load_machine(self.path)
        self.channel = f"operate-{uuid.uuid4().hex}"
        self.sims = SimulatedDrives("virtual", self.channel, NODES,
                                    positions=positions or home_counts_of(self.machine),
                                    home_switches=[None, SWITCH_A, None], index_pitch=PITCH).start()
        self.bus = {"interface": "virtual", "channel": self.channel, "simulated": self.sims}
        self.tmp_path = tmp_path

    def counts(self):
        with self.sims._lock:
            return [round(self.sims.drives[n].position) for n in NODES]

    def states(self):
        with self.sims._lock:
            return [self.sims.drives[n].state for n in NODES]

    def move(self, target_of, log="move"):
        return op.move_to(self.machine, target_of, log_dir=self.tmp_path / log, what="test", realtime=False,
                          **self.bus)


@pytest.fixture
def homed_machine(tmp_path):
    bench = Machine(tmp_path, machine_text(**HOMING) + f"homing_order: [{', '.join(ORDER)}]\n")
    yield bench
    bench.sims.stop()


@pytest.fixture
def referenced(homed_machine):
    op.home_axes(homed_machine.machine, **homed_machine.bus)
    return homed_machine


def enabling_frames(run_dir):
    """Frames of bus.log that could move a drive: RPDOs, NMT start, a controlword written by SDO."""
    found = []
    for line in (run_dir / "bus.log").read_text().splitlines():
        frame = line.split()[2]
        can_id, data = frame.split("#")
        can_id = int(can_id, 16)
        if 0x201 <= can_id <= 0x27F or (can_id == 0 and data.startswith("01")):
            found.append(frame)
        elif 0x601 <= can_id <= 0x67F and data[2:6].upper() == "4060":        # SDO download to 0x6040
            if int(data[8:10], 16) & 0x08:                                   # ... with enable operation
                found.append(frame)
    return found


def test_status_shows_what_the_drives_hold(homed_machine):
    bench = homed_machine
    bench.sims.inject(2, "drive_fault")
    status = op.read_status(bench.machine, **bench.bus)
    assert [d.counts for d in status.drives] == bench.counts()
    assert [d.state for d in status.drives] == ["SWITCH ON DISABLED", "FAULT", "SWITCH ON DISABLED"]
    assert status.drives[1].error_code == INJECTED_FAULT_CODE
    assert status.drives[1].error_register & ds.ER_CURRENT
    assert status.drives[0].error_code == 0
    assert [d.referenced for d in status.drives] == ["no", "no", "no"]
    rho = decode(bench.machine, np.array([bench.counts()]))
    assert [d.position for d in status.drives] == pytest.approx(rho[0].tolist(), abs=1e-12)
    back = kin.inverse(bench.machine.geometry, np.array([status.tool]), rho[:, 0])
    np.testing.assert_allclose(back, rho, atol=1e-9)              # the tool the positions give
    assert status.kappa == pytest.approx(float(kin.kappa(bench.machine.geometry, np.array([status.tool]), rho)[0]))
    assert bench.states()[0] == "SWITCH ON DISABLED"              # nothing enabled


def test_homing_leaves_every_axis_referenced_at_its_configured_offset(homed_machine):
    bench, machine = homed_machine, homed_machine.machine
    seen = []
    homed = op.home_axes(machine, on_homed=seen.append, **bench.bus)
    assert [h.joint for h in homed] == [h.joint for h in seen] == ORDER
    offsets = [int(to_counts(np.array([d.homing.position]), d.counts_per_meter, d.sign, d.offset)[0])
               for d in machine.drives]
    assert bench.counts() == offsets
    assert {h.joint: h.counts for h in homed} == dict(zip(["table", "slider_a", "slider_b"], offsets))
    with bench.sims._lock:
        physical = [bench.sims.drives[n].position - bench.sims.drives[n].shift for n in NODES]
    start = home_counts_of(machine)
    pulse = start[2] + 1
    while pulse % PITCH:                                     # slider_b: the first index pulse above its start
        pulse += 1
    assert physical == pytest.approx([start[0], SWITCH_A, pulse], abs=1e-6)
    status = op.read_status(machine, **bench.bus)
    assert [d.referenced for d in status.drives] == ["yes", "yes", "yes"]
    assert bench.states() == ["SWITCH ON DISABLED"] * 3


def test_a_job_refuses_an_unreferenced_axis(homed_machine, job_files, tmp_path):
    bench = homed_machine
    op.home_axes(bench.machine, ["slider_a"], **bench.bus)
    job = load_job(job_files(SHORT_JOB, bench.path.read_text()))
    with pytest.raises(RunRefused, match=r"slider_b, table not referenced: home them first \(orthoglide home "
                                         r"slider_b table\)"):
        run_job(job, log_dir=tmp_path / "run", realtime=False, **bench.bus)
    assert enabling_frames(tmp_path / "run") == []
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["outcome"] == "refused" and "not referenced" in summary["reason"]
    with pytest.raises(RunRefused, match="slider_b, table not referenced"):
        bench.move(lambda pose: pose, log="move")
    op.home_axes(bench.machine, **bench.bus)
    result = run_job(job, log_dir=tmp_path / "run2", realtime=False, **bench.bus)
    assert result.loop.outcome.value == "completed"


def test_a_move_to_ends_at_the_asked_pose_within_one_count_and_never_leaves_the_limits(referenced):
    bench, machine = referenced, referenced.machine
    target = np.array([-0.3, 0.9, 0.4])
    result = bench.move(lambda pose: target)
    assert result.loop.outcome.value == "completed"
    assert np.abs(np.array(bench.counts()) - encode(machine, target[None])[0]).max() <= 1
    assert np.all(result.stream.position >= machine.lower) and np.all(result.stream.position <= machine.upper)
    feedback = np.genfromtxt(bench.tmp_path / "move" / "feedback.csv", delimiter=",", names=True)
    actual = decode(machine, np.column_stack([feedback[f"actual{k}"] for k in (1, 2, 3)]))
    assert np.all(actual >= machine.lower) and np.all(actual <= machine.upper)
    # the tool to a point, the table where it is
    xy, table = np.array([0.05, 0.6]), -0.3
    result = bench.move(lambda pose: op.tool_pose(machine, xy, None, False, pose), log="tool")
    wanted = kin.inverse(machine.geometry, xy[None], np.array([table]))[0]
    assert np.abs(np.array(bench.counts()) - encode(machine, wanted[None])[0]).max() <= 1
    # the tool to a point with the table where kappa is best: no table position within its soft limits is better
    result = bench.move(lambda pose: op.tool_pose(machine, xy, None, True, pose), log="optimal")
    rho = decode(machine, np.array([bench.counts()]))
    tool = kin.forward(machine.geometry, rho, 1)[0]
    np.testing.assert_allclose(tool, xy, atol=2e-8)
    grid = np.linspace(machine.joints[0].soft_min, machine.joints[0].soft_max, 2001)
    poses = kin.inverse(machine.geometry, np.repeat(xy[None], len(grid), 0), grid)
    kappas = kin.kappa(machine.geometry, np.repeat(xy[None], len(grid), 0), poses)
    assert kin.kappa(machine.geometry, tool[None], rho)[0] <= np.nanmin(kappas) + 1e-6
    # a jog moves one joint by its distance, the others not at all
    before = bench.counts()
    bench.move(lambda pose: op.jog_pose(machine, "slider_b", -0.0123, pose), log="jog")
    after = bench.counts()
    assert after[0] == before[0] and after[1] == before[1]
    assert abs(after[2] - (before[2] - 1_230_000)) <= 1


@pytest.mark.parametrize("target, message", [
    (lambda pose: pose + [0, 0, 2.0], r"slider_b to 2.\d+ m is outside its soft limits"),
    (lambda pose: np.array([0.0, 1.5, 0.75]), r"slider_a to 1.500000 m is outside its soft limits"),
])
def test_a_move_past_the_limits_is_refused_before_anything_moves(referenced, target, message):
    before = referenced.counts()
    with pytest.raises(RunRefused, match=message):
        referenced.move(target)
    assert enabling_frames(referenced.tmp_path / "move") == []
    assert referenced.counts() == before


# Links of 1.0 and 0.6 m on orthogonal sliders from one origin fold up (a parallel singularity)
# where |AB| = 0.4 m: the straight joint move along the tangent to that circle at 0.4001 m is clear
# of it at both ends (sin 0.36) and passes within 0.012 of it half-way.
FOLDING = {"link_lengths:": "link_lengths: [1.0, 0.6]"}
R = 0.4001 / np.sqrt(2)
FOLD_START = np.array([0.0, R + 0.2, R - 0.2])
FOLD_END = np.array([0.0, R - 0.2, R + 0.2])


def test_a_move_through_a_singularity_is_refused_before_anything_moves(tmp_path):
    machine = load_machine(_write(tmp_path, machine_text(**FOLDING)))
    geometry = machine.geometry
    for pose in (FOLD_START, FOLD_END):                      # both ends are clear
        tool = kin.forward(geometry, pose[None], kin.joint_assembly_mode(geometry, pose))
        assert min(d[0] for d in kin.singularity_distances(geometry, tool, pose[None])) > 0.3
    with pytest.raises(RunRefused, match=r"passes 0.01\d+ from a parallel singularity at t = 0.\d+ s"):
        op.move_stream(machine, FOLD_START, FOLD_END)
    op.move_stream(machine, FOLD_START, FOLD_START + [0.0, 0.05, 0.05])      # a move away from it is fine
    bench = Machine(tmp_path, machine_text(**FOLDING), positions=home_counts_of(machine, FOLD_START))
    try:
        with pytest.raises(RunRefused, match="parallel singularity"):
            bench.move(lambda pose: FOLD_END)
        assert enabling_frames(tmp_path / "move") == []
        assert bench.counts() == home_counts_of(machine, FOLD_START)
    finally:
        bench.sims.stop()


def _write(tmp_path, text):
    path = tmp_path / "folding.yaml"
    path.write_text(text)
    return path


def test_reset_brings_a_faulted_drive_back_to_switch_on_disabled(homed_machine):
    bench = homed_machine
    bench.sims.inject(3, "drive_fault")
    resets = op.reset_faults(bench.machine, **bench.bus)
    assert [(r.joint, r.before, r.after) for r in resets] == [
        ("table", "SWITCH ON DISABLED", "SWITCH ON DISABLED"), ("slider_a", "SWITCH ON DISABLED", "SWITCH ON DISABLED"),
        ("slider_b", "FAULT", "FAULT")]                      # the cause is still there: it faults again
    assert resets[2].error_code == INJECTED_FAULT_CODE
    bench.sims.recover(3)
    resets = op.reset_faults(bench.machine, ["slider_b"], **bench.bus)
    assert [(r.joint, r.before, r.error_code, r.after) for r in resets] == [
        ("slider_b", "FAULT", INJECTED_FAULT_CODE, "SWITCH ON DISABLED")]
    assert bench.states() == ["SWITCH ON DISABLED"] * 3
    assert op.read_status(bench.machine, **bench.bus).drives[2].error_code == 0


def test_a_clean_operation_leaves_no_drive_faulted_by_the_lost_controller_heartbeat(referenced):
    import time

    referenced.move(lambda pose: pose + [0.01, 0.0, 0.0])
    time.sleep(4 * referenced.machine.bus.controller_heartbeat_period)
    assert referenced.states() == ["SWITCH ON DISABLED"] * 3
    status = op.read_status(referenced.machine, **referenced.bus)
    assert [d.referenced for d in status.drives] == ["yes"] * 3
    with referenced.sims._lock:                               # status put CSP back after asking in homing mode
        assert [referenced.sims.drives[n].mode for n in NODES] == [ds.MODE_CYCLIC_SYNCHRONOUS_POSITION] * 3


def test_status_says_which_drive_does_not_answer(homed_machine):
    homed_machine.sims.inject(3, "silent")
    status = op.read_status(homed_machine.machine, **homed_machine.bus)
    silent = status.drives[2]
    assert (silent.state, silent.counts, silent.referenced, silent.nmt) == ("no answer", None, "unknown (no answer)", None)
    assert status.drives[0].state == "SWITCH ON DISABLED" and status.tool is None


# ---------------------------------------------------------------- the commands
def test_the_commands_on_the_embedded_virtual_bus(tmp_path, capsys):
    assert main(["status", "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    machine = load_machine(shipped(DEFAULT_MACHINE))
    assert [d["counts"] for d in status["drives"]] == home_counts_of(machine)
    assert [d["referenced"] for d in status["drives"]] == ["absolute"] * 3
    assert main(["status"]) == 0
    out = capsys.readouterr().out
    assert "SWITCH ON DISABLED" in out and "kappa" in out
    assert main(["move", "--joints", "0.1", "0.7", "0.8", "--log", str(tmp_path / "m1"), "--no-realtime"]) == 0
    assert "to joints (0.100000, 0.700000, 0.800000) m" in capsys.readouterr().out
    assert main(["jog", "slider_a", "-0.01", "--log", str(tmp_path / "j1"), "--no-realtime"]) == 0
    assert "to joints (0.000000, 0.740000, 0.750000) m" in capsys.readouterr().out
    assert main(["move", "--tool", "0.1", "0.55", "--strategy", "optimal", "--log", str(tmp_path / "m2"),
                 "--no-realtime"]) == 0
    assert "tool (0.100000, 0.550000) m" in capsys.readouterr().out
    assert main(["reset"]) == 0
    assert capsys.readouterr().out.count("no fault to reset") == 3


@pytest.mark.parametrize("argv, message", [
    (["jog", "table", "5"], "error: refused: from the drives' positions: table to 5.000000 m is outside its soft limits"),
    (["home"], "error: refused: no drive of"),
    (["move", "--tool", "0.1", "0.5", "--table", "0.1", "--strategy", "optimal"], "error: --table and --strategy"),
    (["move", "--tool", "5", "5"], "error: refused: from the drives' positions: the tool cannot reach (5, 5) m"),
    (["reset", "elbow"], "error: refused: unknown axis 'elbow'"),
    (["jog", "table", "nan"], "error: refused: from the drives' positions: table to nan m is outside its soft limits"),
    (["status", "--watch", "-1"], "error: --watch: give the refresh period in seconds, 0.01 to 3600, got -1"),
])
def test_a_refused_operation_is_one_line_and_exit_status_2(tmp_path, capsys, argv, message):
    assert main(argv + (["--log", str(tmp_path / "log")] if argv[0] in ("move", "jog") else [])) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1, err


def test_home_and_run_refusal_from_the_command_line(homed_machine, capsys, job_files, tmp_path):
    job = job_files(SHORT_JOB, homed_machine.path.read_text(), name="short.yaml")
    assert main(["check", str(job)]) == 0
    assert re.search(r"\n  homing +slider_b, slider_a, table must be referenced \(orthoglide home\)",
                     capsys.readouterr().out)
    # the embedded virtual bus starts new simulated drives each time: never referenced
    assert main(["run", str(job), "--log", str(tmp_path / "r"), "--no-realtime"]) == 2
    assert "slider_b, slider_a, table not referenced: home them first" in capsys.readouterr().err
    assert main(["home", "--machine", str(homed_machine.path), "--log", str(tmp_path / "h")]) == 0
    out = capsys.readouterr().out
    assert [line.split()[0] for line in out.splitlines()[:3]] == ORDER
    summary = json.loads((tmp_path / "h" / "summary.json").read_text())
    assert summary["outcome"] == "completed" and [h["joint"] for h in summary["homed"]] == ORDER
    assert (tmp_path / "h" / "bus.log").stat().st_size > 0


def test_status_watch_refreshes_until_ctrl_c():
    import signal
    import subprocess
    import sys

    watch = subprocess.Popen([sys.executable, "-m", "orthoglide", "status", "--watch", "0.05", "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = [json.loads(watch.stdout.readline()) for _ in range(2)]
    watch.send_signal(signal.SIGINT)
    out, err = watch.communicate(timeout=30)
    assert watch.returncode == 0, err
    assert all(len(status["drives"]) == 3 for status in lines)
