"""The servo loop's inputs without a producer or an operator: a whole array of targets, no commands."""

import numpy as np

from orthoglide.servo.feed import SETPOINT, SetpointFeed
from orthoglide.servo.operate import COMMAND, Operator
from orthoglide.servo.shared import Ring, Slot
from orthoglide.stream.rate import Rate


def whole_feed(targets) -> SetpointFeed:
    targets = np.asarray(targets)
    ring = Ring(SETPOINT, len(targets))
    rows = np.zeros(len(targets), SETPOINT)
    rows["targets"] = targets
    ring.write(rows)
    return SetpointFeed(ring, len(targets))


def idle_operator() -> Operator:
    """An operator nobody commands: the rate stays 1."""
    return Operator(Rate(np.array([0.0, 1.0]), 1.0), Slot(COMMAND))


def stop_here(targets, velocity, acceleration) -> np.ndarray:
    """The 'stop' of a test: hold the targets one cycle."""
    return np.asarray(targets)[None].copy()
