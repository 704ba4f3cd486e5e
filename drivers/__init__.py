"""The drive layer: CiA 402 servo drives in Cyclic Synchronous Position mode over CANopen.

`cia402` holds the standard's numbers, `eds` reads vendors' EDS files tolerantly, `pdo`
the one PDO layout everything frames and decodes with, `frames` the bytes on the wire,
`scaling` metres to counts, `busload` the cyclic frames' share of the bus, `drive` the controller side's
bring-up and bring-down, `feedback` what the loop reads back each cycle, and `sim_drive`
simulated drives that are nodes on a bus like real ones. Nothing here knows the planner
or the machine file: callers pass plain parameters.
"""

from orthoglide.data import DRIVE_EDS, shipped

#: The EDS of the drive the controller expects, which the simulated drive also serves.
EDS_PATH = shipped(DRIVE_EDS)
