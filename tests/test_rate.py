"""The path-time rate: ramps within their bounds, and held, resumed and overridden streams validated as a job is."""

import dataclasses

import numpy as np
import pytest

from orthoglide.config.job import load_job
from orthoglide.model.differences import peaks
from orthoglide.plan.planner import plan_job
from orthoglide.run.checks import check_job
from orthoglide.stream.rate import PathTime, Rate, path_times, rate_limits, stream_peaks, unit_ramp, validate_sent
from orthoglide.stream.setpoints import SetpointError

from conftest import CONFIG, PAPER_JOB, machine_text

HELD_CYCLES = 300


def _prepared(job):
    report = check_job(job, job.machine.home, keep_stream=True)
    assert report.ok, report.problems
    stream, targets, limits = report.stream, report.validation.targets, report.rate
    return stream, targets, limits, PathTime(targets, stream.velocity, job.machine)


@pytest.fixture(scope="module")
def paper():
    return _prepared(load_job(PAPER_JOB))


@pytest.fixture(scope="module")
def gcode():
    return _prepared(load_job(CONFIG / "jobs" / "cam-pocket.yaml"))


@pytest.fixture(scope="module")
def wide_reserve(tmp_path_factory):
    """The paper job on a machine that keeps 60 % of acceleration and jerk for the rate: 120 % fits."""
    directory = tmp_path_factory.mktemp("reserve")
    (directory / "machine.yaml").write_text(machine_text(**{"rate_reserve:": "rate_reserve: 0.6"}))
    (directory / "job.yaml").write_text(PAPER_JOB.read_text().replace("../machine.yaml", "machine.yaml"))
    job = load_job(directory / "job.yaml")
    return job, _prepared(job)


def _run(prepared, machine, commands, cycles=None):
    stream, targets, limits, path = prepared
    rate = Rate(unit_ramp(limits, machine.motion.cycle_time), limits.ceiling)
    cycles = cycles or int(2 * len(targets) + 20 * len(rate.shape))
    tau, rates = path_times(rate, commands, path.end, cycles)
    return tau, rates, path.sample(tau)


def test_the_unit_ramp_keeps_its_slope_and_curvature_and_ends_at_one(paper):
    _, _, limits, _ = paper
    dt = 0.001
    u = unit_ramp(limits, dt)
    r = limits.ceiling * u
    assert u[0] == 0.0 and u[-1] == 1.0 and np.all(np.diff(u) >= 0)
    assert np.abs(np.diff(r)).max() / dt <= limits.slope * (1 + 1e-9)
    assert np.abs(np.diff(r, 2)).max() / dt ** 2 <= limits.curvature * (1 + 1e-6) + 1e-9 / dt ** 2


def test_at_the_rate_one_the_targets_sent_are_exactly_the_validated_ones(paper, job):
    stream, targets, limits, path = paper
    tau, _, sent = _run(paper, job.machine, {}, cycles=len(targets))
    np.testing.assert_array_equal(tau, np.arange(len(targets)))
    np.testing.assert_array_equal(sent, targets)
    out = np.zeros(3, np.int32)
    for k in (0, 1, 777, len(targets) - 1):
        path.at(float(k), out)
        np.testing.assert_array_equal(out, targets[k])


def test_the_servo_interpolation_matches_the_offline_one_between_rows(paper):
    _, targets, _, path = paper
    out = np.zeros(3, np.int32)
    taus = np.random.default_rng(1).uniform(0, path.end, 200)
    offline = path.sample(taus)
    for tau, expected in zip(taus, offline):
        path.at(float(tau), out)
        np.testing.assert_array_equal(out, expected)


def test_the_interpolation_is_exact_on_a_cubic_between_rows(job):
    """A cubic motion (what each constant-jerk phase of the stream is) is reproduced between rows to the count."""
    machine = job.machine
    dt = machine.motion.cycle_time
    t = dt * np.arange(50)
    c = np.array([[0.1, 0.7, 0.6], [0.2, -0.1, 0.05], [1.0, -2.0, 0.5], [30.0, -7.0, 11.0]])
    position = c[0] + np.outer(t, c[1]) + np.outer(t ** 2, c[2]) + np.outer(t ** 3, c[3])
    velocity = c[1] + np.outer(2 * t, c[2]) + np.outer(3 * t ** 2, c[3])
    cpm = np.array([d.counts_per_meter * d.sign for d in machine.drives])
    path = PathTime(position * cpm, velocity, machine)
    tau = np.random.default_rng(2).uniform(0, 49, 500)
    exact = (c[0] + np.outer(tau * dt, c[1]) + np.outer((tau * dt) ** 2, c[2]) + np.outer((tau * dt) ** 3, c[3])) * cpm
    assert np.abs(path.sample(tau) - exact).max() <= 0.5 + 1e-6


