#!/usr/bin/env python3
"""Benchmark the cycle clock against naive loops; the same as `orthoglide bench scheduler`."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller.scheduler_bench import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
