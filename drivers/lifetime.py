"""A child process that must not outlive the process that started it (Linux: PR_SET_PDEATHSIG)."""

from __future__ import annotations

import ctypes
import logging
import os
import signal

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