def _peak_cycles(stream, targets):
    """Where a hold is hardest: the cycles of each axis's peak velocity, acceleration and jerk, and mid-approach."""
    use = [np.argmax(np.abs(np.diff(stream.position, n=order, axis=0)), axis=0) for order in (1, 2, 3)]
    cycles = {int(c) for c in np.concatenate(use)} | {stream.path_start // 2, stream.path_start + 10}
    return sorted(c for c in cycles if 0 < c < len(targets) - 50)


@pytest.mark.parametrize("which", ["paper", "gcode"])
def test_a_hold_anywhere_stays_on_the_path_within_every_limit_and_resume_ends_where_the_job_ends(which, request, job):
    prepared = request.getfixturevalue(which)
    stream, targets, limits, path = prepared
    machine = job.machine
    ramp = len(unit_ramp(limits, machine.motion.cycle_time))
    starts = _peak_cycles(stream, targets)
    if which == "gcode":             # the blended corners and the exact stops of the program, too
        starts += [int(stream.path_start + k) for k in np.linspace(0, len(stream.plan.t) - 1, 12)[1:-1]]
    for start in starts:
        commands = {start: 0.0, start + ramp + HELD_CYCLES: 1.0}
        tau, rates, sent = _run(prepared, machine, commands)
        validate_sent(sent, tau, stream, machine)
        held = (rates == 0.0)
        assert held.sum() >= HELD_CYCLES - 1, start
        still = np.flatnonzero(held)
        assert np.all(sent[still[1:]] == sent[still[0]])              # the drives hold one position
        assert tau[-1] == path.end
        np.testing.assert_array_equal(sent[-1], targets[-1])         # the job ends where it ends


def test_an_override_of_100_50_120_percent_keeps_the_limits_and_the_path(wide_reserve):
    job, prepared = wide_reserve
    stream, targets, limits, path = prepared
    assert limits.ceiling >= 1.2
    commands = {stream.path_start + 500: 0.5, stream.path_start + 3000: 1.2}
    tau, rates, sent = _run(prepared, job.machine, commands)
    validate_sent(sent, tau, stream, job.machine)
    assert rates.max() == pytest.approx(1.2) and (rates == 0.5).sum() > 1000
    np.testing.assert_array_equal(sent[-1], targets[-1])
    # at a steady 120 % the path takes 1/1.2 of its time
    steady = np.flatnonzero(rates == 1.2)
    assert np.allclose(np.diff(tau[steady][:100]), 1.2)


def test_an_override_beyond_the_ceiling_is_held_to_it(paper, job):
    stream, targets, limits, path = paper
    tau, rates, sent = _run(paper, job.machine, {stream.path_start + 100: 10.0})
    assert rates.max() == limits.ceiling
    validate_sent(sent, tau, stream, job.machine)


def test_commands_during_a_ramp_are_taken_when_it_ends_and_reversals_stay_within_limits(paper, job):
    stream, targets, limits, path = paper
    ramp = len(unit_ramp(limits, job.machine.motion.cycle_time))
    start = stream.path_start + 2000
    tau, rates, sent = _run(paper, job.machine, {start: 0.0, start + ramp // 3: 1.0, start + ramp // 2: 0.0,
                                                  start + 4 * ramp: 1.0})
    validate_sent(sent, tau, stream, job.machine)
    assert rates[start + ramp // 2] < 1.0 and np.any(rates[start + ramp: start + 3 * ramp] == 0.0)
    np.testing.assert_array_equal(sent[-1], targets[-1])


@pytest.mark.parametrize("faster", [6.0])
def test_a_hold_ramped_faster_than_its_bounds_breaks_a_limit(paper, job, faster):
    """The bounds are needed: 6 times over them a hold breaks a limit somewhere (3 times over does not: the
    bounds add every peak at once, which the paper job does not meet at one cycle)."""
    stream, targets, limits, path = paper
    fast = dataclasses.replace(limits, slope=faster * limits.slope, curvature=faster ** 2 * limits.curvature)
    refused = []
    for start in _peak_cycles(stream, targets):
        rate = Rate(unit_ramp(fast, job.machine.motion.cycle_time), fast.ceiling)
        tau, _ = path_times(rate, {start: 0.0}, path.end, start + 2000)
        try:
            validate_sent(path.sample(tau), tau, stream, job.machine)
        except SetpointError as exc:
            refused.append(str(exc))
    assert any("acceleration" in r or "jerk" in r for r in refused), refused


def test_the_safe_override_is_the_largest_rate_at_which_the_stream_keeps_its_limits(paper, job):
    """Brute force: the stream run steadily at the safe override fits, 3 % faster does not (on the
    positions before rounding to counts, whose noise the validation allows for separately)."""
    stream, targets, limits, _ = paper
    machine = job.machine
    cpm = np.array([d.counts_per_meter * d.sign for d in machine.drives])
    path = PathTime(stream.position * cpm, stream.velocity, machine)
    peak = stream_peaks(stream.position, machine.motion.cycle_time)
    for factor, fits in ((0.995, True), (1.03, False)):
        r = limits.safe_override * factor
        tau = np.arange(0, path.end, r)
        row = np.minimum(tau.astype(int), len(path.coefficients) - 1)
        u = tau - row
        powers = np.stack([np.ones_like(u), u, u * u, u ** 3], axis=1)
        position = np.einsum("nk,nka->na", powers, path.coefficients[row]) / cpm
        use = peaks(position, machine.motion.cycle_time) / machine.limits
        assert (use.max() <= 1.0 + 1e-3) == fits, (factor, use.max())
    assert rate_limits(peak, machine).safe_override == pytest.approx(limits.safe_override)
