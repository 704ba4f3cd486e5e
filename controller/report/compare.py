"""Comparing the redundancy strategies on one job, as the paper does: numbers and figures.

`compare_strategies` plans the job with every strategy and summarises each (max, mean
and 95th-percentile kappa, least w, and whether it is feasible: planned, and every axis
within its velocity and acceleration limits). `write_figures` draws them with
matplotlib, which is an optional dependency (`pip install orthoglide[plot]`), among
them the mechanism at each strategy's first and worst-kappa poses (the paper's Figs. 5-7).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path as FilePath

import numpy as np

from orthoglide.model import kinematics as kin
from orthoglide.config.job import STRATEGIES, Job
from orthoglide.plan.planner import Plan, PlanError, dynamic_problems, plan_job


@dataclass(frozen=True)
class StrategyResult:
    strategy: str
    plan: Plan | None
    problems: tuple[str, ...]

    @property
    def feasible(self) -> bool:
        return self.plan is not None and not self.problems

    def row(self) -> dict:
        k = self.plan.kappa if self.plan is not None else np.array([np.nan])
        w = self.plan.manipulability if self.plan is not None else np.array([np.nan])
        return {"strategy": self.strategy, "max": float(np.max(k)), "mean": float(np.mean(k)),
                "p95": float(np.percentile(k, 95)), "min_w": float(np.min(w)), "feasible": self.feasible}


def compare_strategies(job: Job) -> list[StrategyResult]:
    results = []
    for strategy in STRATEGIES:
        try:
            plan = plan_job(job, strategy)
        except PlanError as exc:
            results.append(StrategyResult(strategy, None, (str(exc),)))
            continue
        results.append(StrategyResult(strategy, plan, tuple(dynamic_problems(plan, job.machine))))
    return results


def write_summary(results: list[StrategyResult], path: str | FilePath) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["strategy", "max", "mean", "p95", "min_w", "feasible"])
        writer.writeheader()
        for result in results:
            row = result.row()
            writer.writerow({**row, **{k: f"{row[k]:.6g}" for k in ("max", "mean", "p95", "min_w")}})


def draw_mechanism(ax, job: Job, path_xy: np.ndarray, xy: np.ndarray, rho: np.ndarray, colour: str, label: str,
                   dashed: bool = False) -> None:
    """The mechanism in the fixed frame with the tool at xy (table frame) and joints rho: slider
    travels and blocks, links, the table's travel and position, and the path carried by the table."""
    machine, geometry = job.machine, job.machine.geometry
    ls = "--" if dashed else "-"
    table = geometry.table_origin + rho[0] * geometry.table_axis
    tool = table + xy
    for joint, origin, axis, position in ((machine.joints[1], geometry.slider_a_origin, geometry.slider_a_axis, rho[1]),
                                          (machine.joints[2], geometry.slider_b_origin, geometry.slider_b_axis, rho[2])):
        ends = np.array([origin + joint.min * axis, origin + joint.max * axis])
        ax.plot(ends[:, 0], ends[:, 1], color="0.6", lw=4, solid_capstyle="butt", zorder=0)
        block = origin + position * axis
        ax.plot(*block, "s", color=colour, ms=8)
        ax.plot([block[0], tool[0]], [block[1], tool[1]], color=colour, ls=ls, lw=2)
    travel = np.array([geometry.table_origin + machine.joints[0].min * geometry.table_axis,
                       geometry.table_origin + machine.joints[0].max * geometry.table_axis])
    ax.plot(travel[:, 0], travel[:, 1], color="0.8", lw=6, solid_capstyle="butt", zorder=0)
    ax.plot(*table, "D", color=colour, ms=7)
    on_table = path_xy + table
    ax.plot(on_table[:, 0], on_table[:, 1], color=colour, ls=ls, lw=0.8)
    ax.plot(*tool, "o", color=colour, ms=5, label=label)


