#!/usr/bin/env python3
"""Mutation testing of the safety-critical code: plant one small bug at a time, see if a test fails.

Not part of CI (it runs the chosen tests once per mutant: minutes to an hour); run it
before each release and keep the README's table of its figures current. For every
target below it parses the module, and for every node of the named functions where an
operator applies it writes the module back with that one change, runs the target's
tests (`pytest -x`, stopping at the first failure), and puts the original back. A
mutant is killed when the tests fail or time out, and survives when they pass: each
survivor is a bug no test would catch, or an equivalent change (the README explains
those that are).

Operators: a comparison's boundary (< and <=, > and >=) and its sense (== and !=,
in and not in); and / or; any / all (np.any(x) and x.any()); + and -; a whole-number constant 0 <-> 1 and
n -> n + 1; `not x` -> `x`; a `raise` -> `pass` (a refusal that no longer refuses); an
`if` whose test is forced False (a check that no longer runs); np.clip(x, ...) -> x.

Run it on a quiet machine: the servo loop's tests are timing-sensitive, and a test that
fails from load counts its mutant as killed.
Usage: tools/mutate.py [--list] [--target NAME ...] [--timeout S]
"""

from __future__ import annotations

import argparse
import ast
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Target:
    """A module, the functions in it to mutate (Class.method or function; empty: all), and the tests that guard it."""

    name: str
    file: str
    functions: tuple[str, ...]
    tests: tuple[str, ...]


TARGETS = (
    Target("loop checks", "controller/servo/loop.py", ("ServoLoop.run", "ServoLoop._run", "status_problem"),
           ("tests/test_servo_checks.py", "tests/test_run.py", "tests/test_run_real_drives.py")),
    Target("validation", "controller/stream/validate.py", ("encode", "validate"),
           ("tests/test_setpoints.py", "tests/test_validation.py", "tests/test_joint_limits.py")),
    Target("stream follow", "controller/stream/setpoints.py", ("follow", "_keep_in_travel", "needed_time_scale"),
           ("tests/test_setpoints.py", "tests/test_validation.py", "tests/test_joint_limits.py")),
    Target("controlled stop", "controller/stream/stop.py", ("controlled_stop",),
           ("tests/test_setpoints.py", "tests/test_validation.py")),
    Target("CiA 402 tables", "drivers/cia402.py", ("command_of", "state_of", "interpolation_period", "period_of"),
           ("tests/test_drivers_cia402.py", "tests/test_drivers_sim_drive.py")),
    Target("CiA 402 walk", "drivers/drive.py", ("Cia402Drive._walk", "Cia402Drive.enable", "Cia402Drive.disable",
                                                "DriveGroup.enable", "DriveGroup.bring_down"),
           ("tests/test_drivers_drive.py", "tests/test_drivers_real_drives.py")),
    Target("machine file", "controller/config/machine.py", (),
           ("tests/test_bad_files.py", "tests/test_hostile_inputs.py", "tests/test_jobs.py")),
    Target("kinematics", "controller/model/kinematics.py", (),
           ("tests/test_kinematics.py", "tests/test_planner.py")),
)

SWAP_COMPARE = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt,
                ast.Eq: ast.NotEq, ast.NotEq: ast.Eq, ast.In: ast.NotIn, ast.NotIn: ast.In,
                ast.Is: ast.IsNot, ast.IsNot: ast.Is}


@dataclass(frozen=True)
class Mutant:
    target: Target
    index: int            # the index-th mutation site of the target, in walk order
    line: int
    what: str


def _functions(tree: ast.Module, names: tuple[str, ...]) -> list[ast.AST]:
    """The function nodes named `names`, as function or Class.method (the whole module when empty)."""
    if not names:
        return [tree]
    found = {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            found[node.name] = node
        elif isinstance(node, ast.ClassDef):
            found.update({f"{node.name}.{item.name}": item for item in node.body if isinstance(item, ast.FunctionDef)})
    missing = [name for name in names if name not in found]
    if missing:
        raise SystemExit(f"mutate: {', '.join(missing)} not found")
    return [found[name] for name in names]


def _sites(node: ast.AST):
    """(node, description, apply) for every mutation of `node`; apply(node) changes it in place."""
    if isinstance(node, ast.Compare):
        for k, op in enumerate(node.ops):
            if type(op) in SWAP_COMPARE:
                new = SWAP_COMPARE[type(op)]

                def apply(n, k=k, new=new):
                    n.ops[k] = new()
                yield f"{type(op).__name__} -> {new.__name__}", apply
    elif isinstance(node, ast.BoolOp):
        other = ast.Or if isinstance(node.op, ast.And) else ast.And

        def apply(n, other=other):
            n.op = other()
        yield f"{type(node.op).__name__} -> {other.__name__}", apply
    elif isinstance(node, ast.Attribute) and node.attr in ("any", "all"):      # np.any(x) and x.any()
        other = "all" if node.attr == "any" else "any"

        def apply(n, other=other):
            n.attr = other
        yield f"{node.attr} -> {other}", apply
    elif isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Add, ast.Sub)):
        other = ast.Sub if isinstance(node.op, ast.Add) else ast.Add

        def apply(n, other=other):
            n.op = other()
        yield f"{type(node.op).__name__} -> {other.__name__}", apply
    elif isinstance(node, ast.Constant) and type(node.value) is int:
        new = {0: 1, 1: 0}.get(node.value, node.value + 1)

        def apply(n, new=new):
            n.value = new
        yield f"{node.value} -> {new}", apply
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
        yield "not x -> x", None          # replaced by its operand: see _replace
    elif isinstance(node, ast.If):
        def apply(n):
            n.test = ast.Constant(False)
        yield "if -> if False", apply
    elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "clip" \
            and isinstance(node.func.value, ast.Name) and node.func.value.id == "np":
        yield "np.clip(x, ...) -> x", None


