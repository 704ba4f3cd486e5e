"""What a hostile but realistic user can give the CLI: one line, its exit status, no traceback, no hang.

The mistakes inside job and machine files are in test_bad_files.py; here are the rest:
files that are not files, command-line values, run logs, the CLI's one place for
failures, the limits on input, and, in subprocesses with a timeout and a memory limit,
the inputs that used to hang or eat memory.
"""

import os
import re
import resource
import signal
import subprocess
import sys
import threading
import time

import pytest

from orthoglide.cli import main as cli
from orthoglide.cli.main import main
from orthoglide.config.gcode import read_gcode
from orthoglide.config.limits import MAX_FILE_BYTES
from orthoglide.config.machine import load_machine
from orthoglide.config.job import load_job
from orthoglide.plan import timelaw
from orthoglide.servo.runlog import holds_run_log, new_run_directory

from conftest import MACHINE_FILE, PAPER_JOB, PAPER_JOB_TEXT, machine_text

SHORT_LINE = """machine: machine.yaml
strategy: fixed
start: [0.1, 0.55]
path:
  - line: {to: [0.11, 0.55], feed: 0.05}
"""
GCODE_JOB = "machine: machine.yaml\nstrategy: fixed\ngcode: {file: part.ngc}\n"
GCODE = "G21 G90\nG0 X100 Y550\nG1 X110 F3000\nM2\n"


def one_error_line(capsys, argv, code=2, pattern=""):
    """Run the CLI in-process; it must exit `code` with one stderr line `error: ...` matching `pattern`
    (`run` says first, on a line of its own, which bus and log it uses)."""
    result = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert result == code, err
    lines = err.strip().splitlines()
    if argv[0] == "run" and len(lines) == 2 and "log in" in lines[0]:
        lines = lines[1:]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert re.search(pattern, lines[0]), (pattern, lines[0])
    assert "Traceback" not in err
    return lines[0]


# -- files that are not (ordinary) files ----------------------------------------------------

def test_a_device_is_refused_at_once(capsys):
    one_error_line(capsys, ["check", "/dev/zero"], pattern=r"^error: /dev/zero: is not a regular file")


def test_a_fifo_as_gcode_file_is_refused_without_blocking(capsys, job_files):
    path = job_files(GCODE_JOB)
    os.mkfifo(path.parent / "part.ngc")
    one_error_line(capsys, ["plan", path], pattern=rf"^error: {re.escape(str(path))}:3: gcode.file: "
                                                   r"is not a regular file \(a pipe or a device\?\): .*part.ngc")


def test_a_file_over_the_size_limit_is_refused(capsys, job_files):
    path = job_files(PAPER_JOB_TEXT + "#" * MAX_FILE_BYTES + "\n")
    one_error_line(capsys, ["plan", path], pattern=r": is larger than 8 MiB \(MAX_FILE_BYTES")


def test_a_gcode_file_with_a_byte_order_mark_is_read(capsys, job_files):
    path = job_files(GCODE_JOB)
    (path.parent / "part.ngc").write_bytes(b"\xef\xbb\xbf" + GCODE.encode())
    assert main(["plan", str(path)]) == 0, capsys.readouterr().err


def test_a_job_file_with_a_byte_order_mark_is_read(capsys, job_files):
    path = job_files(PAPER_JOB_TEXT)
    path.write_bytes(b"\xef\xbb\xbf" + PAPER_JOB_TEXT.encode())
    assert main(["plan", str(path)]) == 0, capsys.readouterr().err


def test_many_comments_on_one_line_take_linear_time():
    # 300,000 comments on one line: a quadratic scan takes minutes, a linear one well under a second
    started = time.process_time()
    segments = read_gcode("G0 X0 Y0\n" + "(a)" * 300_000 + "\nG1 X1 F100\n", None)
    assert len(segments) == 1
    assert time.process_time() - started < 5.0


def test_a_gcode_number_beyond_the_magnitude_limit_is_refused():
    with pytest.raises(Exception, match=r"<program>:2: gcode: word X has a number beyond \+-1e\+12"):
        read_gcode("G0 X0 Y0\nG1 X" + "9" * 400 + " F100\n", None)


# -- the cycle time and the waypoint interval (item 7) ----------------------------------------

@pytest.mark.parametrize("cycle, waypoint", [(0.002, 0.004), (0.003, 0.006), (0.001, 0.005),
                                             (0.0025, 0.005), (0.02, 0.02)])
def test_an_unset_waypoint_interval_follows_the_cycle(tmp_path, cycle, waypoint):
    text = machine_text(**{"cycle_time:": f"cycle_time: {cycle}", "waypoint_interval:": "# default"})
    (tmp_path / "machine.yaml").write_text(text)
    motion = load_machine(tmp_path / "machine.yaml").motion
    assert motion.waypoint_interval == pytest.approx(waypoint, rel=1e-12)


def test_a_2_ms_cycle_runs_the_paper_job_with_the_shipped_machine_file(capsys, job_files):
    text = MACHINE_FILE.read_text().replace("cycle_time: 0.001 ", "cycle_time: 0.002 ")
    text = "\n".join(line for line in text.splitlines() if "waypoint_interval" not in line) + "\n"
    path = job_files(PAPER_JOB_TEXT, text)
    assert main(["check", str(path)]) == 0, capsys.readouterr()
    assert "cycles of 2 ms" in capsys.readouterr().out


