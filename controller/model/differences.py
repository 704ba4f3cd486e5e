"""Finite differences of positions sampled every cycle: the one estimator of the joints' rates.

A drive is sent one position per cycle, so what its velocity, acceleration and jerk
limits must bound are the backward differences of that sequence:
v_k = (p_k - p_{k-1}) / dt, a_k = (v_k - v_{k-1}) / dt, j_k likewise. The plan's
feasibility, the setpoint stage's slow-down and the stream's validation all judge these
same quantities through this module, so they can only disagree about the limits, never
about the estimate.
"""

from __future__ import annotations

import numpy as np

ORDERS = ("velocity", "acceleration", "jerk")
UNITS = ("m/s", "m/s^2", "m/s^3")


def differences(position: np.ndarray, dt: float, order: int) -> np.ndarray:
    """The `order`-th backward differences of (N, axes) positions, divided by dt**order: (N - order, axes)."""
    return np.diff(position, n=order, axis=0) / dt ** order


def peaks(position: np.ndarray, dt: float, orders: int = 3) -> np.ndarray:
    """Peak |difference| per order (1 = velocity ... `orders`) and axis: (orders, axes); 0 where too short."""
    position = np.asarray(position, dtype=float)
    result = np.zeros((orders, position.shape[1]))
    for order in range(1, orders + 1):
        if len(position) > order:
            result[order - 1] = np.abs(differences(position, dt, order)).max(axis=0)
    return result
