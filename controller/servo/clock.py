"""The cyclic clock of the CSP bus loop: absolute deadlines, lateness, missed cycles.

The CANopen CSP loop sends one SYNC and one setpoint per drive every cycle; setpoint i was
planned for time ``epoch + i * period``. This module owns the one thing that loop needs from
time: a grid of absolute deadlines on CLOCK_MONOTONIC (``time.monotonic_ns`` on Linux) that
never drifts, the index of the grid cycle being released (so setpoint i stays on cycle i even
after a stall), and a record of how late each release was. It also owns `realtime_setup`,
which asks the kernel for SCHED_FIFO and locked memory, because the clock is only as good as
the scheduling of the thread that runs it.

How a cycle is released (`CycleClock.wait_next`): the clock sleeps to ``deadline - busy_tail``
(``time.sleep`` may wake tens to hundreds of microseconds late, more under load) and then
busy-waits the tail on the clock itself, so the usual sleep overshoot is absorbed by the tail.
The tail is spun, not slept: it costs the core (`CycleStats.spin_us`, about 110 us of a
1 ms cycle on this project's 2-core machine with the 150 us tail, 165 us with 200 us for
the same lateness in eight runs of `tools/bench_run.py`; a kernel that wakes sleepers
within a few tens of microseconds, PREEMPT_RT, takes a shorter one: ``busy_tail_s``,
the machine file's ``servo.busy_tail``). How late a sleep wakes depends most on what the
core does while it sleeps: a core that halts (a C-state; in a virtual machine, a virtual
CPU the host takes back) wakes late and with cold caches; `core_kept_awake` keeps the
servo's core out of every idle state but polling, and the tail on such a core is
`AWAKE_BUSY_TAIL_S`. A tail that
follows the overshoot (up when a sleep reaches it, down otherwise) was tried: it spun
about 98 us instead, and the 99.9th percentile of lateness doubled; so did a timer
slack of 1 ns (prctl PR_SET_TIMERSLACK) against the default. So was working in the tail
instead of spinning it (the loop reading the drives' frames, or all of its feedback
checks, before the release when enough of the tail is left): the servo process's CPU
fell from 0.35 to 0.24-0.32 of a core, but after a sleep that work takes 80-240 us at
p50-p99 (cold caches) against a tail of which 164 us is left at p50, and the loop's p99
lateness went from a few us to 50-96 us.

Lateness and the missed-cycle policy, stated once here for the loop and the benchmark:

* The clock waits for cycle ``expected = previous index + 1``. Lateness is ``now -
  deadline(expected)`` at release: how late the loop came for the cycle it was waiting for
  (the caller's work overrunning counts, as does the thread not being scheduled).
* A release is *late* if its lateness exceeds ``late_threshold`` (default 10 % of a period).
* If lateness is one period or more, the next deadline had also passed: those
  ``floor(lateness / period)`` deadlines are *missed*. They are skipped, never released
  late in a burst: `wait_next` returns immediately with the index of the grid cycle ``now``
  falls in (``expected + floor(lateness / period)``), whose own deadline passed less than
  one period ago. Setpoints for skipped indices are never sent; the grid is unchanged.

Per-cycle code (`wait_next`, `mark`) writes into arrays sized up front and creates no
containers; `stats` and everything else run before or after the loop.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import resource
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
PERCENTILES = (50.0, 90.0, 99.0, 99.9)
BUSY_TAIL_S = 150e-6          # the default busy tail (see the module's docstring)
AWAKE_BUSY_TAIL_S = 100e-6    # the busy tail on a core that `core_kept_awake` keeps out of halting
#: A core's PM QoS resume latency: the longest an idle state it enters may take to leave
RESUME_LATENCY = "/sys/devices/system/cpu/cpu{core}/power/pm_qos_resume_latency_us"
NO_IDLE_LATENCY = "n/a"       # written there: no idle state that takes any time to leave (polling only)

# mlockall(2) flags for Linux on x86, arm and riscv (alpha, powerpc and sparc differ).
MCL_CURRENT = 1
MCL_FUTURE = 2


@dataclass(frozen=True)
class CycleStats:
    """Timing of a run of released cycles; lateness in microseconds.

    ``cycles`` counts releases, ``late`` the releases later than the late threshold,
    ``missed`` the deadlines skipped because a release came one period or more late.
    The percentiles are over the lateness samples kept (the last ``capacity`` releases);
    ``max_us`` is over every release.
    """

    cycles: int
    late: int
    missed: int
    p50_us: float
    p90_us: float
    p99_us: float
    p99_9_us: float
    max_us: float
    spin_us: float = float("nan")    # the busy tail actually spun, per release (the clock's CPU beyond sleeping)


class CycleClock:
    """A grid of absolute deadlines ``epoch + i * period`` and the record of each release.

    Use::

        clock = CycleClock(0.001, capacity=n_cycles)
        clock.start()
        while running:
            i = clock.wait_next()      # index on the grid; may jump after a stall
            send(setpoints[i])         # cycle work

    ``capacity`` is the number of lateness samples kept (a ring: after ``capacity`` releases
    the oldest are overwritten); counts and the maximum cover every release. ``clock_ns`` and
    ``sleep`` are the time sources, replaceable for tests; the defaults are
    ``time.monotonic_ns`` (CLOCK_MONOTONIC) and ``time.sleep``.
    """

    def __init__(self, period_s: float, capacity: int, busy_tail_s: float = BUSY_TAIL_S,
                 late_threshold_s: float | None = None, *,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep):
        period_ns = round(period_s * NS_PER_S)
        if period_ns <= 0:
            raise ValueError(f"period must be > 0 s, got {period_s!r}")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1 sample, got {capacity!r}")
        tail_ns = round(busy_tail_s * NS_PER_S)
        if not 0 <= tail_ns <= period_ns:
            raise ValueError(f"busy tail must be within 0..{period_s:g} s (one period), "
                             f"got {busy_tail_s!r}")
        if late_threshold_s is None:
            late_threshold_s = 0.1 * period_s
        late_ns = round(late_threshold_s * NS_PER_S)
        if not 0 <= late_ns < period_ns:
            raise ValueError(f"late threshold must be within 0..{period_s:g} s, "
                             f"got {late_threshold_s!r}")
        self.period_ns = period_ns
        self.busy_tail_ns = tail_ns
        self.late_threshold_ns = late_ns
        self.capacity = int(capacity)
        self._clock_ns = clock_ns
        self._sleep = sleep
        self._lateness = np.zeros(self.capacity, dtype=np.int64)
        self._reset(0)
        self._started = False

    def _reset(self, epoch_ns: int) -> None:
        self._epoch_ns = epoch_ns
        self._index = -1
        self._cycles = 0
        self._late = 0
        self._missed = 0
        self._skipped = 0
        self._max_ns = 0
        self._spun_ns = 0

    # -- the loop ---------------------------------------------------------------------------

    def start(self, epoch_ns: int | None = None) -> int:
        """Fix the grid and clear the record; cycle 0 is due at ``epoch_ns``.

        By default ``epoch_ns`` is one period from now, which leaves the caller a whole
        period before the first release. Returns the epoch.
        """
        if epoch_ns is None:
            epoch_ns = self._clock_ns() + self.period_ns
        self._reset(int(epoch_ns))
        self._started = True
        return self._epoch_ns

    def wait_next(self) -> int:
        """Wait for the next deadline, record the release and return its grid index.

        Returns at once if the deadline has passed; skips (and counts as missed) every
        deadline that passed one period or more ago; see the module docstring.
        """
        if not self._started:
            raise RuntimeError("CycleClock.wait_next() before start()")
        clock_ns = self._clock_ns
        deadline = self._epoch_ns + (self._index + 1) * self.period_ns
        now = clock_ns()
        wake = deadline - self.busy_tail_ns
        if now < wake:
            self._sleep((wake - now) / NS_PER_S)
            now = clock_ns()
        spinning = now
        while now < deadline:
            now = clock_ns()
        self._spun_ns += now - spinning
        return self.mark(now)

    def mark(self, now_ns: int) -> int:
        """Record a release of the next cycle at ``now_ns`` without waiting; return its index.

        `wait_next` calls this; a loop that keeps time by other means (the naive baseline
        of the benchmark, a test) calls it directly to be measured on the same grid.
        """
        expected = self._index + 1
        lateness = now_ns - (self._epoch_ns + expected * self.period_ns)
        skipped = lateness // self.period_ns if lateness >= self.period_ns else 0
        self._index = expected + skipped
        self._skipped = skipped
        self._missed += skipped
        if lateness > self.late_threshold_ns:
            self._late += 1
        if lateness > self._max_ns or self._cycles == 0:
            self._max_ns = lateness
        self._lateness[self._cycles % self.capacity] = lateness
        self._cycles += 1
        return self._index

    # -- what the loop can read ------------------------------------------------------------

    @property
    def epoch_ns(self) -> int:
        """The deadline of cycle 0 on CLOCK_MONOTONIC."""
        return self._epoch_ns

    @property
    def cycles(self) -> int:
        """Releases so far (grid cycles minus the skipped ones)."""
        return self._cycles

    @property
    def late(self) -> int:
        """Releases later than the late threshold so far (cheap: for progress displays)."""
        return self._late

    @property
    def missed(self) -> int:
        """Deadlines skipped so far."""
        return self._missed

    @property
    def index(self) -> int:
        """Grid index of the last release (-1 before the first)."""
        return self._index

    @property
    def last_lateness_ns(self) -> int:
        """How late the last release was, against the deadline it was waiting for."""
        return int(self._lateness[(self._cycles - 1) % self.capacity])

    @property
    def skipped(self) -> int:
        """Deadlines skipped just before the last release (0 when it was on time)."""
        return self._skipped

    def deadline_ns(self, index: int) -> int:
        """The absolute deadline of grid cycle ``index``."""
        return self._epoch_ns + index * self.period_ns

    @property
    def lateness_ns(self) -> np.ndarray:
        """The kept lateness samples, oldest first (a copy; not for the cycle path)."""
        n = min(self._cycles, self.capacity)
        if self._cycles <= self.capacity:
            return self._lateness[:n].copy()
        start = self._cycles % self.capacity
        return np.concatenate((self._lateness[start:], self._lateness[:start]))

    def stats(self) -> CycleStats:
        """Counts and lateness percentiles of the run so far."""
        samples = self.lateness_ns
        if samples.size == 0:
            nan = float("nan")
            return CycleStats(0, 0, 0, nan, nan, nan, nan, nan)
        p = np.percentile(samples, PERCENTILES) / 1000.0
        return CycleStats(self._cycles, self._late, self._missed,
                          float(p[0]), float(p[1]), float(p[2]), float(p[3]),
                          self._max_ns / 1000.0, self._spun_ns / self._cycles / 1000.0)


# -- real-time scheduling of the calling thread -----------------------------------------------


@dataclass(frozen=True)
class RealtimeStatus:
    """What `realtime_setup` obtained, and the policy it replaced (for `realtime_restore`)."""

    fifo: bool
    priority: int            # SCHED_FIFO priority obtained, 0 when not
    memory_locked: bool
    previous_policy: int
    previous_priority: int


def _mlockall(flags: int) -> int:
    """mlockall(2) through libc; returns 0 or the errno."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.mlockall(ctypes.c_int(flags)) == 0:
        return 0
    return ctypes.get_errno()


