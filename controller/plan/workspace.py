"""The workspace in the table frame: where the tool can work, and how well, with and without the table.

The map answers "where on the table can a part go": for every point r of the table
frame, whether the tool reaches it with the table held at home, and the best kappa and
the best w = sqrt(det(J J^T)) over the table's travel (joint limits and singularity
margin included).

It is exact on its lattice and fast because kappa, w and admissibility depend on the
tool's position in the fixed frame only, C_F = t0 + (alpha + rho1) u_t + beta n_t with
(alpha, beta) the coordinates of r along and across the table's axis. On a lattice
aligned with the table's axis with the same step as the table's positions, moving the
table by one step moves every point by one cell: the fixed-frame field is evaluated once,
and the best over the travel is a running minimum along the axis (van Herk / Gil-Werman,
three passes whatever the travel's length).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orthoglide.config.machine import Machine
from orthoglide.model import kinematics as kin
from orthoglide.plan.objective import admissible
from orthoglide.plan.redundancy import admissible_cost

COLUMNS_PER_CHUNK = 128          # columns of the lattice evaluated together (memory, not speed)


@dataclass(frozen=True)
class WorkspaceMap:
    """Values on the lattice r = along[i] u_t + across[j] n_t of the table frame; +inf / 0 where unreachable."""

    step: float
    along: np.ndarray            # (I,) m, coordinate along the table's axis u_t
    across: np.ndarray           # (J,) m, coordinate along n_t (u_t turned by +90 degrees)
    axis: np.ndarray             # u_t
    kappa_home: np.ndarray       # (I, J) kappa of the sliders alone with the table at home
    kappa_best: np.ndarray       # (I, J) least kappa over the table's travel
    w_best: np.ndarray           # (I, J) largest w over the table's travel (0 where unreachable)

    @property
    def normal(self) -> np.ndarray:
        return np.array([-self.axis[1], self.axis[0]])

    def points(self, rows=slice(None), columns=slice(None)) -> np.ndarray:
        """Table-frame positions (i, j, 2) of lattice nodes."""
        return (self.along[rows][:, None, None] * self.axis + self.across[columns][None, :, None] * self.normal)

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest lattice indices (i, j) of table-frame points, and whether they fall on the lattice."""
        xy = np.asarray(xy, dtype=float)
        i = np.rint((xy @ self.axis - self.along[0]) / self.step).astype(int)
        j = np.rint((xy @ self.normal - self.across[0]) / self.step).astype(int)
        inside = (i >= 0) & (i < len(self.along)) & (j >= 0) & (j < len(self.across))
        return np.clip(i, 0, len(self.along) - 1), np.clip(j, 0, len(self.across) - 1), inside

    def reachable(self, xy: np.ndarray) -> np.ndarray:
        """Whether the nearest lattice node of each point is reachable with the table moving."""
        i, j, inside = self.cell_of(xy)
        return inside & np.isfinite(self.kappa_best[i, j])

    def area(self, values: np.ndarray) -> float:
        """m^2 of the lattice where `values` is finite (kappa maps) or positive (w)."""
        return float(np.count_nonzero(np.isfinite(values) & (values > 0)) * self.step ** 2)


def table_positions(machine: Machine, step: float) -> np.ndarray:
    """The table's soft limits sampled every `step` from the lower one (the map's table positions)."""
    table = machine.joints[0]
    return table.soft_min + step * np.arange(int(np.floor((table.soft_max - table.soft_min) / step + 1e-9)) + 1)


