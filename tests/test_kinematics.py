"""The kinematics against finite differences, numpy's linear algebra and constructed poses."""

import math

import dataclasses

import numpy as np
import pytest

from orthoglide.model import kinematics as kin


def random_geometry(rng):
    return kin.Geometry(
        link_a=rng.uniform(0.6, 1.5), link_b=rng.uniform(0.6, 1.5),
        slider_a_origin=rng.uniform(-0.5, 0.5, 2), slider_a_axis=kin.unit(rng.uniform(-30, 30)),
        slider_b_origin=rng.uniform(-0.5, 0.5, 2), slider_b_axis=kin.unit(rng.uniform(60, 120)),
        table_origin=rng.uniform(-1, 1, 2), table_axis=kin.unit(rng.uniform(0, 360)),
        working_mode=(int(rng.choice([-1, 1])), int(rng.choice([-1, 1]))),
    )


def random_poses(rng, count=200, margin=0.15):
    """(geometry, r_c, rho) triples of reachable poses clear of both singularities."""
    poses = []
    while len(poses) < count:
        g = random_geometry(rng)
        r_c = rng.uniform(-1.0, 1.0, (1, 2))
        rho1 = rng.uniform(-1.0, 1.0, 1)
        rho = kin.inverse(g, r_c, rho1)
        if not np.all(np.isfinite(rho)):
            continue
        parallel, serial = kin.singularity_distances(g, r_c, rho)
        if parallel[0] > margin and serial[0] > margin:
            poses.append((g, r_c, rho))
    return poses


@pytest.fixture(scope="module")
def poses():
    return random_poses(np.random.default_rng(2))


def test_inverse_satisfies_loop_closure_and_working_mode(poses):
    for g, r_c, rho in poses:
        c = kin.tool_in_fixed_frame(g, r_c, rho[:, 0])[0]
        a = g.slider_a_origin + rho[0, 1] * g.slider_a_axis
        b = g.slider_b_origin + rho[0, 2] * g.slider_b_axis
        assert math.dist(c, a) == pytest.approx(g.link_a, abs=1e-12)
        assert math.dist(c, b) == pytest.approx(g.link_b, abs=1e-12)
        # sigma = +1: the slider block lies further along its axis than C's foot point
        assert np.sign((a - c) @ g.slider_a_axis) == g.working_mode[0]
        assert np.sign((b - c) @ g.slider_b_axis) == g.working_mode[1]


def test_forward_inverts_inverse_to_1e_12(poses):
    for g, r_c, rho in poses:
        assembly = kin.assembly_mode(g, r_c, rho)
        back = kin.forward(g, rho, assembly)
        np.testing.assert_allclose(back, r_c, atol=1e-12, rtol=0)


def test_forward_other_assembly_is_the_mirror_with_the_same_joints(poses):
    for g, r_c, rho in poses[:20]:
        other = kin.forward(g, rho, -kin.assembly_mode(g, r_c, rho))
        assert np.linalg.norm(other - r_c) > 1e-6
        # the mirror across AB meets both sliders at the same positions, with the other det sign
        c = kin.tool_in_fixed_frame(g, other, rho[:, 0])[0]
        a = g.slider_a_origin + rho[0, 1] * g.slider_a_axis
        b = g.slider_b_origin + rho[0, 2] * g.slider_b_axis
        assert math.dist(c, a) == pytest.approx(g.link_a, abs=1e-12)
        assert math.dist(c, b) == pytest.approx(g.link_b, abs=1e-12)
        assert kin.assembly_mode(g, other, rho) == -kin.assembly_mode(g, r_c, rho)


def test_jacobian_matches_finite_differences_of_forward_kinematics(poses):
    eps = 1e-6
    for g, r_c, rho in poses:
        assembly = kin.assembly_mode(g, r_c, rho)
        jac = kin.jacobian(g, r_c, rho)[0]
        for i in range(3):
            step = np.zeros(3)
            step[i] = eps
            numeric = (kin.forward(g, rho + step, assembly) - kin.forward(g, rho - step, assembly))[0] / (2 * eps)
            np.testing.assert_allclose(jac[:, i], numeric, atol=1e-7, rtol=0)


def test_jacobian_matches_finite_differences_of_inverse_kinematics(poses):
    """dIK/d(x, y, rho1) = D; the constraints J D = [I | 0] then fix all six entries of J."""
    eps = 1e-6
    for g, r_c, rho in poses:
        columns = []
        for dx, d1 in (((eps, 0), 0.0), ((0, eps), 0.0), ((0, 0), eps)):
            plus = kin.inverse(g, r_c + np.array(dx), rho[:, 0] + d1)
            minus = kin.inverse(g, r_c - np.array(dx), rho[:, 0] - d1)
            columns.append((plus - minus)[0] / (2 * eps))
        numeric = np.array([[1.0, 0, 0], [0, 1.0, 0]]) @ np.linalg.inv(np.column_stack(columns))
        np.testing.assert_allclose(kin.jacobian(g, r_c, rho)[0], numeric, atol=1e-7, rtol=0)


