#!/usr/bin/env python3
"""Search table axes (direction and origin) for the paper circle: how the default was chosen.

For each candidate axis it computes the per-point optimum of kappa along the circle
(the `optimal` strategy) and the fixed table's worst kappa from the same start pose,
and prints the best candidates. The paper gives neither the table's direction nor
its origin; the default machine takes the best one found here.
Usage: tools/search_table_axis.py [--step-deg 15] [--origin-step 0.25]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from orthoglide.model import kinematics as kin
from orthoglide.plan import redundancy
from orthoglide.data import DEFAULT_MACHINE, shipped
from orthoglide.config.machine import load_machine


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--step-deg", type=float, default=15.0)
    parser.add_argument("--origin-step", type=float, default=0.25)
    parser.add_argument("--show", type=int, default=8)
    args = parser.parse_args(argv)
    machine = load_machine(shipped(DEFAULT_MACHINE))
    angle = np.linspace(0, 2 * np.pi, 241)
    circle = np.column_stack([0.1 + 0.4 * np.cos(angle), 0.55 + 0.4 * np.sin(angle)])
    origins = np.arange(-1.0, 1.0 + 1e-9, args.origin_step)
    rows = []
    for direction in np.arange(0.0, 360.0, args.step_deg):
        for ox in origins:
            for oy in origins:
                geometry = dataclasses.replace(machine.geometry, table_axis=kin.unit(direction),
                                               table_origin=np.array([ox, oy]))
                candidate = dataclasses.replace(machine, geometry=geometry)
                table = redundancy.per_point_optimum(candidate, circle)
                if np.any(np.isnan(table)):
                    continue
                k, _ = redundancy.admissible_cost(candidate, circle, table)
                fixed, _ = redundancy.admissible_cost(candidate, circle, np.full(len(circle), table[0]),
                                                       with_table=False)
                rows.append((k.max(), fixed.max(), direction, ox, oy))
    rows.sort()
    print(f"{len(rows)} candidate axes reach the whole circle; best per-point optimum first")
    print(f"{'optimal max kappa':>18} {'fixed max kappa':>16} {'direction':>10} {'origin':>14}")
    for k, fixed, direction, ox, oy in rows[:args.show]:
        print(f"{k:18.4f} {fixed:16.2f} {direction:10.0f} {f'({ox:.2f}, {oy:.2f})':>14}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
