"""The controlled stop: every axis to rest together, within its limits, from the state last sent.

It is a stop in joint space, not a feed hold: it leaves the path. It exists for the
moment a job must end early (Ctrl-C, SIGTERM) with the drives still healthy.
"""

from __future__ import annotations

import logging

import numpy as np
from ruckig import ControlInterface, Synchronization

from orthoglide.config.machine import Machine
from orthoglide.stream.setpoints import Follower

log = logging.getLogger(__name__)

HOLD_CYCLES = 20              # cycles the final position is held before the drives are disabled


def held(counts: np.ndarray) -> np.ndarray:
    """Targets followed by their last row `HOLD_CYCLES` more times: the drives settle before they are disabled."""
    return np.concatenate([counts, np.repeat(counts[-1:], HOLD_CYCLES, axis=0)])


def controlled_stop(machine: Machine, position, velocity, acceleration) -> np.ndarray:
    """Positions at every cycle of a synchronised stop to zero velocity and acceleration.

    Ruckig's velocity interface brings all three axes to rest at the same instant
    within their acceleration and jerk limits; the first row is the first cycle after
    the given state. Ruckig ignores position limits, so the ramp is clamped to the
    joints' travel (as a drive's software limit would): no setpoint outside it is sent.
    """
    follower = Follower(machine)
    inp = follower.input
    inp.control_interface = ControlInterface.Velocity
    inp.synchronization = Synchronization.Time
    zeros = [0.0, 0.0, 0.0]
    trajectory = follower.move((list(map(float, position)), list(map(float, velocity)),
                                list(map(float, acceleration))), (zeros, zeros, zeros), None)
    cycles = max(1, int(np.ceil(trajectory.duration / machine.motion.cycle_time - 1e-9)))
    times = np.minimum(machine.motion.cycle_time * np.arange(1, cycles + 1), trajectory.duration)
    p, v, a = (np.empty((cycles, 3)) for _ in range(3))
    follower.sample(trajectory, times, p, v, a)
    clamped = np.clip(p, machine.lower, machine.upper)
    if np.any(clamped != p):
        log.warning("the stop ramp reaches a joint limit and is held there")
    return clamped
