"""A child process that must not outlive the process that started it (Linux: PR_SET_PDEATHSIG)."""

from __future__ import annotations

import ctypes
import logging
import os
import multiprocessing
import signal
import threading

logger = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1


def die_with(parent: int, signum: int = signal.SIGTERM) -> None:
    """Ask the kernel for `signum` when the parent dies; sent at once if it is already gone."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0)
    except (OSError, AttributeError):
        logger.warning("this process cannot ask to be told of its parent's death")
    if os.getppid() != parent:
        os.kill(os.getpid(), signum)


def fork_is_safe() -> bool:
    """Whether a forked child may run this process's Python: fork exists, and no other thread
    runs here (one could hold a lock the child would inherit held)."""
    return threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods()


def forked_worker(parent: int) -> None:
    """What a forked worker child does first: die with `parent`, and leave Ctrl-C to it."""
    die_with(parent, signal.SIGKILL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
