"""What the optimising strategies minimise at each pose: the job's `objective` as a cost.

Every cost is >= 1 or so, smaller is better, and +inf where the pose is not admissible
(out of reach, outside the soft limits, or closer than `singularity_margin` to a singularity),
so that the per-point search and the dynamic programming of `global` take any of them:

* `kappa`: the condition number of J.
* `manipulability`: 1 / w with w = sqrt(det(J J^T)) (Yoshikawa's index). With J mapping
  joint rates to tool velocity, w grows towards the parallel singularity, so its optimum
  usually sits on the singularity margin: see the README.
* `weighted`: kappa + limits * L + singularities * S, where
  L = mean over the joints of range^2 / (4 (rho - min)(max - rho)) - 1 (0 at mid-travel,
  +inf at a limit: the joint-limit index of Zghal et al.) and
  S = (1/parallel + 1/serial) / 2 - 1 (0 for perpendicular links along their sliders).
"""

from __future__ import annotations

import numpy as np

from orthoglide.config.job import Objective
from orthoglide.config.machine import Machine
from orthoglide.model import kinematics as kin

KAPPA = Objective("kappa")


def cost(objective: Objective, machine: Machine, xy: np.ndarray, rho: np.ndarray,
         *, with_table: bool = True) -> np.ndarray:
    """The objective's cost of poses (xy, rho) (..., 2), (..., 3); +inf where not admissible."""
    indices = kin.pose_indices(machine.geometry, xy, rho, with_table=with_table,
                               manipulability=objective.name == "manipulability")
    return cost_of_indices(objective, machine, rho, *indices)


def closed_cost(objective: Objective, machine: Machine, xy: np.ndarray, rho1: np.ndarray,
                *, with_table: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(`cost`, rho) of the poses with the table at rho1 and the sliders closed by inverse
    kinematics: the same numbers in one pass (`kin.closed_pose_indices`)."""
    rho, *indices = kin.closed_pose_indices(machine.geometry, xy, rho1, with_table=with_table,
                                            manipulability=objective.name == "manipulability")
    return cost_of_indices(objective, machine, rho, *indices), rho


def cost_of_indices(objective: Objective, machine: Machine, rho: np.ndarray, k: np.ndarray, w, parallel: np.ndarray,
                    serial: np.ndarray) -> np.ndarray:
    """The objective's cost from a pose's joints and indices (`kin.pose_indices`); +inf where not admissible."""
    ok = admissible(machine, rho, parallel, serial) & np.isfinite(k)
    if objective.name == "kappa":
        value = k
    elif objective.name == "manipulability":
        with np.errstate(divide="ignore"):
            value = 1.0 / w
    elif objective.name == "weighted":
        value = k + objective.limits * limit_closeness(machine, rho) \
            + objective.singularities * ((1.0 / parallel + 1.0 / serial) / 2 - 1.0)
    else:
        raise ValueError(f"unknown objective '{objective.name}'")
    return np.where(ok, value, np.inf)


def admissible(machine: Machine, rho: np.ndarray, parallel: np.ndarray, serial: np.ndarray) -> np.ndarray:
    """Every joint within its soft limits (NaN, out of reach, is not) and both singularity measures above the margin."""
    margin = machine.motion.singularity_margin
    inside = np.all((rho >= machine.soft_lower) & (rho <= machine.soft_upper), axis=-1)
    return inside & (parallel >= margin) & (serial >= margin)


def limit_closeness(machine: Machine, rho: np.ndarray) -> np.ndarray:
    """mean_j range_j^2 / (4 (rho_j - min_j)(max_j - rho_j)) - 1 over the soft limits: 0 in the middle, +inf on one."""
    low, high = machine.soft_lower, machine.soft_upper
    span = high - low
    with np.errstate(divide="ignore", invalid="ignore"):
        each = span * span / (4.0 * (rho - low) * (high - rho))
    return np.where(np.all(np.isfinite(each) & (each > 0), axis=-1), np.mean(each, axis=-1) - 1.0, np.inf)


def value_name(objective: Objective) -> str:
    """What `cost` measures, for reports."""
    return {"kappa": "kappa", "manipulability": "1/w", "weighted": "weighted cost"}[objective.name]