def _walk(roots: list[ast.AST]):
    for root in roots:
        yield from ast.walk(root)


def mutants(target: Target) -> list[Mutant]:
    tree = ast.parse((ROOT / target.file).read_text())
    found = []
    for node in _walk(_functions(tree, target.functions)):
        for what, _ in _sites(node):
            found.append(Mutant(target, len(found), getattr(node, "lineno", 0), what))
        if isinstance(node, ast.Raise):
            found.append(Mutant(target, len(found), node.lineno, "raise -> pass"))
    return found


class _Mutator(ast.NodeTransformer):
    """Applies the index-th mutation site (the same walk order as `mutants`)."""

    def __init__(self, index: int, roots: list[ast.AST]):
        self.wanted = None
        count = 0
        for node in _walk(roots):
            for what, apply in _sites(node):
                if count == index:
                    self.wanted = (node, what, apply)
                count += 1
            if isinstance(node, ast.Raise):
                if count == index:
                    self.wanted = (node, "raise -> pass", None)
                count += 1

    def generic_visit(self, node):
        node = super().generic_visit(node)
        if self.wanted is not None and node is self.wanted[0]:
            _, what, apply = self.wanted
            if what == "not x -> x":
                return node.operand
            if what == "np.clip(x, ...) -> x":
                return node.args[0]
            if what == "raise -> pass":
                return ast.copy_location(ast.Pass(), node)
            apply(node)
        return node


def mutated_source(mutant: Mutant) -> str:
    tree = ast.parse((ROOT / mutant.target.file).read_text())
    roots = _functions(tree, mutant.target.functions)
    mutator = _Mutator(mutant.index, roots)
    tree = ast.fix_missing_locations(mutator.visit(tree))
    return ast.unparse(tree)


def run_tests(target: Target, timeout: float) -> tuple[bool, float]:
    """(passed, seconds) of the target's tests; a timeout counts as a failure."""
    tests = [t for t in target.tests if (ROOT / t).exists()]
    start = time.monotonic()
    try:
        result = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                                cwd=ROOT, capture_output=True, timeout=timeout,
                                env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})
    except subprocess.TimeoutExpired:
        return False, time.monotonic() - start
    return result.returncode == 0, time.monotonic() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--list", action="store_true", help="list the mutants and run nothing")
    parser.add_argument("--target", action="append", help="only these targets (by name), e.g. --target 'loop checks'")
    parser.add_argument("--timeout", type=float, default=None, help="s per test run (default 3 x the clean run)")
    args = parser.parse_args(argv)
    targets = [t for t in TARGETS if not args.target or t.name in args.target]
    if not targets:
        parser.error(f"no target named {args.target}; targets: {', '.join(t.name for t in TARGETS)}")
    if subprocess.run(["git", "diff", "--quiet", "--", *[t.file for t in targets]], cwd=ROOT).returncode:
        parser.error("the target files have uncommitted changes: commit or stash them first")
    totals = []
    for target in targets:
        found = mutants(target)
        if args.list:
            for m in found:
                print(f"{target.file}:{m.line}: {m.what}")
            continue
        passed, clean = run_tests(target, 3600)
        if not passed:                   # timing-sensitive tests on a busy machine: once more
            passed, clean = run_tests(target, 3600)
        if not passed:
            print(f"{target.name}: its tests fail without any mutation; skipped (fix them, or run on a quiet "
                  f"machine)", file=sys.stderr, flush=True)
            continue
        timeout = args.timeout or max(60.0, 3 * clean)
        path = ROOT / target.file
        original = path.read_text()
        survivors = []
        try:
            for m in found:
                path.write_text(mutated_source(m))
                survived, _ = run_tests(target, timeout)
                path.write_text(original)
                if survived:
                    survivors.append(m)
                    print(f"  survived  {target.file}:{m.line}: {m.what}", flush=True)
        finally:
            path.write_text(original)
        killed = len(found) - len(survivors)
        totals.append((target.name, len(found), killed))
        print(f"{target.name}: {killed} of {len(found)} killed ({100 * killed / max(1, len(found)):.1f} %)", flush=True)
    if totals:
        found = sum(t[1] for t in totals)
        killed = sum(t[2] for t in totals)
        print(f"all targets: {killed} of {found} killed ({100 * killed / max(1, found):.1f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