def test_kappa_matches_numpy_condition_numbers(poses):
    for g, r_c, rho in poses:
        jac = kin.jacobian(g, r_c, rho)[0]
        assert kin.kappa(g, r_c, rho)[0] == pytest.approx(np.linalg.cond(jac), rel=1e-10)
        assert kin.kappa(g, r_c, rho, with_table=False)[0] == pytest.approx(np.linalg.cond(jac[:, 1:]), rel=1e-10)
        assert float(kin.condition_number(jac)) == pytest.approx(np.linalg.cond(jac), rel=1e-10)


def test_manipulability_matches_finite_differences_and_numpy(poses):
    """w = sqrt(det(J J^T)) with J from central differences of forward kinematics, and of J itself."""
    eps = 1e-6
    for g, r_c, rho in poses:
        assembly = kin.assembly_mode(g, r_c, rho)
        numeric = np.column_stack([(kin.forward(g, rho + step, assembly) - kin.forward(g, rho - step, assembly))[0]
                                   / (2 * eps) for step in np.eye(3) * eps])
        w = kin.manipulability(g, r_c, rho)[0]
        assert w == pytest.approx(np.sqrt(np.linalg.det(numeric @ numeric.T)), rel=1e-6)
        jac = kin.jacobian(g, r_c, rho)[0]
        assert w == pytest.approx(np.sqrt(np.linalg.det(jac @ jac.T)), rel=1e-10)
        assert kin.manipulability(g, r_c, rho, with_table=False)[0] == pytest.approx(
            abs(np.linalg.det(jac[:, 1:])), rel=1e-10)
        e_a, e_b = kin.link_vectors(g, r_c, rho)
        sa, sb, ta, tb = e_a[0] @ g.slider_a_axis, e_b[0] @ g.slider_b_axis, e_a[0] @ g.table_axis, e_b[0] @ g.table_axis
        det = e_a[0, 0] * e_b[0, 1] - e_a[0, 1] * e_b[0, 0]
        assert w == pytest.approx(np.sqrt(sa**2 * sb**2 + sa**2 * tb**2 + ta**2 * sb**2) / abs(det), rel=1e-10)


def test_manipulability_grows_without_bound_towards_the_parallel_singularity():
    """J = A_m^-1 B_m: as the links align, det A_m -> 0 and w ~ 1/|det A_m|."""
    g = kin.Geometry(1.0, 1.0, np.zeros(2), kin.unit(0), np.zeros(2), kin.unit(90), np.array([-0.5, -1.0]), kin.unit(45))
    # C = (c, c): e_a = (-sqrt(1 - c^2), c), e_b = (c, -sqrt(1 - c^2)), det A_m = 1 - 2 c^2 -> 0 at c = 1/sqrt(2)
    c = np.array([0.3, 0.6, 0.7, 0.707])
    r_c = np.stack([c, c], axis=1) - g.table_origin                # table at rho1 = 0
    rho = kin.inverse(g, r_c, np.zeros(len(c)))
    parallel, _ = kin.singularity_distances(g, r_c, rho)
    w = kin.manipulability(g, r_c, rho)
    assert np.all(np.diff(parallel) < 0) and np.all(np.diff(w) > 0)
    assert parallel[-1] < 1e-2 and w[-1] > 1e2


def test_least_norm_rate_matches_the_pseudo_inverse(poses):
    rng = np.random.default_rng(5)
    for g, r_c, rho in poses:
        tangent = kin.unit(rng.uniform(0, 360))
        expected = (np.linalg.pinv(kin.jacobian(g, r_c, rho)[0]) @ tangent)[0]
        got = kin.least_norm_table_rate(g, r_c[0].tolist(), float(rho[0, 0]), tangent.tolist())
        assert got == pytest.approx(expected, rel=1e-9, abs=1e-12)


def test_null_space_of_jacobian_is_the_table_self_motion(poses):
    """Moving the table with the sliders closed by IK keeps C still: J (d rho / d rho1) = 0."""
    eps = 1e-6
    for g, r_c, rho in poses[:50]:
        d = (kin.inverse(g, r_c, rho[:, 0] + eps) - kin.inverse(g, r_c, rho[:, 0] - eps))[0] / (2 * eps)
        np.testing.assert_allclose(kin.jacobian(g, r_c, rho)[0] @ d, 0.0, atol=1e-7)


def _orthoglide():
    return kin.Geometry(1.0, 1.0, np.zeros(2), kin.unit(0), np.zeros(2), kin.unit(90),
                        np.array([-0.5, -1.0]), kin.unit(45), (1, 1))


