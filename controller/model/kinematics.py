"""Kinematics of the table-assisted 2PRR Orthoglide: the one place that knows the geometry.

Frames and joints (the project's contract, see the README):
  u(theta) = (cos theta, sin theta); rho = (rho1 table, rho2 slider A, rho3 slider B).
  A = a0 + rho2 u_a,  B = b0 + rho3 u_b,  table origin T = t0 + rho1 u_t (translation only).
  The task point C is given in the table frame as r_c; in the fixed frame C_F = T + r_c.
  Loop closure: |C_F - A| = L_a, |C_F - B| = L_b.

Inverse kinematics (working mode sigma): rho2 = u_a.(C_F - a0) + sigma_a sqrt(L_a^2 - d_a^2)
with d_a the distance of C_F from slider A's axis; likewise rho3.

Differentiating |C_F - A|^2 = L_a^2 with e_a = (C_F - A)/L_a:
  e_a . r_c' = -(e_a . u_t) rho1' + (e_a . u_a) rho2'
  e_b . r_c' = -(e_b . u_t) rho1' + (e_b . u_b) rho3'
so A_m r_c' = B_m rho' with A_m = [e_a; e_b] and
  B_m = [[-e_a.u_t, e_a.u_a, 0], [-e_b.u_t, 0, e_b.u_b]],   J = A_m^-1 B_m  (2x3).
Parallel singularity: det A_m = e_a x e_b = 0 (links aligned).
Serial singularity: e_a.u_a = 0 or e_b.u_b = 0 (a link perpendicular to its slider).

Every function is vectorised over a leading axis of path points. Forward kinematics
needs the assembly mode (the sign of det A_m), the way LinuxCNC's kinematics take
explicit flags: the two circle intersections share rho and the working mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def unit(direction_deg: float) -> np.ndarray:
    """The unit vector u(theta) of an axis given in degrees."""
    theta = math.radians(direction_deg)
    return np.array([math.cos(theta), math.sin(theta)])


@dataclass(frozen=True)
class Geometry:
    """The fixed dimensions of the machine, in metres and unit vectors."""

    link_a: float
    link_b: float
    slider_a_origin: np.ndarray
    slider_a_axis: np.ndarray
    slider_b_origin: np.ndarray
    slider_b_axis: np.ndarray
    table_origin: np.ndarray
    table_axis: np.ndarray
    working_mode: tuple[int, int] = (1, 1)


def tool_in_fixed_frame(geometry: Geometry, r_c: np.ndarray, rho1: np.ndarray) -> np.ndarray:
    """C_F = t0 + rho1 u_t + r_c for points r_c (N, 2) and table positions rho1 (N,)."""
    return geometry.table_origin + np.asarray(rho1)[..., None] * geometry.table_axis + r_c


def _closed_links(geometry: Geometry, r_c: np.ndarray, rho1: np.ndarray) -> tuple[tuple[np.ndarray, ...], ...]:
    """For each slider, (rho_i, w_x, w_y) with w = C_F - its origin, for C at r_c on the table
    at rho1 (NaN rho_i where out of reach): elementwise on the components, several times
    faster than products of (..., 2) arrays, and what the planner's searches run on."""
    rho1, r_c = np.asarray(rho1, dtype=float), np.asarray(r_c, dtype=float)
    ut, t0 = geometry.table_axis, geometry.table_origin
    cx = float(t0[0]) + rho1 * float(ut[0]) + r_c[..., 0]
    cy = float(t0[1]) + rho1 * float(ut[1]) + r_c[..., 1]
    out = []
    for origin, axis, length, sigma in (
        (geometry.slider_a_origin, geometry.slider_a_axis, geometry.link_a, geometry.working_mode[0]),
        (geometry.slider_b_origin, geometry.slider_b_axis, geometry.link_b, geometry.working_mode[1]),
    ):
        wx, wy = cx - float(origin[0]), cy - float(origin[1])
        ax, ay = float(axis[0]), float(axis[1])
        offset = wy * ax - wx * ay                          # w . (the axis turned by +90 degrees)
        with np.errstate(invalid="ignore"):
            out.append((wx * ax + wy * ay + sigma * np.sqrt(length * length - offset * offset), wx, wy))
    return tuple(out)


def inverse(geometry: Geometry, r_c: np.ndarray, rho1: np.ndarray) -> np.ndarray:
    """Joint positions (N, 3) for C at r_c in the table frame with the table at rho1."""
    (rho2, _, _), (rho3, _, _) = _closed_links(geometry, r_c, rho1)
    return np.stack([np.broadcast_to(np.asarray(rho1, dtype=float), rho2.shape), rho2, rho3], axis=-1)


