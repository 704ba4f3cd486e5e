"""orthoglide: a motion controller for a table-assisted 2PRR Orthoglide.

The sub-packages are the pipeline's stages, each importing only those upstream of it:
model (kinematics, paths) -> config (machine, job and G-code files) -> plan (time law,
redundancy) -> stream (setpoints, validation, stop) -> servo (clock, cyclic loop, run
log) -> run (pre-run checks, bring-up, the run) -> report -> cli. `drivers` (CANopen,
CiA 402, simulated drives) imports nothing of the controller; `data` holds the files
the controller ships.
"""

__version__ = "0.1.0"
