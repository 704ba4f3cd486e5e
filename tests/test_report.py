"""`orthoglide report RUN_DIR`: the figures and the page of real runs, checked against the log and in a browser.

Three real runs of a short job on the virtual bus: one that completes, one stopped by an
injected fault, one killed (SIGKILL) mid-job. Their pages are opened in headless
chromium (Debian's package; tools/test installs it, the browser tests skip without it),
and each page's screenshot is kept beside it as the test's artefact:
    <pytest's base temp>/report-<run>0/log/browser/screenshot.png
(pytest prints nothing of it: choose the base with --basetemp, or run with -s to see each path).
"""

from __future__ import annotations

import base64
import json
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from orthoglide.cli.main import main
from orthoglide.config.job import load_job
from orthoglide.report.run_report import FIGURES, analyse, read_run
from orthoglide.run.run import RunFailed

from conftest import MACHINE_FILE
from test_run import SHORT_JOB, run_with

CHROMIUM = shutil.which("chromium")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (tools/test installs "
                                                             "Debian's package: apt-get install -y chromium)")
CENTRE, RADIUS = np.array([0.1, 0.55]), 0.1             # SHORT_JOB's circle


def write_job(directory):
    (directory / "machine.yaml").write_text(MACHINE_FILE.read_text())
    (directory / "job.yaml").write_text(SHORT_JOB)
    return directory / "job.yaml"


@pytest.fixture(scope="module")
def completed(tmp_path_factory, request):
    base = tmp_path_factory.mktemp("report-completed")
    job = load_job(write_job(base))
    run_with(job, base / "log", request)
    return job, base / "log"