def write_figures(job: Job, results: list[StrategyResult], out: str | FilePath) -> list[FilePath]:
    """Draw the paper's figures into `out`; returns the files written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = FilePath(out)
    style = {"global": dict(ls="--", lw=2)}       # global often lies on optimal: draw it dashed
    planned = [r for r in results if r.plan is not None]
    geometry = job.machine.geometry
    files = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files.append(out / name)

    fig, (on_table, fixed_frame) = plt.subplots(1, 2, figsize=(11, 5))
    xy = planned[0].plan.xy if planned else np.zeros((1, 2))
    on_table.plot(xy[:, 0], xy[:, 1], "k-")
    on_table.plot(xy[0, 0], xy[0, 1], "ko")
    on_table.set(title="path on the table (table frame)", xlabel="x [m]", ylabel="y [m]", aspect="equal")
    for r in planned:
        c = kin.tool_in_fixed_frame(geometry, r.plan.xy, r.plan.rho[:, 0])
        fixed_frame.plot(c[:, 0], c[:, 1], label=r.strategy, **style.get(r.strategy, {}))
    if planned:                                  # the links at the start pose
        rho, start = planned[0].plan.rho[0], planned[0].plan.xy[:1]
        a_point = geometry.slider_a_origin + rho[1] * geometry.slider_a_axis
        b_point = geometry.slider_b_origin + rho[2] * geometry.slider_b_axis
        c = kin.tool_in_fixed_frame(geometry, start, rho[:1])[0]
        fixed_frame.plot([a_point[0], c[0], b_point[0]], [a_point[1], c[1], b_point[1]], "k-", lw=2,
                         label=f"links at t = 0 ({planned[0].strategy})")
    fixed_frame.axhline(0, color="0.7", lw=0.8)
    fixed_frame.axvline(0, color="0.7", lw=0.8)
    fixed_frame.set(title="tool point in the fixed frame", xlabel="x [m]", ylabel="y [m]", aspect="equal")
    fixed_frame.legend(fontsize=8)
    save(fig, "paths.png")

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for axis, (ax, name) in enumerate(zip(axes, ("rho1 table", "rho2 slider A", "rho3 slider B"))):
        for r in planned:
            ax.plot(r.plan.t, r.plan.rho[:, axis], label=r.strategy, **style.get(r.strategy, {}))
        joint = job.machine.joints[axis]
        ax.axhline(joint.min, color="r", ls=":", lw=0.8)
        ax.axhline(joint.max, color="r", ls=":", lw=0.8)
        ax.set_ylabel(f"{name} [m]")
    axes[0].legend(fontsize=8, ncol=4)
    axes[-1].set_xlabel("t [s]")
    save(fig, "joints.png")

    fig, axes = plt.subplots(len(planned), 1, figsize=(9, 2.2 * len(planned) + 0.5), sharex=True, squeeze=False)
    for ax, r in zip(axes[:, 0], planned):
        ax.plot(r.plan.t, r.plan.kappa)
        ax.set_ylabel("kappa")
        ax.set_title(f"{r.strategy}: max {r.plan.kappa.max():.4g}, mean {r.plan.kappa.mean():.4g}", fontsize=9)
    axes[-1, 0].set_xlabel("t [s]")
    save(fig, "kappa_per_strategy.png")

    fig, axes = plt.subplots(1, max(len(planned), 1), figsize=(4.2 * max(len(planned), 1), 4.6), squeeze=False)
    for ax, r in zip(axes[0], planned):
        worst = r.plan.worst
        draw_mechanism(ax, job, r.plan.xy, r.plan.xy[0], r.plan.rho[0], "k", f"t = 0 (kappa {r.plan.kappa[0]:.3g})")
        draw_mechanism(ax, job, r.plan.xy, r.plan.xy[worst], r.plan.rho[worst], "tab:red",
                       f"worst, t = {r.plan.t[worst]:.2f} s (kappa {r.plan.kappa[worst]:.3g})", dashed=True)
        ax.set(title=r.strategy, xlabel="x [m]", ylabel="y [m]", aspect="equal")
        ax.legend(fontsize=7, loc="upper right")
    save(fig, "poses.png")

    fig, ax = plt.subplots(figsize=(9, 4))
    for r in planned:
        ax.semilogy(r.plan.t, r.plan.kappa, label=r.strategy, **style.get(r.strategy, {}))
    ax.set(xlabel="t [s]", ylabel="kappa (log)", title="condition number of J along the job")
    ax.legend(fontsize=8)
    save(fig, "kappa.png")
    return files
