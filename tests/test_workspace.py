"""The workspace map against point-by-point inverse kinematics, and the `workspace` command."""

import numpy as np
import pytest

from orthoglide.config.machine import load_machine
from orthoglide.plan import redundancy
from orthoglide.plan.workspace import table_positions, trailing_minimum, workspace_map

from conftest import machine_text


def test_trailing_minimum_is_the_minimum_over_the_window():
    values = np.random.default_rng(0).uniform(size=(53, 4))
    for window in (0, 1, 6, 52, 70):
        got = trailing_minimum(values, window)
        expected = np.array([values[max(0, i - window):i + 1].min(axis=0) for i in range(53 + window)])
        np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("table_line", [None, "table:    {origin: [0.1, -0.3], direction_deg: -20.0}"])
def test_the_map_matches_inverse_kinematics_point_by_point(tmp_path, table_line):
    text = machine_text(**({"table:    {origin": table_line} if table_line else {}))
    (tmp_path / "m.yaml").write_text(text)
    machine = load_machine(tmp_path / "m.yaml")
    step = 0.01
    wmap = workspace_map(machine, step)
    rng = np.random.default_rng(5)
    reach = np.argwhere(np.isfinite(wmap.kappa_best))
    home = np.argwhere(np.isfinite(wmap.kappa_home))
    picks = np.concatenate([reach[rng.choice(len(reach), 150)], home[rng.choice(len(home), 50)],
                            np.stack([rng.integers(0, len(wmap.along), 100), rng.integers(0, len(wmap.across), 100)], 1)])
    i, j = picks[:, 0], picks[:, 1]
    xy = wmap.points()[i, j]
    rho1 = table_positions(machine, step)
    k, rho = redundancy.admissible_cost(machine, xy[:, None, :], rho1[None, :])
    w = np.where(np.isfinite(k), redundancy.kin.manipulability(machine.geometry, xy[:, None, :], rho), 0.0)
    np.testing.assert_allclose(wmap.kappa_best[i, j], k.min(axis=1), rtol=1e-9)
    np.testing.assert_allclose(wmap.w_best[i, j], w.max(axis=1), rtol=1e-9)
    assert np.isfinite(wmap.kappa_best[i, j]).sum() >= 150 and np.isinf(wmap.kappa_best[i, j]).sum() >= 10
    at_home, _ = redundancy.admissible_cost(machine, xy, np.full(len(xy), machine.home[0]), with_table=False)
    np.testing.assert_allclose(wmap.kappa_home[i, j], at_home, rtol=1e-9)
    # and against the continuous per-point optimum: the lattice of table positions is 1 cm here
    best = redundancy.per_point_optimum(machine, xy)
    exact, _ = redundancy.admissible_cost(machine, xy, np.nan_to_num(best))
    reachable = np.isfinite(exact)
    assert np.all(exact[reachable] <= wmap.kappa_best[i, j][reachable] * (1 + 1e-12))
    both = reachable & np.isfinite(wmap.kappa_best[i, j])
    # second order in the lattice offset (at most 5 mm at this 1 cm step): a few per mille at the median
    assert np.median(wmap.kappa_best[i, j][both] / exact[both]) < 1.002
    # the table adds reach: everything reachable at home is reachable with the table moving
    assert np.all(np.isfinite(wmap.kappa_best[np.isfinite(wmap.kappa_home)]))
    assert wmap.area(wmap.kappa_best) > 1.5 * wmap.area(wmap.kappa_home)


def test_workspace_command_prints_areas_and_draws_the_map(tmp_path, capsys):
    from orthoglide.cli.main import main
    assert main(["workspace", "--step", "0.01", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "table at home" in out and "table moving" in out
    assert (tmp_path / "workspace.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