@pytest.fixture(scope="module")
def faulted(tmp_path_factory, request):
    base = tmp_path_factory.mktemp("report-faulted")
    job = load_job(write_job(base))
    with pytest.raises(RunFailed, match="drive 2"):
        run_with(job, base / "log", request, lambda sims: sims.inject(2, "following_error"), at=800)
    return job, base / "log"


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """`orthoglide run` in a process of its own, SIGKILLed 600 cycles into the job, its last line then cut."""
    base = tmp_path_factory.mktemp("report-killed")
    log = base / "log"
    process = subprocess.Popen([sys.executable, "-m", "orthoglide", "run", str(write_job(base)), "--no-realtime",
                                "--log", str(log)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and process.poll() is None:
            if (log / "feedback.csv").exists() and (log / "feedback.csv").read_text().count("\n") > 600:
                break
            time.sleep(0.02)
        assert process.poll() is None, "the run ended before it could be killed"
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    feedback = log / "feedback.csv"
    text = feedback.read_text()
    if text.endswith("\n"):                      # what a kill in the middle of a write leaves
        feedback.write_text(text[:-10])
    return load_job(base / "job.yaml"), log


def report(log, out=None, machine=None):
    """The report of `log` as the command writes it; its directory."""
    assert main(["report", str(log)] + (["--out", str(out)] if out else [])
                + (["--machine", str(machine)] if machine else [])) == 0
    return out or log / "report"


def embedded_images(page: str) -> list[bytes]:
    return [base64.b64decode(data) for data in re.findall(r"<img [^>]*src='data:image/png;base64,([^']*)'", page)]


def check_page_embeds_its_figures(out):
    page = (out / "report.html").read_text()
    assert embedded_images(page) == [(out / name).read_bytes() for name in FIGURES]
    assert not re.search(r"""(src|href)\s*=\s*['"]?(https?:|//)""", page)     # loads nothing from anywhere
    return page


def test_the_report_of_a_completed_run_draws_what_the_log_says(completed, capsys):
    job, log = completed
    out = report(log)
    assert "completed, " in capsys.readouterr().out
    page = check_page_embeds_its_figures(out)
    assert "What the log lacks" not in page
    summary = json.loads((log / "summary.json").read_text())
    a = analyse(read_run(log), job.machine)
    assert len(a.t) == summary["cycles"]
    # the loop's worst following error is the largest of the logged ones
    np.testing.assert_allclose(a.following_error.max(axis=0), summary["worst_following_error_m"], atol=1e-9)
    # the commanded tool, by forward kinematics in the derived assembly mode, is on the job's circle
    on_path = slice(summary["path_start_cycle"], summary["stream_cycles"])
    radius = np.linalg.norm(a.tool_commanded[on_path] - CENTRE, axis=1)
    assert np.abs(radius - RADIUS).max() < job.machine.motion.path_tolerance + 1e-7
    actual = np.linalg.norm(a.tool_actual[on_path] - CENTRE, axis=1)
    assert np.abs(actual - RADIUS).max() < 2 * a.limit.max()
    assert a.marks == []
    for k, name in enumerate(a.names):
        assert f"<td>{name}</td><td>{1e3 * a.following_error[:, k].max():.4f}</td>" in page


def test_the_report_of_a_faulted_run_marks_the_fault_where_it_happened(faulted):
    job, log = faulted
    page = check_page_embeds_its_figures(report(log, out=log / "elsewhere"))
    summary = json.loads((log / "summary.json").read_text())
    a = analyse(read_run(log), job.machine)
    [mark] = a.marks
    assert mark.row == summary["stop_cycle"] == len(a.t) - 1
    assert mark.label.startswith("fault: drive 2") and mark.label.endswith("; FAULT statusword: drive 2")
    # slider_a (node 2) stalled: its following error grew to its worst of the run at the fault
    assert a.following_error[mark.row, 1] == a.following_error[:, 1].max() > 0.5 * a.limit[1]
    assert f"<b>t {a.t[mark.row]:.3f} s</b> (cycle {mark.row}): fault: drive 2" in page
    assert (log / "elsewhere" / "report.html").exists() and not (log / "report").exists()


def test_the_report_of_a_killed_run_says_what_is_missing(killed, capsys):
    job, log = killed
    assert main(["report", str(log)]) == 2
    assert capsys.readouterr().err == (f"error: {log}: its summary.json does not name the machine: "
                                       "give --machine FILE\n")
    page = check_page_embeds_its_figures(report(log, machine=job.machine.file))
    record = read_run(log)
    complete = (log / "feedback.csv").read_text().count("\n") - 1
    assert record.cycles == complete > 600
    assert any(n.startswith("summary.json: missing") for n in record.notes)
    assert any(n.startswith("feedback.csv: its last line is cut short") for n in record.notes)
    a = analyse(record, job.machine)
    assert [(m.row, m.label) for m in a.marks] == [(complete - 1, "the log ends here (no summary.json)")]
    assert "What the log lacks" in page and "summary.json: missing" in page


def test_a_directory_without_a_run_log_is_one_line(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith(f"error: {tmp_path}: not a run log")


PROBE = """<script>window.__errors=[];
addEventListener('error',e=>__errors.push(String(e.message||(e.target&&e.target.tagName))),true);
addEventListener('load',()=>document.body.setAttribute('data-check',JSON.stringify({errors:__errors,
 images:[...document.images].map(i=>[i.alt,i.complete,i.naturalWidth,i.naturalHeight])})));</script>"""


def chromium(*args):
    done = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                           "--host-resolver-rules=MAP * ~NOTFOUND", *args],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def check_in_the_browser(out):
    """Every figure decodes in chromium, offline, with no error; the screenshot is kept in `out`."""
    probe = out / "probe.html"                  # the page as written, with a script that reports what loaded
    probe.write_text((out / "report.html").read_text().replace("<head>", "<head>" + PROBE, 1))
    dom = chromium("--virtual-time-budget=5000", "--dump-dom", probe.as_uri())
    found = re.search(r'data-check="([^"]*)"', dom)
    assert found, "the page did not finish loading"
    check = json.loads(found.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    assert check["errors"] == []
    import matplotlib.image
    assert [alt for alt, *_ in check["images"]] == [name.removesuffix(".png") for name in FIGURES]
    for alt, complete, width, height in check["images"]:
        png = matplotlib.image.imread(out / f"{alt}.png")
        assert complete and (height, width) == png.shape[:2], alt
    shot = out / "screenshot.png"
    chromium("--window-size=1280,3400", f"--screenshot={shot}", (out / "report.html").as_uri())
    pixels = matplotlib.image.imread(shot)
    assert pixels.shape[:2] == (3400, 1280) and pixels[..., :3].std() > 0.05     # drawn, not blank
    print(f"screenshot: {shot}")


@needs_chromium
@pytest.mark.parametrize("run", ["completed", "faulted", "killed"])
def test_the_page_loads_in_a_real_browser_with_every_figure(run, request):
    job, log = request.getfixturevalue(run)
    check_in_the_browser(report(log, out=log / "browser", machine=job.machine.file))