def _munlockall() -> int:
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.munlockall() == 0:
        return 0
    return ctypes.get_errno()


def _in_container() -> bool:
    if Path("/.dockerenv").exists() or Path("/run/.containerenv").exists():
        return True
    try:
        cgroup = Path("/proc/1/cgroup").read_text()
    except OSError:
        return False
    return any(word in cgroup for word in ("docker", "kubepods", "containerd", "lxc", "podman"))


def _fifo_refusal_causes(priority: int) -> str:
    causes = []
    if os.geteuid() != 0:
        causes.append("not running as root (CAP_SYS_NICE)")
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if soft != resource.RLIM_INFINITY and soft < priority:
        causes.append(f"RLIMIT_RTPRIO is {soft} (< {priority}; see ulimit -r, limits.conf)")
    if _in_container():
        causes.append("running in a container (needs --cap-add=SYS_NICE and an RT "
                      "runtime budget, e.g. docker --cpu-rt-runtime)")
    return "; ".join(causes) or "cause unknown"


def realtime_setup(priority: int = 80, memory: bool = True) -> RealtimeStatus:
    """Ask for SCHED_FIFO at ``priority`` for the calling thread and, with ``memory``, lock all
    memory (`lock_memory`).

    Each request that is refused is logged as one warning with its likely causes; nothing
    is retried at a lower setting and nothing is undone here. The returned status says what
    was obtained; `realtime_restore` puts the previous policy back, and says so.
    """
    previous_policy = os.sched_getscheduler(0)
    previous_priority = os.sched_getparam(0).sched_priority
    low, high = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not low <= priority <= high:
        raise ValueError(f"SCHED_FIFO priority must be within {low}..{high}, got {priority}")

    fifo = False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        fifo = True
        log.info("SCHED_FIFO priority %d set for this thread", priority)
    except OSError as error:
        log.warning("SCHED_FIFO priority %d refused (%s): %s; the cycle clock runs under the "
                    "normal scheduler and its lateness will show it", priority,
                    error.strerror, _fifo_refusal_causes(priority))
    locked = lock_memory() if memory else False
    return RealtimeStatus(fifo, priority if fifo else 0, locked, previous_policy, previous_priority)