def workspace_map(machine: Machine, step: float = 0.001) -> WorkspaceMap:
    """The map of `machine` on a lattice of `step` metres; see the module's docstring."""
    geometry = machine.geometry
    u, n = geometry.table_axis, np.array([-geometry.table_axis[1], geometry.table_axis[0]])
    table = machine.joints[0]
    window = len(table_positions(machine, step)) - 1
    # the fixed-frame box the sliders' links can reach, in (a, beta) about t0
    low, high = _reach_box(machine)
    corners = np.array([[x, y] for x in (low[0], high[0]) for y in (low[1], high[1])]) - geometry.table_origin
    a_low, a_high = (corners @ u).min(), (corners @ u).max()
    b_low, b_high = (corners @ n).min(), (corners @ n).max()
    first = int(np.floor((a_low - table.soft_min) / step))
    a = table.soft_min + step * np.arange(first, int(np.ceil((a_high - table.soft_min) / step)) + 1)
    across = step * np.arange(int(np.floor(b_low / step)), int(np.ceil(b_high / step)) + 1)
    along = step * np.arange(first - window, first + len(a))          # alpha = a - rho1
    home = machine.home[0] if machine.home is not None else 0.5 * (table.soft_min + table.soft_max)

    kappa_best = np.empty((len(along), len(across)))
    w_best = np.empty((len(along), len(across)))
    kappa_home = np.full((len(along), len(across)), np.inf)
    at_home = (along + home >= a[0] - step) & (along + home <= a[-1] + step)    # rows the box can hold at home
    for start in range(0, len(across), COLUMNS_PER_CHUNK):
        columns = slice(start, start + COLUMNS_PER_CHUNK)
        beta = across[columns]
        # the tool at C_F = t0 + a u + beta n, written as r_c with the table at its minimum
        xy = (a - table.soft_min)[:, None, None] * u + beta[None, :, None] * n
        rho = kin.inverse(geometry, xy, np.full(xy.shape[:-1], table.soft_min))
        k, w, parallel, serial = kin.pose_indices(geometry, xy, rho)
        ok = admissible(machine, rho, parallel, serial) & np.isfinite(k)
        kappa_best[:, columns] = trailing_minimum(np.where(ok, k, np.inf), window)
        w_best[:, columns] = np.maximum(-trailing_minimum(np.where(ok, -w, np.inf), window), 0.0)
        r = along[at_home, None, None] * u + beta[None, :, None] * n
        kappa_home[at_home, columns], _ = admissible_cost(machine, r, np.full(r.shape[:-1], home), with_table=False)
    return WorkspaceMap(step, along, across, u, kappa_home, kappa_best, w_best)


def _reach_box(machine: Machine) -> tuple[np.ndarray, np.ndarray]:
    """A fixed-frame box holding every point within both links' length of their sliders' travel."""
    geometry = machine.geometry
    boxes = []
    for joint, origin, axis, length in ((machine.joints[1], geometry.slider_a_origin, geometry.slider_a_axis,
                                         geometry.link_a),
                                        (machine.joints[2], geometry.slider_b_origin, geometry.slider_b_axis,
                                         geometry.link_b)):
        ends = np.array([origin + joint.min * axis, origin + joint.max * axis])
        boxes.append((ends.min(axis=0) - length, ends.max(axis=0) + length))
    return np.maximum(boxes[0][0], boxes[1][0]), np.minimum(boxes[0][1], boxes[1][1])


def trailing_minimum(values: np.ndarray, window: int) -> np.ndarray:
    """out[i] = min(values[i - window .. i]) along axis 0 (missing rows are +inf), for i < len + window.

    van Herk / Gil-Werman: prefix and suffix minima in blocks of window + 1 rows, then
    one minimum of two per output row.
    """
    size = window + 1
    count, rest = values.shape[0], values.shape[1:]
    total = count + 2 * window
    blocks = -(-total // size)
    padded = np.full((blocks * size,) + rest, np.inf)
    padded[window:window + count] = values
    shaped = padded.reshape((blocks, size) + rest)
    prefix = np.minimum.accumulate(shaped, axis=1).reshape(padded.shape)
    suffix = np.minimum.accumulate(shaped[:, ::-1], axis=1)[:, ::-1].reshape(padded.shape)
    out_rows = count + window
    return np.minimum(suffix[:out_rows], prefix[window:window + out_rows])