def closed_pose_indices(geometry: Geometry, r_c: np.ndarray, rho1: np.ndarray, *, with_table: bool = True,
                        manipulability: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None,
                                                              np.ndarray, np.ndarray]:
    """(rho, kappa, w, parallel, serial) of C at r_c with the table at rho1, the sliders closed
    by inverse kinematics: `inverse` then `pose_indices` in one pass, the link vectors taken
    from the closure itself; what the per-point search evaluates millions of times."""
    (rho2, wax, way), (rho3, wbx, wby) = _closed_links(geometry, r_c, rho1)
    ua, ub, la, lb = geometry.slider_a_axis, geometry.slider_b_axis, geometry.link_a, geometry.link_b
    ea0, ea1 = (wax - rho2 * float(ua[0])) / la, (way - rho2 * float(ua[1])) / la
    eb0, eb1 = (wbx - rho3 * float(ub[0])) / lb, (wby - rho3 * float(ub[1])) / lb
    rho = np.stack([np.broadcast_to(np.asarray(rho1, dtype=float), rho2.shape), rho2, rho3], axis=-1)
    return (rho, *_link_indices(geometry, ea0, ea1, eb0, eb1, with_table, manipulability))


def _slider_points(geometry: Geometry, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = geometry.slider_a_origin + rho[..., 1:2] * geometry.slider_a_axis
    b = geometry.slider_b_origin + rho[..., 2:3] * geometry.slider_b_axis
    return a, b


def forward(geometry: Geometry, rho: np.ndarray, assembly: int | np.ndarray) -> np.ndarray:
    """C in the table frame (N, 2) from joints rho (N, 3); NaN where the links cannot meet.

    `assembly` is the sign of det A_m (= e_a x e_b) of the wanted solution.
    """
    rho = np.asarray(rho, dtype=float)
    a, b = _slider_points(geometry, rho)
    ab = b - a
    d = np.hypot(ab[..., 0], ab[..., 1])
    la, lb = geometry.link_a, geometry.link_b
    along = (la * la - lb * lb + d * d) / (2.0 * d)
    with np.errstate(invalid="ignore"):
        height = np.sqrt(la * la - along * along)
    unit_ab = ab / d[..., None]
    normal = np.stack([-unit_ab[..., 1], unit_ab[..., 0]], axis=-1)
    # With C = A + along*n_ab + h*normal: e_a x e_b = (C-A)x(C-B)/(La Lb) = h d / (La Lb),
    # so the solution with det A_m of sign s has h of sign s.
    h = np.sign(assembly) * height
    c_fixed = a + along[..., None] * unit_ab + h[..., None] * normal
    return c_fixed - geometry.table_origin - rho[..., 0:1] * geometry.table_axis


def link_vectors(geometry: Geometry, r_c: np.ndarray, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors e_a = (C_F - A)/L_a and e_b = (C_F - B)/L_b, each (N, 2)."""
    c_fixed = tool_in_fixed_frame(geometry, r_c, rho[..., 0])
    a, b = _slider_points(geometry, rho)
    return (c_fixed - a) / geometry.link_a, (c_fixed - b) / geometry.link_b


def jacobian(geometry: Geometry, r_c: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """J = A_m^-1 B_m (N, 2, 3): r_c' = J rho'."""
    e_a, e_b = link_vectors(geometry, r_c, rho)
    det = e_a[..., 0] * e_b[..., 1] - e_a[..., 1] * e_b[..., 0]
    ut = geometry.table_axis
    b_m = np.zeros(rho.shape[:-1] + (2, 3))
    b_m[..., 0, 0] = -(e_a @ ut)
    b_m[..., 0, 1] = e_a @ geometry.slider_a_axis
    b_m[..., 1, 0] = -(e_b @ ut)
    b_m[..., 1, 2] = e_b @ geometry.slider_b_axis
    # inverse of [[ea0, ea1], [eb0, eb1]] is [[eb1, -ea1], [-eb0, ea0]] / det
    inv = np.empty(rho.shape[:-1] + (2, 2))
    inv[..., 0, 0] = e_b[..., 1]
    inv[..., 0, 1] = -e_a[..., 1]
    inv[..., 1, 0] = -e_b[..., 0]
    inv[..., 1, 1] = e_a[..., 0]
    inv /= det[..., None, None]
    return inv @ b_m


def condition_number(jac: np.ndarray) -> np.ndarray:
    """sigma_max / sigma_min of 2xn matrices (..., 2, n), from the eigenvalues of J J^T."""
    p = np.einsum("...j,...j->...", jac[..., 0, :], jac[..., 0, :])
    r = np.einsum("...j,...j->...", jac[..., 1, :], jac[..., 1, :])
    q = np.einsum("...j,...j->...", jac[..., 0, :], jac[..., 1, :])
    return _kappa_of_rows(p, q, r)


def _kappa_of_rows(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """kappa from the entries of the 2x2 Gram matrix [[p, q], [q, r]] = M M^T."""
    mean = 0.5 * (p + r)
    half = 0.5 * (p - r)
    spread = np.sqrt(half * half + q * q)          # not np.hypot: many times slower, and no overflow here
    with np.errstate(divide="ignore", invalid="ignore"):
        lam_max = mean + spread
        lam_min = (p * r - q * q) / lam_max
        k = np.sqrt(lam_max / lam_min)
    return np.where(lam_min > 0, k, np.inf)


def conditioning(geometry: Geometry, r_c: np.ndarray, rho: np.ndarray, *,
                 with_table: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kappa, parallel, serial) in one pass: what the planner evaluates millions of times.

    kappa is scale invariant, so it is taken of det(A_m) J = adj(A_m) B_m, which needs
    no division and stays finite up to the parallel singularity.
    See `singularity_distances` for the two closeness measures.
    """
    k, _, parallel, serial = pose_indices(geometry, r_c, rho, with_table=with_table, manipulability=False)
    return k, parallel, serial


def pose_indices(geometry: Geometry, r_c: np.ndarray, rho: np.ndarray, *, with_table: bool = True,
                 manipulability: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
    """(kappa, w, parallel, serial) from one evaluation of the links (w is None unless asked for)."""
    e_a, e_b = link_vectors(geometry, r_c, rho)
    return _link_indices(geometry, e_a[..., 0], e_a[..., 1], e_b[..., 0], e_b[..., 1], with_table, manipulability)


def _link_indices(geometry: Geometry, ea0, ea1, eb0, eb1, with_table: bool,
                  manipulability: bool) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
    """(kappa, w, parallel, serial) from the links' unit vectors, by components.

    kappa is taken of M = det(A_m) J = adj(A_m) B_m (kappa is scale invariant), whose six
    entries need no division and stay finite up to the parallel singularity, from its Gram
    matrix [[p, q], [q, r]] = M M^T (of the sliders' part alone when the table is held).
    """
    ut, ua, ub = geometry.table_axis, geometry.slider_a_axis, geometry.slider_b_axis
    sa = ea0 * float(ua[0]) + ea1 * float(ua[1])
    sb = eb0 * float(ub[0]) + eb1 * float(ub[1])
    m01, m02, m11, m12 = eb1 * sa, -ea1 * sb, -eb0 * sa, ea0 * sb
    p = m01 * m01 + m02 * m02
    r = m11 * m11 + m12 * m12
    q = m01 * m11 + m02 * m12
    if with_table:
        ta = ea0 * float(ut[0]) + ea1 * float(ut[1])
        tb = eb0 * float(ut[0]) + eb1 * float(ut[1])
        m00, m10 = ea1 * tb - eb1 * ta, eb0 * ta - ea0 * tb
        p, r, q = p + m00 * m00, r + m10 * m10, q + m00 * m10
    det = ea0 * eb1 - ea1 * eb0
    w = _manipulability_of(p, q, r, det) if manipulability else None
    return _kappa_of_rows(p, q, r), w, np.abs(det), np.minimum(np.abs(sa), np.abs(sb))


def manipulability(geometry: Geometry, r_c: np.ndarray, rho: np.ndarray, *, with_table: bool = True) -> np.ndarray:
    """Yoshikawa's w = sqrt(det(J J^T)) (of the sliders-only 2x2 part when the table is held still).

    Unlike kappa, w is not scale invariant: with M = det(A_m) J, M M^T = det(A_m)^2 J J^T,
    so det(J J^T) = det(M M^T) / det(A_m)^4 and w = sqrt(p r - q^2) / det(A_m)^2.
    In closed form, w = sqrt(sa^2 sb^2 + sa^2 tb^2 + ta^2 sb^2) / |det A_m| with sa = e_a.u_a,
    sb = e_b.u_b, ta = e_a.u_t, tb = e_b.u_t (sliders only: |sa sb / det A_m|).
    It vanishes at a serial singularity and grows without bound towards a parallel one:
    J maps joint rates to tool velocity, and there the tool moves with the joints still.
    """
    return pose_indices(geometry, r_c, rho, with_table=with_table)[1]


def _manipulability_of(p: np.ndarray, q: np.ndarray, r: np.ndarray, det: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(np.maximum(p * r - q * q, 0.0)) / (det * det)


def kappa(geometry: Geometry, r_c: np.ndarray, rho: np.ndarray, *, with_table: bool = True) -> np.ndarray:
    """Condition number of J, or of its sliders-only 2x2 part when the table is held still."""
    return conditioning(geometry, r_c, rho, with_table=with_table)[0]


def singularity_distances(geometry: Geometry, r_c: np.ndarray, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(parallel, serial) closeness measures in [0, 1]; 0 is singular.

    parallel = |e_a x e_b| (the sine of the angle between the links),
    serial = min(|e_a . u_a|, |e_b . u_b|) (the cosine between each link and its slider).
    """
    return conditioning(geometry, r_c, rho)[1:]


def assembly_mode(geometry: Geometry, r_c: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """The sign of det A_m at each pose: what `forward` needs to find C again."""
    e_a, e_b = link_vectors(geometry, r_c, rho)
    return np.sign(e_a[..., 0] * e_b[..., 1] - e_a[..., 1] * e_b[..., 0]).astype(int)


def joint_assembly_mode(geometry: Geometry, rho: np.ndarray) -> int:
    """The assembly mode of joint positions (N, 3) alone: the one whose tool point gives the
    joints back in the machine's working mode, at most of them (1 on a tie)."""
    rho = np.atleast_2d(rho)
    rho = rho[np.isfinite(rho).all(axis=1)]
    agree = []
    for sign in (1, -1):
        tool = forward(geometry, rho, sign)
        back = inverse(geometry, tool, rho[:, 0])
        agree.append(int(np.count_nonzero(np.abs(back - rho).max(axis=1) < 1e-7)))
    return 1 if agree[0] >= agree[1] else -1


def least_norm_table_rate(geometry: Geometry, r_c, rho1: float, tangent) -> float:
    """d rho1/ds of the least-norm motion rho' = J^+ r_c' for one pose, in plain floats.

    The least-norm integration is sequential, so this is its inner loop: with
    M = det(A_m) J, J^+ = det(A_m) M^T (M M^T)^-1. Tested against numpy's pinv.
    """
    ut, ua, ub = geometry.table_axis, geometry.slider_a_axis, geometry.slider_b_axis
    cx = geometry.table_origin[0] + rho1 * ut[0] + r_c[0]
    cy = geometry.table_origin[1] + rho1 * ut[1] + r_c[1]
    ends = []
    for origin, axis, length, sigma in ((geometry.slider_a_origin, ua, geometry.link_a, geometry.working_mode[0]),
                                        (geometry.slider_b_origin, ub, geometry.link_b, geometry.working_mode[1])):
        wx, wy = cx - origin[0], cy - origin[1]
        offset = -axis[1] * wx + axis[0] * wy
        along = axis[0] * wx + axis[1] * wy + sigma * math.sqrt(length * length - offset * offset)
        ends.append(((cx - origin[0] - along * axis[0]) / length, (cy - origin[1] - along * axis[1]) / length))
    (ea0, ea1), (eb0, eb1) = ends
    ta, tb = ea0 * ut[0] + ea1 * ut[1], eb0 * ut[0] + eb1 * ut[1]
    sa, sb = ea0 * ua[0] + ea1 * ua[1], eb0 * ub[0] + eb1 * ub[1]
    m00, m01, m02 = ea1 * tb - eb1 * ta, eb1 * sa, -ea1 * sb
    m10, m11, m12 = eb0 * ta - ea0 * tb, -eb0 * sa, ea0 * sb
    p = m00 * m00 + m01 * m01 + m02 * m02
    r = m10 * m10 + m11 * m11 + m12 * m12
    q = m00 * m10 + m01 * m11 + m02 * m12
    det = ea0 * eb1 - ea1 * eb0
    gram = p * r - q * q
    y0 = (r * tangent[0] - q * tangent[1]) / gram
    y1 = (p * tangent[1] - q * tangent[0]) / gram
    return det * (m00 * y0 + m10 * y1)
