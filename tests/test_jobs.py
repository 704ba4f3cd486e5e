"""The shipped example jobs run through check, plan and setpoints; check refuses what run would."""

import numpy as np
import pytest

from orthoglide.cli.main import main
from orthoglide.config.job import load_job

from conftest import CONFIG, PAPER_JOB_TEXT, machine_text

EXAMPLES = sorted((CONFIG / "jobs").glob("*.yaml"))


def test_there_are_examples_beside_the_paper_circle():
    names = {p.name for p in EXAMPLES}
    assert {"paper-circle.yaml", "pocket.yaml", "gcode-slot.yaml"} <= names


@pytest.mark.parametrize("job", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_job_passes_check_plan_and_setpoints(job, tmp_path, capsys):
    assert main(["check", str(job)]) == 0
    out = capsys.readouterr().out
    assert out.rstrip().endswith("OK: the job can run")
    assert main(["plan", str(job), "--out", str(tmp_path / "plan.csv")]) == 0
    plan = np.loadtxt(tmp_path / "plan.csv", delimiter=",", skiprows=1)
    assert plan.shape[1] == 7 and len(plan) > 100
    assert main(["setpoints", str(job), "--out", str(tmp_path / "sp.csv")]) == 0
    assert "setpoint stream valid" in capsys.readouterr().out


def test_plan_covers_the_path_alone_and_starts_and_ends_at_rest(tmp_path, capsys):
    job = CONFIG / "jobs" / "pocket.yaml"
    assert main(["plan", str(job), "--out", str(tmp_path / "plan.csv")]) == 0
    plan = np.loadtxt(tmp_path / "plan.csv", delimiter=",", skiprows=1)
    loaded = load_job(job)
    np.testing.assert_allclose(plan[0, 1:3], loaded.path.point(np.array(0.0)), atol=1e-12)
    np.testing.assert_allclose(plan[-1, 1:3], loaded.path.point(np.array(loaded.path.length)), atol=1e-12)
    speed = np.linalg.norm(np.diff(plan[:, 1:3], axis=0), axis=1) / np.diff(plan[:, 0])
    assert speed[0] < 1e-3 and speed[-1] < 1e-3
    assert np.max(speed) <= 0.05 * (1 + 1e-6)               # never faster than the feed


def test_check_lists_every_problem_and_exits_2(job_files, capsys):
    machine = machine_text(**{"cycle_time:": "cycle_time: 0.0005",
                              "waypoint_interval:": "waypoint_interval: 0.005",
                              "slider_b: {min": "slider_b: {min: 0.0, max: 1.5, max_velocity: 0.01, "
                                                "max_acceleration: 20.0, max_jerk: 500.0}"})
    path = job_files(PAPER_JOB_TEXT.replace("optimal", "least_norm"), machine)   # its time law knows no joint limits
    assert main(["check", str(path)]) == 2
    out = capsys.readouterr().out
    assert "NOT OK: 2 problems" in out
    assert "times slower" in out
    assert "worst-case bus load 149.3 % is above the 80 % ceiling" in out


def test_check_reports_the_figures_a_person_needs(capsys):
    assert main(["check", str(CONFIG / "jobs" / "paper-circle.yaml")]) == 0
    out = capsys.readouterr().out
    for label in ("segments", "path length", "path duration", "kappa", "table travel", "slider_a travel",
                  "singularity margins", "peak velocity", "peak acceleration", "peak jerk", "path deviation",
                  "bus load"):
        assert f"  {label} " in out, label


def test_shipped_examples_are_found_by_their_repository_path_from_any_directory(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["check", "config/jobs/paper-circle.yaml"]) == 0
    assert "OK: the job can run" in capsys.readouterr().out
    assert main(["check", "config/jobs/no-such-job.yaml"]) == 2
    assert "file not found" in capsys.readouterr().err
