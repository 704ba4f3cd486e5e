"""`orthoglide init DIR`: an editable copy of the machine and the example jobs that checks from anywhere."""

from pathlib import Path

import pytest

from orthoglide.cli.main import main

from conftest import CONFIG


def shipped_jobs():
    return sorted(p.name for p in (CONFIG / "jobs").glob("*.yaml"))


@pytest.fixture
def copy(tmp_path, capsys):
    directory = tmp_path / "mine"
    assert main(["init", str(directory)]) == 0
    capsys.readouterr()
    return directory


def test_init_copies_the_machine_and_every_example_job(copy):
    assert (copy / "machine.yaml").read_bytes() == (CONFIG / "machine.yaml").read_bytes()
    assert sorted(p.name for p in (copy / "jobs").glob("*.yaml")) == shipped_jobs()
    for source in (CONFIG / "jobs").iterdir():
        if source.suffix in (".yaml", ".ngc"):
            assert (copy / "jobs" / source.name).read_bytes() == source.read_bytes()


@pytest.mark.parametrize("name", shipped_jobs())
def test_every_copied_job_checks_from_another_directory_on_the_copied_machine(copy, tmp_path, monkeypatch,
                                                                               capsys, name):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    job = Path("..") / "mine" / "jobs" / name
    assert main(["check", str(job)]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "OK: the job can run" in out
    machine = out.splitlines()[0].split("machine ", 1)[1]
    assert (elsewhere / machine).resolve() == (copy / "machine.yaml").resolve()


def test_the_copy_is_the_one_in_use(copy, capsys):
    """An edit of the copied machine reaches its jobs: the link is to the copy, not the shipped file."""
    machine = copy / "machine.yaml"
    machine.write_text(machine.read_text().replace("max_velocity: 1.0,", "max_velocity: 0.0001,", 1))
    assert main(["check", str(copy / "jobs" / "paper-circle.yaml")]) == 2
    assert "NOT OK" in capsys.readouterr().out


def test_init_refuses_to_overwrite_and_writes_nothing_unless_asked(copy, capsys):
    job = copy / "jobs" / "pocket.yaml"
    job.write_text("# mine\n")
    (copy / "machine.yaml").unlink()
    assert main(["init", str(copy)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {copy}: holds ") and "pocket.yaml" in err and "--overwrite" in err
    assert job.read_text() == "# mine\n" and not (copy / "machine.yaml").exists()
    assert main(["init", str(copy), "--overwrite"]) == 0
    assert job.read_bytes() == (CONFIG / "jobs" / "pocket.yaml").read_bytes()
    assert (copy / "machine.yaml").exists()
