"""The strategies on the paper's circle: exactness, optimality, convergence and limits."""

import numpy as np
import pytest

from orthoglide.model import kinematics as kin
from orthoglide.plan import redundancy
from orthoglide.config.job import STRATEGIES, load_job
from orthoglide.plan.planner import PlanError, dynamic_problems, plan_job, read_csv, schedule_job, write_csv
from orthoglide.plan.timelaw import build_time_law

from conftest import PAPER_JOB, PAPER_JOB_TEXT, machine_text


@pytest.fixture(scope="module")
def plans(job):
    return {s: plan_job(job, s) for s in STRATEGIES}


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_every_strategy_keeps_the_tool_on_the_path_to_1e_9(job, plans, strategy):
    plan = plans[strategy]
    law = schedule_job(job, strategy).law           # the strategy's own: optimal's keeps the joints' bounds
    expected = job.path.point(law.sample(plan.t)[0])
    tool = kin.forward(job.machine.geometry, plan.rho, plan.assembly)
    assert np.max(np.linalg.norm(tool - expected, axis=1)) < 1e-9
    circle = np.linalg.norm(tool - np.array([0.1, 0.55]), axis=1)
    assert np.max(np.abs(circle - 0.4)) < 1e-9


def test_all_strategies_start_from_the_same_kappa_optimal_pose(job, plans):
    starts = {s: p.rho[0] for s, p in plans.items()}
    for rho in starts.values():
        np.testing.assert_allclose(rho, starts["optimal"], atol=1e-12)
    table = np.linspace(-1, 1, 200001)
    k, _ = redundancy.admissible_cost(job.machine, plans["optimal"].xy[:1], table)
    assert plans["optimal"].kappa[0] <= k.min() + 1e-12


def test_fixed_table_never_moves(plans):
    assert np.ptp(plans["fixed"].rho[:, 0]) == 0.0


def test_optimal_matches_a_brute_force_search_per_point(job, plans):
    plan = plans["optimal"]
    picks = np.linspace(0, len(plan.t) - 1, 21).astype(int)
    table = np.linspace(job.machine.joints[0].min, job.machine.joints[0].max, 100001)
    k, _ = redundancy.admissible_cost(job.machine, plan.xy[picks][:, None, :], table[None, :])
    brute = k.min(axis=1)
    assert np.all(plan.kappa[picks] <= brute + 1e-12)
    assert np.all(plan.kappa[picks] >= brute - 1e-8)   # the grid's own resolution
    np.testing.assert_allclose(plan.rho[picks, 0], table[np.argmin(k, axis=1)], atol=3e-5)


def test_optimal_finds_the_global_minimum_where_kappa_has_several_local_minima(job_files):
    """On a table along x from the sliders' origin, kappa(rho1) often has two or three minima."""
    machine = machine_text(**{"table:    {origin": "table:    {origin: [0.0, 0.0], direction_deg: 0.0}"})
    job = load_job(job_files(PAPER_JOB_TEXT, machine))
    rng = np.random.default_rng(1)
    xy = rng.uniform([-1.0, -1.0], [1.0, 1.5], (200, 2))
    table = np.linspace(-1, 1, 20001)
    k, _ = redundancy.admissible_cost(job.machine, xy[:, None, :], table[None, :])
    finite = np.where(np.isfinite(k), k, 1e300)
    minima = ((finite[:, 1:-1] < finite[:, :-2]) & (finite[:, 1:-1] < finite[:, 2:])).sum(axis=1)
    several = minima >= 2
    assert several.sum() >= 5
    best = redundancy.per_point_optimum(job.machine, xy)
    reachable = np.isfinite(k.min(axis=1))
    assert np.all(np.isnan(best[~reachable]))
    got, _ = redundancy.admissible_cost(job.machine, xy, np.nan_to_num(best))
    assert np.all(got[reachable] <= k.min(axis=1)[reachable] + 1e-9)
    # and it is the global basin, not a local one: next to the brute-force argmin
    np.testing.assert_allclose(best[several], table[np.argmin(k, axis=1)][several], atol=2e-4)


