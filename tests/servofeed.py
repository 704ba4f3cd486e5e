"""A setpoint feed that holds a whole array of targets: the servo loop's input without a producer."""

import numpy as np

from orthoglide.servo.feed import SETPOINT, SetpointFeed
from orthoglide.servo.shared import Ring


def whole_feed(targets) -> SetpointFeed:
    targets = np.asarray(targets)
    ring = Ring(SETPOINT, len(targets))
    rows = np.zeros(len(targets), SETPOINT)
    rows["targets"] = targets
    ring.write(rows)
    return SetpointFeed(ring, len(targets))


def stop_here(row) -> np.ndarray:
    """The 'stop' of a test: hold the row's targets one cycle."""
    return row["targets"][None].copy()