def lock_memory() -> bool:
    """Lock the process's memory, now and to come (mlockall); whether it could (a refusal is a warning).

    It takes as long as the process's pages take to fault in (a quarter of a second seen in
    the servo process of a loaded machine), and the process's other threads wait for it
    meanwhile: lock before any of them has a deadline (a heartbeat to send)."""
    if not sys.platform.startswith("linux"):
        log.warning("mlockall not attempted: not Linux (%s); page faults may delay cycles",
                    sys.platform)
        return False
    err = _mlockall(MCL_CURRENT | MCL_FUTURE)
    if err == 0:
        log.info("memory locked (mlockall MCL_CURRENT|MCL_FUTURE)")
        return True
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    limit = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft} bytes"
    log.warning("mlockall refused (%s): RLIMIT_MEMLOCK is %s and CAP_IPC_LOCK %s; "
                "page faults may delay cycles", os.strerror(err), limit,
                "may be missing" if os.geteuid() == 0 else "is missing (not root)")
    return False


def unlock_memory() -> None:
    """Undo `lock_memory`, logging it."""
    err = _munlockall()
    if err == 0:
        log.info("memory unlocked (munlockall)")
    else:
        log.warning("munlockall failed (%s); memory stays locked", os.strerror(err))


def realtime_restore(status: RealtimeStatus) -> None:
    """Undo what `realtime_setup` obtained (scheduler policy, memory lock), logging it."""
    if status.fifo:
        os.sched_setscheduler(0, status.previous_policy, os.sched_param(status.previous_priority))
        log.info("scheduler policy %d priority %d restored for this thread",
                 status.previous_policy, status.previous_priority)
    if status.memory_locked:
        unlock_memory()