def test_parallel_singularity_is_flagged_where_the_links_align():
    g = _orthoglide()
    # C on the segment AB between A = (1, 0) and B = (0, 1)? Links of length 1 meet on AB
    # only if |AB| = 2; take A = (1.2, 0), B = (0, 1.6): |AB| = 2, C = midpoint (0.6, 0.8).
    c_fixed = np.array([[0.6, 0.8]])
    rho1 = np.array([0.0])
    r_c = c_fixed - g.table_origin
    rho = kin.inverse(g, r_c, rho1)
    np.testing.assert_allclose(rho[0, 1:], [1.2, 1.6], atol=1e-12)
    parallel, serial = kin.singularity_distances(g, r_c, rho)
    assert parallel[0] == pytest.approx(0.0, abs=1e-12)
    assert kin.kappa(g, r_c, rho)[0] > 1e10


def test_serial_singularity_is_flagged_where_a_link_is_perpendicular_to_its_slider():
    g = _orthoglide()
    c_fixed = np.array([[0.5, 1.0]])          # |C_y| = L: link AC perpendicular to the x axis
    r_c = c_fixed - g.table_origin
    rho = kin.inverse(g, r_c, np.array([0.0]))
    _, serial = kin.singularity_distances(g, r_c, rho)
    assert serial[0] == pytest.approx(0.0, abs=1e-7)
    assert kin.kappa(g, r_c, rho, with_table=False)[0] > 1e6


def test_unreachable_points_give_nan_joints():
    g = _orthoglide()
    rho = kin.inverse(g, np.array([[5.0, 5.0]]), np.array([0.0]))
    assert np.isnan(rho[0, 1]) and np.isnan(rho[0, 2])


@pytest.mark.parametrize("mode", [(1, 1), (1, -1), (-1, 1), (-1, -1)])
def test_singularity_distances_are_unsigned_sines_and_cosines_in_every_working_mode(mode):
    """parallel = |sin| of the angle between the links, serial = min |cos| link-slider, whatever the sign of det A_m."""
    g = dataclasses.replace(_orthoglide(), working_mode=mode)
    rng = np.random.default_rng(11)
    r_c = rng.uniform([-0.5, 0.0], [1.5, 2.0], (4000, 2))
    rho = kin.inverse(g, r_c, rng.uniform(-1, 1, 4000))
    ok = np.all(np.isfinite(rho), axis=1)
    r_c, rho = r_c[ok], rho[ok]
    c = kin.tool_in_fixed_frame(g, r_c, rho[:, 0])
    a = g.slider_a_origin + rho[:, 1:2] * g.slider_a_axis
    b = g.slider_b_origin + rho[:, 2:3] * g.slider_b_axis
    e_a, e_b = (c - a) / g.link_a, (c - b) / g.link_b
    cross = e_a[:, 0] * e_b[:, 1] - e_a[:, 1] * e_b[:, 0]
    assert (cross < 0).sum() > 100 and (cross > 0).sum() > 100      # both signs of det A_m occur
    parallel, serial = kin.singularity_distances(g, r_c, rho)
    np.testing.assert_allclose(parallel, np.abs(cross), atol=1e-12)
    np.testing.assert_allclose(serial, np.minimum(np.abs(e_a @ g.slider_a_axis), np.abs(e_b @ g.slider_b_axis)),
                               atol=1e-12)


@pytest.mark.parametrize("with_table", [True, False])
def test_closed_pose_indices_are_inverse_then_pose_indices_in_one_pass(with_table):
    """The planner's one-pass evaluation gives the joints and indices of `inverse` then `pose_indices`,
    broadcast as the grid search broadcasts (points x table positions), unreachable poses NaN."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        g = random_geometry(rng)
        r_c = rng.uniform(-1.5, 1.5, (60, 1, 2))
        rho1 = rng.uniform(-1.0, 1.0, (1, 7))
        rho, k, w, parallel, serial = kin.closed_pose_indices(g, r_c, rho1, with_table=with_table)
        expected_rho = kin.inverse(g, np.broadcast_to(r_c, (60, 7, 2)), np.broadcast_to(rho1, (60, 7)))
        assert rho.shape == (60, 7, 3)
        np.testing.assert_array_equal(rho, expected_rho)
        reachable = np.all(np.isfinite(rho), axis=-1)
        assert 0 < reachable.sum() < reachable.size                  # both kinds of pose are in the sample
        expected = kin.pose_indices(g, np.broadcast_to(r_c, (60, 7, 2))[reachable], rho[reachable],
                                    with_table=with_table)
        amplified = 1e-13 * expected[0]          # rounding grows with kappa towards a singularity
        for got, want in zip((k, w, parallel, serial), expected):
            np.testing.assert_array_less(np.abs(got[reachable] - want), amplified * (1 + np.abs(want)))
        assert not np.any(np.isfinite(k[~reachable]))
