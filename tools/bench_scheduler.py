#!/usr/bin/env python3
"""Benchmark the cycle clock against naive loops; the same as `orthoglide bench scheduler`."""

import sys

from orthoglide.servo.clock_bench import main

if __name__ == "__main__":
    sys.exit(main())