def test_optimal_reports_points_whose_optimum_sits_on_a_joint_limit(job_files):
    machine = machine_text(**{"table:    {min": "table:    {min: 0.2, max: 1.0, max_velocity: 1.0, "
                                                 "max_acceleration: 5.0, max_jerk: 100.0}",
                                 "home:": "home: [0.5, 0.75, 0.75]"})
    job = load_job(job_files(PAPER_JOB_TEXT, machine))
    plan = plan_job(job, "optimal")
    soft_min = job.machine.joints[0].soft_min
    assert soft_min == pytest.approx(0.2 + 10e-6)                # the default soft margin inside the travel
    on_min = np.abs(plan.rho[:, 0] - soft_min) < 1e-6
    assert on_min.any() and not on_min.all()
    np.testing.assert_array_equal(plan.on_limit, on_min)
    assert "table min" in plan.limits_touched(job.machine)
    table = np.linspace(0.2, 1.0, 80001)
    picks = np.flatnonzero(on_min)[::200]
    k, _ = redundancy.admissible_cost(job.machine, plan.xy[picks][:, None, :], table[None, :])
    first = np.argmax(np.isfinite(k), axis=1)                      # the first admissible table position
    assert np.all(np.argmin(k, axis=1) == first)     # brute force agrees: the optimum is the soft limit
    np.testing.assert_allclose(table[first], soft_min, atol=1e-5)


def test_least_norm_converges_under_step_refinement(job):
    law = build_time_law(job.path, job.path_limits)
    s = law.sample(np.linspace(0, law.duration, 501))[0]
    start = plan_job(job, "least_norm").rho[0, 0]
    runs = [redundancy.least_norm(job.machine, job.path.point, job.path.tangent, s, start, step)
            for step in (0.08, 0.04, 0.02, 0.01)]
    errors = [np.max(np.abs(a - b)) for a, b in zip(runs, runs[1:])]
    assert errors[0] > errors[1] > errors[2]
    assert errors[1] / errors[2] > 8          # fourth order: about 16 per halving
    assert errors[2] < 1e-7


def test_least_norm_integrates_the_same_across_its_blocks(job, monkeypatch):
    """The path is evaluated a block of steps at a time: blocks of 7 steps give the nodes of one block."""
    law = build_time_law(job.path, job.path_limits)
    length = float(law.sample(np.array([law.duration]))[0][0])
    whole = redundancy.least_norm_nodes(job.machine, job.path.point, job.path.tangent, length, 0.1)
    monkeypatch.setattr(redundancy, "LEAST_NORM_BLOCK", 7)
    blocks = redundancy.least_norm_nodes(job.machine, job.path.point, job.path.tangent, length, 0.1)
    assert len(whole[0]) > 7 * 100
    for a, b in zip(whole, blocks):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_least_norm_moves_with_the_pseudo_inverse(job, plans):
    """d rho1/ds along the plan equals (J^+ dr/ds)_1 at the same poses."""
    plan = plans["least_norm"]
    law = build_time_law(job.path, job.path_limits)
    s = law.sample(plan.t)[0]
    moving = slice(2000, 8000, 100)
    rate = np.gradient(plan.rho[:, 0], s)[moving]
    tangents = job.path.tangent(s[moving])
    expected = [kin.least_norm_table_rate(job.machine.geometry, xy.tolist(), float(r1), tg.tolist())
                for xy, r1, tg in zip(plan.xy[moving], plan.rho[moving, 0], tangents)]
    np.testing.assert_allclose(rate, expected, atol=1e-5)


def _fd_velocity_acceleration(plan):
    v = np.diff(plan.rho[:, 0]) / np.diff(plan.t)
    a = np.diff(v) / np.diff(plan.t)[1:]
    return np.abs(v).max(), np.abs(a).max()


def test_global_respects_the_table_velocity_and_acceleration_limits(job, plans):
    v, a = _fd_velocity_acceleration(plans["global"])
    table = job.machine.joints[0]
    assert v <= table.max_velocity * (1 + 1e-6) and a <= table.max_acceleration * (1 + 1e-3)


def test_global_is_never_worse_than_least_norm(plans):
    assert plans["global"].kappa.max() <= plans["least_norm"].kappa.max() + 1e-12


def test_global_keeps_the_feed_where_optimal_must_slow_down(job_files):
    machine = machine_text(**{"table:    {min": "table:    {min: -1.0, max: 1.0, max_velocity: 0.12, "
                                                 "max_acceleration: 0.5, max_jerk: 100.0}"})
    job = load_job(job_files(PAPER_JOB_TEXT, machine))
    optimal = plan_job(job, "optimal")
    assert not dynamic_problems(optimal, job.machine)            # its time law keeps the table's limits
    assert optimal.t[-1] > 1.2 * 10.0                             # by slowing down where the table cannot follow
    glob = plan_job(job, "global")
    v, a = _fd_velocity_acceleration(glob)
    assert v <= 0.12 * (1 + 1e-6) and a <= 0.5 * (1 + 1e-3)
    assert not [p for p in dynamic_problems(glob, job.machine) if p.startswith("table")]
    assert glob.t[-1] == pytest.approx(10.0)
    assert glob.kappa.max() <= plan_job(job, "least_norm").kappa.max() + 1e-12
    assert glob.kappa.max() < plan_job(job, "fixed").kappa.max()