# -- command-line values -------------------------------------------------------------------

@pytest.mark.parametrize("value", ["nan,0.75,0.75", "0,inf,0.75", "0,0.75", "0,0.75,x"])
@pytest.mark.parametrize("command", ["setpoints", "check"])
def test_from_must_be_three_finite_positions(capsys, command, value):
    one_error_line(capsys, [command, PAPER_JOB, "--from", value], pattern=r"^error: --from: give three joint")


def test_from_outside_the_travel_is_refused(capsys):
    one_error_line(capsys, ["setpoints", PAPER_JOB, "--from", "0,0.75,9"],
                   pattern=r"^error: --from: slider_b at 9 m is outside its travel 0..1.5 m")


@pytest.mark.parametrize("command", ["plan", "setpoints"])
def test_an_unwritable_out_is_one_line(capsys, tmp_path, command):
    (tmp_path / "a-file").write_text("")
    one_error_line(capsys, [command, PAPER_JOB, "--out", tmp_path / "a-file" / "x.csv"],
                   pattern=r"a-file/x.csv: Not a directory$")


def test_compare_out_a_file_is_one_line(capsys, tmp_path):
    (tmp_path / "a-file").write_text("")
    one_error_line(capsys, ["compare", PAPER_JOB, "--out", tmp_path / "a-file"],
                   pattern=r"^error: --out .*a-file: cannot make the directory: File exists")


def test_compare_when_every_strategy_fails(capsys, job_files, tmp_path):
    path = job_files("machine: machine.yaml\npath:\n  - circle: {centre: [2.5, 0.55], diameter: 0.8, duration: 10}\n")
    one_error_line(capsys, ["compare", path, "--out", tmp_path / "figures"],
                   pattern=r"no strategy can plan the job; fixed: path point 0")


def test_sim_drives_nodes_not_numbers(capsys):
    one_error_line(capsys, ["sim-drives", "--bus", "virtual", "--nodes", "1,x"],
                   pattern=r"^error: --nodes: give node ids separated by commas, e.g. 1,2,3; got '1,x'$")


def test_bench_cycles_beyond_the_limit_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exit:
        main(["bench", "scheduler", "--cycles", "10000000000"])
    assert exit.value.code == 2
    assert "--cycles must be 1..2000000 (MAX_CYCLES)" in capsys.readouterr().err


def test_a_socketcan_interface_that_does_not_exist(capsys, tmp_path):
    one_error_line(capsys, ["run", PAPER_JOB, "--bus", "socketcan", "--channel", "nosuchcan0", "--no-realtime",
                            "--log", tmp_path / "log"],
                   pattern=r"^error: --bus socketcan --channel nosuchcan0: cannot open the bus: ")


# -- run logs (item 5) ------------------------------------------------------------------------

