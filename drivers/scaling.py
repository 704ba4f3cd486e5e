"""Joint metres <-> drive counts, the one place where the drives' scaling is applied.

counts = round(sign * (position - offset) * counts_per_meter), per axis, vectorised:
every argument broadcasts, so a (N, 3) array of joint positions is scaled with (3,)
arrays of per-drive parameters in one call. Counts are what CiA 402 position objects
(0x607A, 0x6064) carry, so they must fit in int32; a value that does not is refused
here, before a frame is built, rather than wrapped on the wire.
"""

from __future__ import annotations

import numpy as np

INT32: np.iinfo = np.iinfo(np.int32)


class ScalingError(ValueError):
    """A position that no int32 count can carry (or that is not a number)."""


def to_counts(position, counts_per_meter, sign, offset) -> np.ndarray:
    """Joint positions (m) as drive counts (int32); raises ScalingError out of range."""
    exact = np.rint(np.multiply(np.subtract(position, offset), np.multiply(sign, counts_per_meter)))
    bad = ~((exact >= INT32.min) & (exact <= INT32.max))     # NaN counts as bad
    if np.any(bad):
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        value = np.broadcast_to(np.asarray(position, dtype=float), exact.shape)[where]
        at = f" at index {where}" if where else ""
        raise ScalingError(f"position {float(value):g} m{at} is {float(exact[where]):g} counts, "
                           f"outside int32 [{INT32.min}, {INT32.max}]")
    return exact.astype(np.int32)


def to_meters(counts, counts_per_meter, sign, offset) -> np.ndarray:
    """Drive counts as joint positions (m), the inverse of `to_counts`."""
    return np.add(np.divide(counts, np.multiply(sign, counts_per_meter)), offset)
