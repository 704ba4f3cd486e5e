"""The objectives: their costs, and the per-point optimum of each against brute force."""

import numpy as np
import pytest

from orthoglide.config.job import Objective, load_job
from orthoglide.model import kinematics as kin
from orthoglide.plan import redundancy
from orthoglide.plan.objective import cost, limit_closeness
from orthoglide.plan.planner import plan_job

from conftest import PAPER_JOB, PAPER_JOB_TEXT, machine_text

OBJECTIVES = [Objective("kappa"), Objective("manipulability"), Objective("weighted", 0.1, 0.1),
              Objective("weighted", 2.0, 0.5)]
IDS = ["kappa", "manipulability", "weighted", "weighted-heavy"]


@pytest.fixture(scope="module")
def paper():
    return load_job(PAPER_JOB)


def test_costs_are_kappa_one_over_w_and_the_weighted_sum(paper):
    machine = paper.machine
    rng = np.random.default_rng(4)
    xy = rng.uniform([-0.3, 0.15], [0.5, 0.95], (400, 2))
    rho1 = rng.uniform(-1, 1, 400)
    rho = kin.inverse(machine.geometry, xy, rho1)
    k, parallel, serial = kin.conditioning(machine.geometry, xy, rho)
    ok = np.isfinite(cost(Objective("kappa"), machine, xy, rho))
    assert 50 < ok.sum() < 400
    np.testing.assert_allclose(cost(Objective("kappa"), machine, xy, rho)[ok], k[ok], rtol=1e-14)
    jac = kin.jacobian(machine.geometry, xy[ok], rho[ok])
    w = np.sqrt(np.linalg.det(jac @ np.swapaxes(jac, 1, 2)))
    np.testing.assert_allclose(cost(Objective("manipulability"), machine, xy, rho)[ok], 1 / w, rtol=1e-10)
    low, high = machine.soft_lower, machine.soft_upper          # the admissible interval is the soft limits'
    joint_index = np.mean((high - low)**2 / (4 * (rho - low) * (high - rho)), axis=1) - 1
    expected = k + 0.3 * joint_index + 0.7 * ((1 / parallel + 1 / serial) / 2 - 1)
    np.testing.assert_allclose(cost(Objective("weighted", 0.3, 0.7), machine, xy, rho)[ok], expected[ok], rtol=1e-12)
    assert np.all(np.isinf(cost(Objective("weighted", 0.3, 0.7), machine, xy, rho)[~ok]))


def test_joint_limit_closeness_is_zero_at_mid_travel_and_infinite_at_a_limit(paper):
    machine = paper.machine
    middle = (machine.lower + machine.upper) / 2
    assert limit_closeness(machine, middle[None])[0] == pytest.approx(0.0, abs=1e-15)
    for axis in range(3):
        at_limit = middle.copy()
        at_limit[axis] = machine.upper[axis]
        assert np.isinf(limit_closeness(machine, at_limit[None])[0])
    near = middle.copy()
    near[1] = machine.lower[1] + 0.01 * (machine.upper[1] - machine.lower[1])
    assert limit_closeness(machine, near[None])[0] > 7


@pytest.mark.parametrize("objective", OBJECTIVES, ids=IDS)
def test_per_point_optimum_is_the_global_one_where_the_cost_has_several_local_minima(job_files, objective):
    """On a table along x from the sliders' origin each cost often has two or more minima in rho1
    (1/w on the edges of the admissible set: the singularity margins)."""
    machine = machine_text(**{"table:    {origin": "table:    {origin: [0.0, 0.0], direction_deg: 0.0}"})
    job = load_job(job_files(PAPER_JOB_TEXT, machine))
    rng = np.random.default_rng(1)
    xy = rng.uniform([-1.0, -1.0], [1.0, 1.5], (200, 2))
    table = np.linspace(-1, 1, 20001)
    c, _ = redundancy.admissible_cost(job.machine, xy[:, None, :], table[None, :], objective)
    finite = np.where(np.isfinite(c), c, 1e300)
    minima = ((finite[:, 1:-1] < finite[:, :-2]) & (finite[:, 1:-1] < finite[:, 2:])).sum(axis=1)
    several = minima >= 2
    assert several.sum() >= 5
    best = redundancy.per_point_optimum(job.machine, xy, objective)
    reachable = np.isfinite(c.min(axis=1))
    assert reachable.sum() > 100 and np.all(np.isnan(best[~reachable]))
    got, _ = redundancy.admissible_cost(job.machine, xy, np.nan_to_num(best), objective)
    brute = c.min(axis=1)[reachable]
    assert np.all(np.isfinite(got[reachable]))                  # admissible, and no 0.1 mm sample beats it
    assert np.all(got[reachable] <= brute * (1 + 1e-9))
    # and it is the global basin, not a local one: next to the brute-force argmin
    np.testing.assert_allclose(best[several], table[np.argmin(c, axis=1)][several], atol=2e-4)


@pytest.mark.parametrize("objective", OBJECTIVES[1:], ids=IDS[1:])
def test_the_paper_job_plans_with_every_objective_and_optimal_is_best_per_point(paper, objective):
    from dataclasses import replace
    job = replace(paper, objective=objective)
    plan = plan_job(job, "optimal", step=0.05)
    assert plan.objective == objective.name
    mine = cost(objective, job.machine, plan.xy, plan.rho)
    kappa_plan = plan_job(paper, "optimal", step=0.05)
    # at the same points (the time laws differ where the joints' bounds do): kappa's optimum there
    kappa_rho = kin.inverse(job.machine.geometry, plan.xy,
                            redundancy.path_optimum(job.machine, plan.xy, paper.objective))
    theirs = cost(objective, job.machine, plan.xy, kappa_rho)
    assert np.all(mine <= theirs * (1 + 1e-9))
    if objective.name == "manipulability":        # w pulls towards the parallel singularity margin
        assert plan.manipulability.min() > kappa_plan.manipulability.max()
        parallel, _ = kin.singularity_distances(job.machine.geometry, plan.xy, plan.rho)
        assert np.all(parallel < job.machine.motion.singularity_margin * 1.001)
    glob = plan_job(job, "global", step=0.05)
    assert cost(objective, job.machine, glob.xy, glob.rho).max() >= mine.max() * (1 - 1e-9)