def test_run_directories_of_the_same_second_never_collide(tmp_path):
    made = []
    threads = [threading.Thread(target=lambda: made.append(new_run_directory(tmp_path / "runs", "20250101-120000")))
               for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(set(made)) == 8
    assert sorted(p.name for p in made) == sorted(["20250101-120000"] + [f"20250101-120000-{n}" for n in range(2, 9)])


def test_log_on_an_existing_run_log_is_refused_unless_overwrite(capsys, job_files, tmp_path, request):
    path = job_files(SHORT_LINE)
    log = tmp_path / "log"
    log.mkdir()
    (log / "summary.json").write_text("{}\n")
    assert holds_run_log(log)
    argv = ["run", path, "--channel", f"test-{request.node.name}", "--no-realtime", "--log", log]
    one_error_line(capsys, argv, pattern=r"^error: --log .*log: holds a run log already \(give --overwrite")
    assert (log / "summary.json").read_text() == "{}\n"
    assert main([str(a) for a in argv + ["--overwrite"]]) == 0, capsys.readouterr().err
    assert '"outcome": "completed"' in (log / "summary.json").read_text()


def test_log_a_file_is_one_line(capsys, tmp_path):
    (tmp_path / "a-file").write_text("")
    one_error_line(capsys, ["run", PAPER_JOB, "--no-realtime", "--log", tmp_path / "a-file"],
                   pattern=r"^error: --log .*a-file: cannot make the run log directory: File exists")


# -- the CLI's one place for failures (item 6) ------------------------------------------------

def test_a_bug_is_one_line_and_exit_1_and_its_traceback_under_verbose(capsys, monkeypatch):
    def broken(args):
        raise RuntimeError("planted")

    monkeypatch.setattr(cli, "cmd_plan", broken)
    one_error_line(capsys, ["plan", PAPER_JOB], code=1,
                   pattern=r"^error: a bug in orthoglide: RuntimeError: planted \(run with -v for the traceback")
    assert main(["-v", "plan", str(PAPER_JOB)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "RuntimeError: planted" in err


def test_sigterm_outside_the_servo_loop_exits_143(capsys, monkeypatch):
    def terminated(args):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
        return 0

    monkeypatch.setattr(cli, "cmd_plan", terminated)
    one_error_line(capsys, ["plan", PAPER_JOB], code=143, pattern=r"^error: terminated$")
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_the_time_law_refuses_a_path_past_the_longest_job(monkeypatch, capsys):
    monkeypatch.setattr(timelaw, "MAX_JOB_DURATION", 5.0)
    with pytest.raises(timelaw.TimeLawError, match=r"the path takes 10 s at its feeds, more than MAX_JOB_DURATION"):
        timelaw.build_time_law(load_job(PAPER_JOB).path, load_job(PAPER_JOB).path_limits)
    one_error_line(capsys, ["plan", PAPER_JOB], pattern=r"paper-circle.yaml: the path takes 10 s at its feeds")


def _circles(hours: float) -> str:
    """The paper's circle, 10 s a turn, for `hours` (entries of 100 turns at most)."""
    turns, lines = hours * 360.0, []
    while turns > 1e-9:
        n = min(turns, 100.0)
        lines.append(f"  - circle: {{centre: [0.1, 0.55], diameter: 0.8, turns: {n:g}, duration: {10 * n:g}}}\n")
        turns -= n
    return "machine: machine.yaml\nstrategy: fixed\npath:\n" + "".join(lines)


def test_an_hour_long_job_is_for_check_and_run_and_the_whole_job_commands_say_so(job_files, capsys):
    """check and run take a job of hours in chunks; plan, setpoints and compare, which hold a whole
    job, refuse it at the segment where it passes MAX_CYCLES and name the commands to use."""
    path = job_files(_circles(1.0))
    job = load_job(path)                              # what check and run read
    assert len(job.path.segments) == 4 and job.path.length > 900
    for command in ("plan", "setpoints", "compare"):
        extra = ["--out", str(path.parent / "out")] if command == "compare" else []
        one_error_line(capsys, [command, str(path), *extra],
                       pattern=r"job.yaml:\d+: path\[2\]\.circle: the path takes at least 29\d\d\.\d+ s up to here: "
                               r"3e\+06 cycles of 1 ms, more than MAX_CYCLES, 2,000,000, that plan, setpoints and "
                               r"compare hold whole; check and run take it in chunks \(up to 30,000,000\)")


def test_a_job_longer_than_a_shift_is_refused_by_check_and_run_too(job_files, capsys):
    path = job_files(_circles(8.05))
    for command in ("check", "run"):
        one_error_line(capsys, [command, str(path)],
                       pattern=r"job.yaml:\d+: path\[28\]\.circle: the path takes at least 289\d\d\.\d s up to "
                               r"here: more than MAX_JOB_DURATION, 28800 s")


# -- the inputs that used to hang or eat memory, each in a process of its own ---------------

MEMORY_LIMIT = 2 * 2**30        # bytes of address space: a few hundred MB is what a refusal needs
HANGS = {
    "a line of 1e10 m": "start: [0.0, 0.4]\npath:\n  - line: {to: [1.0e+10, 0.4], feed: 1.0e+11}\n",
    "a feed of 1e-9 m/s": "start: [0.0, 0.4]\npath:\n  - line: {to: [0.2, 0.4], feed: 1.0e-9}\n",
    "a duration of 1e9 s": "path:\n  - circle: {centre: [0.1, 0.55], diameter: 0.8, duration: 1.0e+9}\n",
    "a 400-digit number": "start: [0.0, 0.4]\npath:\n  - line: {to: [0.2, 0.4], feed: " + "1" * 400 + "}\n",
}


def _limited():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def run_limited(*argv, cwd):
    done = subprocess.run([sys.executable, "-m", "orthoglide", *map(str, argv)], cwd=cwd, capture_output=True,
                          text=True, timeout=60, preexec_fn=_limited)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), done.stderr
    return lines[0]


@pytest.mark.parametrize("command", ["check", "run"])
@pytest.mark.parametrize("name", list(HANGS))
def test_absurd_numbers_end_fast_within_memory(job_files, tmp_path, name, command):
    path = job_files("machine: machine.yaml\nstrategy: fixed\n" + HANGS[name])
    run_limited(command, path, *(["--log", tmp_path / "log"] if command == "run" else []), cwd=tmp_path)
    assert not (tmp_path / "log").exists()


@pytest.mark.parametrize("command", ["check", "run"])
def test_a_1_ns_cycle_ends_fast_within_memory(job_files, tmp_path, command):
    path = job_files(PAPER_JOB_TEXT, machine_text(**{"cycle_time:": "cycle_time: 1.0e-9"}))
    line = run_limited(command, path, cwd=tmp_path)
    assert "motion.cycle_time: must be >= 0.00025 s" in line


def test_check_dev_zero_ends_fast_within_memory(tmp_path):
    assert "is not a regular file" in run_limited("check", "/dev/zero", cwd=tmp_path)


def test_a_fifo_ends_fast(job_files, tmp_path):
    path = job_files(GCODE_JOB)
    os.mkfifo(path.parent / "part.ngc")
    assert "is not a regular file" in run_limited("check", path, cwd=tmp_path)