def test_paper_figures_fixed_is_near_singular_and_optimisation_wins(plans):
    assert plans["fixed"].kappa.max() > 50
    assert plans["optimal"].kappa.max() < plans["least_norm"].kappa.max() < plans["fixed"].kappa.max()
    assert plans["optimal"].kappa.mean() < plans["least_norm"].kappa.mean()


def test_plan_csv_round_trips(plans, tmp_path):
    write_csv(plans["optimal"], tmp_path / "p.csv")
    assert (tmp_path / "p.csv").read_text().splitlines()[0] == "t,x,y,rho1,rho2,rho3,kappa"
    data = read_csv(tmp_path / "p.csv")
    np.testing.assert_allclose(data[:, 3:6], plans["optimal"].rho, atol=1e-11)


def test_a_path_through_a_singular_region_is_refused_with_point_and_time(job_files):
    job = load_job(job_files("machine: machine.yaml\nstrategy: fixed\ninitial_table_position: 0.9\n"
                             "path:\n  - circle: {centre: [0.1, 0.55], diameter: 0.8, duration: 10.0}\n"))
    with pytest.raises(PlanError, match=r"path point \d+ \(t = [\d.]+ s\)"):
        plan_job(job)


def test_compare_writes_the_summary_and_the_figures(tmp_path, capsys):
    from orthoglide.cli.main import main
    assert main(["compare", str(PAPER_JOB), "--out", str(tmp_path)]) == 0
    rows = (tmp_path / "summary.csv").read_text().splitlines()
    assert rows[0] == "strategy,max,mean,p95,min_w,feasible"
    assert [r.split(",")[0] for r in rows[1:]] == list(STRATEGIES)
    fixed = dict(zip(rows[0].split(","), rows[1].split(",")))
    assert float(fixed["max"]) > 50 and fixed["feasible"] == "True"
    for name in ("paths.png", "joints.png", "kappa.png", "kappa_per_strategy.png", "poses.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_optimal_with_an_initial_table_position_is_refused_for_that_reason(job_files, capsys):
    """optimal picks the first pose too: a given start cannot be kept, and no pose jumps to get there."""
    from orthoglide.cli.main import main
    path = job_files("machine: machine.yaml\nstrategy: optimal\ninitial_table_position: 0.5\n"
                     "path:\n  - circle: {centre: [0.1, 0.55], diameter: 0.8, duration: 10.0}\n")
    with pytest.raises(PlanError, match="initial_table_position .* cannot be kept"):
        plan_job(load_job(path))
    assert main(["check", str(path)]) == 2
    out = capsys.readouterr().out
    assert "initial_table_position (0.5 m) cannot be kept" in out and "feed" not in out
    job = load_job(path)
    table = job.machine.joints[0]
    for strategy in ("fixed", "least_norm", "global"):        # the others start where they are told, no jump
        plan = plan_job(job, strategy)
        assert plan.rho[0, 0] == pytest.approx(0.5, abs=1e-9)
        assert np.abs(np.diff(plan.rho[:, 0])).max() <= table.max_velocity * job.machine.motion.cycle_time


def test_global_control_points_keep_the_table_limits_exactly(job_files):
    """The convex-hull bounds: |first differences| <= v dt and |second differences| <= a dt^2 of the
    control points, with a table slow enough (0.3 m/s, 0.2 m/s^2) that the schedule uses both limits."""
    machine = machine_text(**{"table:    {min": "table:    {min: -1.0, max: 1.0, max_velocity: 0.3, "
                                                 "max_acceleration: 0.2, max_jerk: 100.0}"})
    job = load_job(job_files(PAPER_JOB_TEXT, machine))
    law = build_time_law(job.path, job.path_limits)
    start = float(redundancy.per_point_optimum(job.machine, job.path.point(np.zeros(1)))[0])
    spline = redundancy.global_schedule(job.machine, lambda t: job.path.point(law.sample(t)[0]), law.duration, start)
    table, dt = job.machine.joints[0], spline.interval
    first, second = np.diff(spline.control), np.diff(spline.control, n=2)
    assert np.abs(first).max() <= table.max_velocity * dt * (1 + 1e-12)
    assert np.abs(second).max() <= table.max_acceleration * dt * dt * (1 + 1e-12)
    assert np.abs(second).max() > 0.9 * table.max_acceleration * dt * dt     # both limits are used, not avoided
    assert np.abs(first).max() > 0.9 * table.max_velocity * dt


def _path_cases(job_files):
    paper = load_job(PAPER_JOB)
    several = load_job(job_files(PAPER_JOB_TEXT, machine_text(**{"table:    {origin":
                                                                  "table:    {origin: [0.0, 0.0], direction_deg: 0.0}"})))
    on_limit = load_job(job_files("machine: machine.yaml\npath:\n  - circle: {centre: [-0.6, -0.3], diameter: 0.2, "
                                  "duration: 10.0}\n", name="limit.yaml"))
    return [("paper", paper), ("several minima", several), ("on the table's limit", on_limit)]


@pytest.mark.parametrize("objective", ["kappa", "manipulability", "weighted"])
def test_path_optimum_is_the_per_point_optimum_along_a_path(job_files, objective):
    """Tracking the optimum along the path gives the global search's result at every point."""
    from orthoglide.config.job import DEFAULT_WEIGHTS, Objective
    chosen = Objective(objective, **(DEFAULT_WEIGHTS if objective == "weighted" else {}))
    for name, job in _path_cases(job_files):
        xy = plan_job(job, "fixed", step=0.002).xy if name != "several minima" else \
            0.6 * np.column_stack([np.cos(np.linspace(0, 6.3, 3000)), np.sin(np.linspace(0, 6.3, 3000))]) + [0.1, 0.4]
        full = redundancy.per_point_optimum(job.machine, xy, chosen)
        tracked = redundancy.path_optimum(job.machine, xy, chosen, chunk=700)
        reachable = np.isfinite(full)
        np.testing.assert_array_equal(np.isfinite(tracked), reachable)
        c_full = redundancy.admissible_cost(job.machine, xy[reachable], full[reachable], chosen)[0]
        c_tracked = redundancy.admissible_cost(job.machine, xy[reachable], tracked[reachable], chosen)[0]
        assert np.all(c_tracked <= c_full * (1 + 1e-9)), (name, np.max(c_tracked / c_full))


def test_path_optimum_catches_a_jump_to_another_basin_wherever_it_falls_between_anchors(job_files):
    """Where the global optimum jumps to another basin (0.19 m away) between two path points while the
    old basin lives on as a worse local minimum, the tracked optimum is the global one on both sides
    of the jump, whichever of a gap's points the jump falls after."""
    job = load_job(job_files(PAPER_JOB_TEXT, machine_text(**{"table:    {origin":
                                                             "table:    {origin: [0.0, 0.0], direction_deg: 0.0}"})))
    machine, every = job.machine, redundancy.ANCHOR_EVERY
    angle = np.linspace(0, 6.3, 48000)[4000:4100]        # 79 um apart: Newton converges in the old basin too
    xy = 0.6 * np.column_stack([np.cos(angle), np.sin(angle)]) + [0.1, 0.4]
    full = redundancy.per_point_optimum(machine, xy)
    jump = int(np.nanargmax(np.abs(np.diff(full))))           # between points jump and jump + 1
    assert abs(full[jump + 1] - full[jump]) > 0.15
    # after the jump the old basin is still there, an interior local minimum and worse: the trap
    near = full[jump] + np.linspace(-0.05, 0.05, 2001)
    old, _ = redundancy.admissible_cost(machine, np.broadcast_to(xy[jump + 1], (len(near), 2)), near)
    assert 0 < np.argmin(old) < len(near) - 1
    assert old.min() > redundancy.admissible_cost(machine, xy[jump + 1:jump + 2], full[jump + 1:jump + 2])[0][0] + 1e-3
    for offset in range(every):                                # the jump after point `offset` of the first gap
        piece = slice(jump - offset, jump - offset + 2 * every + 1)
        tracked = redundancy.path_optimum(machine, xy[piece])
        np.testing.assert_allclose(tracked, full[piece], rtol=0, atol=1e-6, err_msg=f"jump after point {offset}")


def test_the_basin_search_finds_golden_sections_minimum_with_newton_where_the_cost_is_smooth():
    """Three brackets: a smooth minimum (Newton ends it, to 1e-9 m), a minimum on an edge of the
    admissible set (+inf below it) and a kink (Newton cannot converge on either: golden section
    goes on), each the minimum that golden section alone finds, or better."""
    centres = np.array([0.3, -0.2, 0.1])

    def cost(which, x):
        c, kind = np.tile(centres[which], len(x) // len(which)), np.tile(which, len(x) // len(which))
        d = x - c
        with np.errstate(invalid="ignore"):
            return np.select([kind == 0, kind == 1], [2 + d * d + 0.3 * d ** 3, np.where(d >= 0, 2 + d, np.inf)],
                             2 + np.abs(d))

    low, high = centres - 0.03, centres + 0.025
    x, value = redundancy._basin_minima(cost, low, high, 40)
    golden_x, golden_value, _, _ = redundancy._golden(lambda x: cost(np.arange(3), x), low, high, 40)
    assert np.all(value <= golden_value) and np.all(np.abs(x - centres) < 1e-9)
    assert abs(golden_x[0] - centres[0]) > abs(x[0] - centres[0])        # Newton's is the finer


def test_the_basin_search_of_no_bracket_is_empty():
    """No grid minimum anywhere (every point out of reach): nothing to refine, no call of the cost."""
    def cost(which, x):
        raise AssertionError("called")

    x, value = redundancy._basin_minima(cost, np.zeros(0), np.zeros(0), 40)
    assert x.shape == value.shape == (0,)


def test_the_optimum_near_a_known_one_is_the_full_searchs(job):
    """Points a millimetre around path points, from those points' optima: the global search's optimum
    at each (the path's several-minima circle included, where a jump sits between basins)."""
    machine = job.machine
    for centre in (job.path.point(np.linspace(0.0, job.path.length, 400)),
                   0.6 * np.column_stack([np.cos(np.linspace(0, 6.3, 400)), np.sin(np.linspace(0, 6.3, 400))]) + [0.1, 0.4]):
        start = redundancy.per_point_optimum(machine, centre)
        rng = np.random.default_rng(3)
        near = centre + rng.uniform(-1.4e-3, 1.4e-3, centre.shape)
        got = redundancy.optimum_near(machine, near, start)
        full = redundancy.per_point_optimum(machine, near)
        reachable = np.isfinite(full)
        np.testing.assert_array_equal(np.isfinite(got), reachable)
        c_got = redundancy.admissible_cost(machine, near[reachable], got[reachable])[0]
        c_full = redundancy.admissible_cost(machine, near[reachable], full[reachable])[0]
        assert np.all(c_got <= c_full * (1 + 1e-9)), np.max(c_got / c_full)


def test_global_run_slower_keeps_its_poses_along_the_path_and_a_fast_table_job_runs(job_files):
    """A table fast enough (5 m/s, 40 m/s^2) that global's schedule drives the sliders past their
    acceleration: slowed down, it is the same B-spline on knots further apart (the poses along
    the path unchanged, every axis slower together), so the check finds the scale that fits.
    Planned again at each slower timing, the table used its limits again and the job was refused
    as needing more than 8 times."""
    from orthoglide.run.checks import checked_stream
    machine = machine_text(**{"table:    {min": "table:    {min: -1.0, max: 1.0, max_velocity: 5.0, "
                                                 "max_acceleration: 40.0, max_jerk: 100.0}"})
    job = load_job(job_files(PAPER_JOB_TEXT.replace("optimal", "global"), machine))
    one, slow = schedule_job(job), schedule_job(job, time_scale=2.5)
    t = np.linspace(0.0, one.duration, 2001)
    assert slow.duration == pytest.approx(2.5 * one.duration, rel=1e-12)
    assert np.allclose(slow.spline(2.5 * t), one.spline(t), rtol=0, atol=1e-12)
    assert np.allclose(slow.xy(2.5 * t), one.xy(t), rtol=0, atol=1e-12)
    check, _ = checked_stream(job, job.machine.home, seconds=3.0)
    assert 1.0 < check.time_scale < 8.0


def test_global_plans_the_table_within_the_streams_limits_its_jerk_included(job_files):
    """The table schedule is made at the stream's limits (the rate reserve's share kept), and its
    knots far enough apart that the curve's jerk, a third difference over dt^3, keeps the
    table's: a slow table whose jerk binds (0.3 m/s, 0.2 m/s^2, 0.6 m/s^3)."""
    machine = machine_text(**{"table:    {min": "table:    {min: -1.0, max: 1.0, max_velocity: 0.3, "
                                                 "max_acceleration: 0.2, max_jerk: 0.6}"})
    job = load_job(job_files(PAPER_JOB_TEXT.replace("optimal", "global"), machine))
    stream = job.machine.reserved().joints[0]
    spline = schedule_job(job).spline
    dt, c = spline.interval, spline.control
    assert np.abs(np.diff(c)).max() <= stream.max_velocity * dt * (1 + 1e-9)
    assert np.abs(np.diff(c, 2)).max() <= stream.max_acceleration * dt * dt * (1 + 1e-9)
    assert np.abs(np.diff(c, 2)).max() > 0.9 * stream.max_acceleration * dt * dt      # it does use them
    assert np.abs(np.diff(c, 3)).max() <= stream.max_jerk * dt ** 3 * (1 + 1e-9)
