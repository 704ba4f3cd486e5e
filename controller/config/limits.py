"""Limits on input: the bounds past which a number or a file is refused as absurd.

Each is a sane bound on something a user can write (a file, a feed, a duration, a cycle
time) that would otherwise make the controller hang or ask for unbounded memory. They
live here, in one place, and are checked when the files are read, so that `check` and
`run` refuse the same things; the README ("Limits on input") lists them.
"""

from __future__ import annotations

#: bytes: the largest job, machine or G-code file read (a CAM program of ~100,000 lines)
MAX_FILE_BYTES = 8 * 1024 * 1024

#: s: the longest path, at the job's feeds, before any slow-down by the setpoint stage:
#: a shift. `check` and `run` hold a chunk of the job at a time, whatever its length
MAX_JOB_DURATION = 8 * 3600.0

#: the most cycles of path (its duration / the cycle time) of a command that holds the
#: whole job (`plan`, `setpoints`, `compare`; the clock bench's samples): 33 min at 1 ms.
#: Every stage holds a few values per cycle (about 360 bytes in all), so this bounds the
#: memory they need (0.7 GB); longer jobs are for `check` and `run`
MAX_CYCLES = 2_000_000

#: the most cycles of path of a job for `check` and `run`, slowed down included: 8 h
#: 20 min at 1 ms. They hold a chunk of the stream at a time and rings sized by seconds,
#: so nothing they hold grows with this; it bounds the job's cycle count itself
MAX_STREAM_CYCLES = 30_000_000

#: s: the shortest cycle time; SYNC and three RPDOs alone are over 250 bits, 0.25 ms at
#: 1 Mbit/s, so nothing shorter could carry three drives (the bus load check says more)
MIN_CYCLE_TIME = 250e-6

#: the most times slower than its own feeds a job may be made to run, by the joints' bounds in
#: its time law or by the setpoint stage's whole-job slow-down, before it is refused
MAX_SLOW_DOWN = 8.0

#: the largest magnitude of any number in a file: far beyond any machine, and small
#: enough that sums and products of such numbers stay finite
MAX_MAGNITUDE = 1e12
