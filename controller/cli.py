"""The `orthoglide` command: a thin shell over the controller's Python API.

Every user mistake (a bad file, an unreachable path, a refused job) ends as one line
`error: ...` on stderr and exit status 2; only the CLI prints.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

from .config import ConfigError
from .job import STRATEGIES, load_job
from .planner import PlanError, plan_job, write_csv

EXIT_USAGE = 2


class UserError(Exception):
    """A refusal to report as one line, exit status 2."""


def _job(args):
    return load_job(args.job)


def cmd_plan(args) -> int:
    job = _job(args)
    try:
        plan = plan_job(job, args.strategy)
    except PlanError as exc:
        raise UserError(f"{args.job}: {exc}") from None
    if args.out:
        write_csv(plan, args.out)
    worst = plan.worst
    touched = plan.limits_touched(job.machine)
    print(f"{args.job}: {plan.strategy}, {len(plan.t)} points over {plan.t[-1]:.3f} s, "
          f"path {job.path.length:.4f} m")
    print(f"kappa: max {plan.kappa[worst]:.4f} at t = {plan.t[worst]:.3f} s, mean {plan.kappa.mean():.4f}")
    print(f"table travel used: {plan.rho[:, 0].min():.4f} .. {plan.rho[:, 0].max():.4f} m")
    print(f"limits touched: {', '.join(touched) if touched else 'none'}"
          + (f" ({int(plan.on_limit.sum())} points on a limit)" if plan.on_limit.any() else ""))
    for note in plan.notes:
        print(f"note: {note}")
    if args.out:
        print(f"wrote {args.out}")
    return 0


def cmd_compare(args) -> int:
    from .compare import compare_strategies, write_figures, write_summary

    job = _job(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = compare_strategies(job)
    write_summary(results, out / "summary.csv")
    print(f"{'strategy':<11} {'max':>9} {'mean':>9} {'p95':>9}  feasible")
    for result in results:
        row = result.row()
        print(f"{row['strategy']:<11} {row['max']:9.4f} {row['mean']:9.4f} {row['p95']:9.4f}  "
              f"{'yes' if row['feasible'] else 'no'}")
        for problem in result.problems:
            print(f"  {problem}")
    try:
        files = write_figures(job, results, out)
    except ImportError:
        raise UserError("compare draws its figures with matplotlib: pip install 'orthoglide[plot]'") from None
    print(f"wrote {out / 'summary.csv'} and {len(files)} figures in {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="orthoglide", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log what the controller does")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    plan = commands.add_parser("plan", help="plan a job's poses and write them as CSV")
    plan.add_argument("job")
    plan.add_argument("--strategy", choices=STRATEGIES, help="override the job's strategy")
    plan.add_argument("--out", help="CSV file: t,x,y,rho1,rho2,rho3,kappa")
    plan.set_defaults(run=cmd_plan)

    compare = commands.add_parser("compare", help="run every strategy on a job; write figures and summary.csv")
    compare.add_argument("job")
    compare.add_argument("--out", required=True, help="directory for the figures and summary.csv")
    compare.set_defaults(run=cmd_compare)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    np.seterr(all="ignore")
    try:
        return args.run(args)
    except (ConfigError, UserError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