def servo_core() -> int | None:
    """The core for the cycle loop alone: the last of this process's, where it has more than one."""
    cores = sorted(os.sched_getaffinity(0))
    return cores[-1] if len(cores) > 1 else None


def busy_tail_for(awake: bool, configured: float | None = None) -> float:
    """The busy tail: `configured` if given, else the default for a core kept awake (`core_kept_awake`) or not."""
    if configured is not None:
        return configured
    return AWAKE_BUSY_TAIL_S if awake else BUSY_TAIL_S


@contextmanager
def on_servo_core(keep_awake: bool) -> Iterator[tuple[int | None, bool]]:
    """The calling thread pinned to the servo's core (`servo_core`) for the block, the core kept
    awake if asked, as a run runs the servo process: yields (core or None, kept awake)."""
    core = servo_core()
    if core is None:
        yield None, False
        return
    previous = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {core})
    try:
        if keep_awake:
            with core_kept_awake(core) as awake:
                yield core, awake
        else:
            yield core, False
    finally:
        os.sched_setaffinity(0, previous)


@contextmanager
def core_kept_awake(core: int, path: str | Path | None = None) -> Iterator[bool]:
    """Keep `core` out of every idle state but polling while the block runs; yields whether it could.

    A sleep on a core that halted wakes late (tens of microseconds on this machine, more
    where the host runs others meanwhile) and finds its caches cold: on this project's
    2-core virtual machine, the servo cycle's own work took 76-116 us after a halt and
    46-99 us after polling (means of runs of `tools/bench_cycle.py`). The request is the
    core's PM QoS resume latency (`RESUME_LATENCY`, or `path`): `NO_IDLE_LATENCY`, which
    leaves the core only its polling idle state (the limit cyclictest's
    ``--deepest-idle-state`` puts on the cores it measures); the other cores keep their
    idle states (the whole machine's request, /dev/cpu_dma_latency, made both virtual
    CPUs poll here, and the host then took them away for 4 ms at a time more often). A
    polling core is a busy one to a host: in a virtual machine whose other cores are
    saturated, the host takes it away for milliseconds (the machine file's
    ``servo.keep_core_awake`` is off by default for that). The value the file had is
    written back when the block ends; a process killed meanwhile leaves the core polling
    until the next write. A request refused (not root, a kernel without CPU idle states)
    is one warning and yields False.
    """
    file = Path(path if path is not None else RESUME_LATENCY.format(core=core))
    try:
        previous = file.read_text().strip()
        file.write_text(NO_IDLE_LATENCY)
    except OSError as error:
        log.warning("core %d cannot be kept out of its idle states (%s: %s); its sleeps wake later "
                    "and the cycle clock spins a longer tail", core, file, error.strerror or error)
        yield False
        return
    log.info("core %d kept out of its idle states but polling (%s was %s)", core, file, previous)
    try:
        yield True
    finally:
        try:
            file.write_text(previous)
            log.info("core %d's idle states back (%s)", core, previous)
        except OSError as error:
            log.warning("core %d's idle states not restored (%s: %s): it keeps polling when idle",
                        core, file, error.strerror or error)


__all__ = ["AWAKE_BUSY_TAIL_S", "BUSY_TAIL_S", "CycleClock", "busy_tail_for", "CycleStats", "RealtimeStatus", "core_kept_awake",
           "lock_memory", "on_servo_core", "realtime_setup", "realtime_restore", "servo_core", "unlock_memory"]
