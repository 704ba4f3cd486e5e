"""Jobs whose optimum sits on a joint's limit stream: the plan keeps the soft limits, no setpoint leaves the travel.

For each joint and each end of its travel, a job whose per-point optimum sits on that
soft limit for part of the path passes `check`, gives a valid setpoint stream, and runs
on the virtual bus; every setpoint, every encoded target and every RPDO on the bus lies
inside the hard travel.
"""

import json
import uuid

import numpy as np
import pytest

from orthoglide.cli.main import main
from orthoglide.config.job import load_job
from orthoglide.drivers.sim_drive import SimulatedDrives
from orthoglide.plan.planner import plan_job
from orthoglide.run.checks import check_job
from orthoglide.run.run import home_counts_of, run_job
from orthoglide.stream.validate import decode

from conftest import machine_text
from runcheck import read_frames, rpdo_targets

SMALL_CIRCLE = "  - circle: {{centre: [{x}, {y}], diameter: {d}, duration: 1.5}}\n"
SLIDER = "{{min: {low}, max: {high}, max_velocity: 2.0, max_acceleration: 20.0, max_jerk: 500.0}}"
NO_HOME = {"home:": "# no home: the drives power up at the first pose"}
#: (joint, side, circle centre and diameter, machine lines replaced): on the whole path the optimum
#: wants more travel than the joint has (a slider's travel cut short, the home left out where it
#: would be outside it), so it sits on the soft limit throughout
CASES = [
    ("table", "max", (-0.6, -0.3, 0.2), {}),
    ("table", "min", (0.65, 1.95, 0.1), {}),
    ("slider_a", "max", (0.1, 0.55, 0.2), {"slider_a: {min": "slider_a: " + SLIDER.format(low=0.0, high=0.70), **NO_HOME}),
    ("slider_a", "min", (0.1, 0.55, 0.2), {"slider_a: {min": "slider_a: " + SLIDER.format(low=0.85, high=1.5), **NO_HOME}),
    ("slider_b", "max", (0.1, 0.55, 0.2), {"slider_b: {min": "slider_b: " + SLIDER.format(low=0.0, high=0.66), **NO_HOME}),
    ("slider_b", "min", (0.1, 0.55, 0.2), {"slider_b: {min": "slider_b: " + SLIDER.format(low=0.81, high=1.5), **NO_HOME}),
]
IDS = [f"{joint} {side}" for joint, side, _, _ in CASES]


@pytest.fixture(params=CASES, ids=IDS)
def case(request, job_files):
    joint, side, (x, y, d), lines = request.param
    text = "machine: machine.yaml\nstrategy: optimal\npath:\n" + SMALL_CIRCLE.format(x=x, y=y, d=d)
    job = load_job(job_files(text, machine_text(**lines)))
    return job, joint, side


def test_the_plan_sits_on_the_soft_limit_and_check_passes(case, capsys):
    job, joint, side = case
    plan = plan_job(job)
    assert f"{joint} {side}" in plan.limits_touched(job.machine)
    axis = [j.name for j in job.machine.joints].index(joint)
    soft = job.machine.soft_lower[axis] if side == "min" else job.machine.soft_upper[axis]
    assert np.min(np.abs(plan.rho[:, axis] - soft)) < 1e-9          # exactly on it, not near it
    assert np.all(plan.rho >= job.machine.soft_lower - 1e-12) and np.all(plan.rho <= job.machine.soft_upper + 1e-12)
    assert main(["check", job.file]) == 0
    assert "OK: the job can run" in capsys.readouterr().out


def test_no_setpoint_and_no_encoded_target_leaves_the_travel(case):
    job, joint, side = case
    machine = job.machine
    report = check_job(job, machine.home, keep_stream=True)
    assert report.ok, report.problems
    for position in (report.stream.position, decode(machine, report.validation.targets)):
        assert np.all(position >= machine.lower) and np.all(position <= machine.upper)


def test_the_job_runs_on_the_virtual_bus_within_the_travel(case, tmp_path):
    job, joint, side = case
    machine = job.machine
    channel = f"limits-{uuid.uuid4().hex}"
    start = machine.home if machine.home is not None else plan_job(job).rho[0]
    with SimulatedDrives("virtual", channel, [d.node_id for d in machine.drives],
                         positions=home_counts_of(machine, start)) as sims:
        result = run_job(job, interface="virtual", channel=channel, log_dir=tmp_path, realtime=False, simulated=sims)
    assert result.loop.outcome == "completed"
    assert json.loads((tmp_path / "summary.json").read_text())["outcome"] == "completed"
    sent = decode(machine, rpdo_targets(read_frames(tmp_path), [d.node_id for d in machine.drives]))
    assert len(sent) == result.loop.cycles
    assert np.all(sent >= machine.lower) and np.all(sent <= machine.upper)


def test_a_segment_that_would_leave_the_travel_is_refused_naming_the_soft_margin(job_files):
    """With no soft margin the plan sits on the travel itself, and the segments between its poses would pass it."""
    lines = {"table:    {min": "table:    {min: -1.0, max: 1.0, max_velocity: 1.0, max_acceleration: 5.0, "
                                "max_jerk: 100.0, soft_margin: 0.0}"}
    text = "machine: machine.yaml\nstrategy: optimal\npath:\n" + SMALL_CIRCLE.format(x=-0.6, y=-0.3, d=0.2)
    job = load_job(job_files(text, machine_text(**lines)))
    report = check_job(job, job.machine.home)
    assert not report.ok
    assert any("table would reach" in p and "raise joints.table.soft_margin" in p for p in report.problems)
