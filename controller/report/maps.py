"""Figures of the workspace map, with a job's path (and a placement's) drawn on it.

Drawn with matplotlib, the optional `plot` extra; the map's lattice is aligned with the
table's axis, so each panel is an image turned by the axis's angle in the table frame.
"""

from __future__ import annotations

import math
from pathlib import Path as FilePath

import numpy as np

from orthoglide.plan.workspace import WorkspaceMap

KAPPA_CEILING = 10.0         # colour scale: kappa beyond this is drawn as this


def _panel(ax, wmap: WorkspaceMap, values: np.ndarray, title: str, cmap: str, vmin: float, vmax: float):
    from matplotlib.transforms import Affine2D

    angle = math.degrees(math.atan2(wmap.axis[1], wmap.axis[0]))
    half = wmap.step / 2
    extent = (wmap.along[0] - half, wmap.along[-1] + half, wmap.across[0] - half, wmap.across[-1] + half)
    import matplotlib

    shown = np.ma.masked_invalid(np.where(np.isfinite(values) & (values > 0), values, np.nan))
    colours = matplotlib.colormaps[cmap].with_extremes(bad="white")
    image = ax.imshow(shown.T, origin="lower", extent=extent, cmap=colours, vmin=vmin, vmax=vmax,
                      interpolation="nearest", transform=Affine2D().rotate_deg(angle) + ax.transData)
    corners = np.array([[extent[0], extent[2]], [extent[1], extent[2]], [extent[1], extent[3]], [extent[0], extent[3]]])
    xy = corners @ np.array([wmap.axis, [-wmap.axis[1], wmap.axis[0]]])
    ax.set(xlim=(xy[:, 0].min(), xy[:, 0].max()), ylim=(xy[:, 1].min(), xy[:, 1].max()),
           aspect="equal", title=title, xlabel="x [m] (table frame)", ylabel="y [m]")
    return image


def draw_workspace(wmap: WorkspaceMap, out: str | FilePath, paths: dict[str, np.ndarray] | None = None,
                   title: str = "") -> FilePath:
    """Three panels: kappa with the table at home, best kappa and best w over its travel; paths on each."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17, 6))
    panels = ((wmap.kappa_home, f"table at home: kappa ({wmap.area(wmap.kappa_home):.2f} m^2)", "viridis_r", 1, KAPPA_CEILING),
              (wmap.kappa_best, f"table moving: best kappa ({wmap.area(wmap.kappa_best):.2f} m^2)", "viridis_r", 1,
               KAPPA_CEILING),
              (wmap.w_best, "table moving: best w = sqrt(det J J^T)", "magma", 0, float(np.percentile(
                  wmap.w_best[wmap.w_best > 0], 99)) if np.any(wmap.w_best > 0) else 1))
    for ax, (values, label, cmap, vmin, vmax) in zip(axes, panels):
        image = _panel(ax, wmap, values, label, cmap, vmin, vmax)
        fig.colorbar(image, ax=ax, shrink=0.8)
        for (name, xy), style in zip((paths or {}).items(), ("w-", "r--", "c:")):
            ax.plot(xy[:, 0], xy[:, 1], style, lw=1.5, label=name)
        if paths:
            ax.legend(fontsize=8, loc="upper right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = FilePath(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
