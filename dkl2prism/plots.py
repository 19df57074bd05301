"""Plots of a run: p̌ over X and the Q^yes/Q^no/Q^? map (2D; slices through the other coordinates in
higher dimensions), with region outlines and optional simulated trajectories."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dkl2prism.strategy import StrategyTables

QCOLORS = {"yes": "#2e7d32", "no": "#c62828", "maybe": "#f9a825"}


def _mpl() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def slice_cells(tables: StrategyTables, at: np.ndarray | None) -> np.ndarray:
    """Cells whose box contains the slice point in every coordinate beyond the first two."""
    P = tables.partition
    if P.dim <= 2:
        return np.arange(P.n_cells)
    at = 0.5 * (P.state_space.lower + P.state_space.upper) if at is None else at
    rest = slice(2, None)
    return np.flatnonzero(np.all((P.lower[:, rest] <= at[rest]) & (P.upper[:, rest] > at[rest]), axis=1) |
                          np.all((P.lower[:, rest] <= at[rest]) & (P.upper[:, rest] >= at[rest])
                                 & np.isclose(P.upper[:, rest], P.state_space.upper[rest]), axis=1))


def _draw(ax: Any, tables: StrategyTables, cells: np.ndarray, colors: Any, regions: dict[str, Any]) -> None:
    from matplotlib.collections import PolyCollection

    P = tables.partition
    lo, hi = P.lower[cells][:, :2], P.upper[cells][:, :2]
    polys = np.stack([lo, np.stack([hi[:, 0], lo[:, 1]], 1), hi, np.stack([lo[:, 0], hi[:, 1]], 1)], axis=1)
    ax.add_collection(PolyCollection(list(polys), facecolors=colors, edgecolors="none"))
    for name, boxes in regions.items():
        for b in boxes:
            ax.add_patch(_rect(b.lower[:2], b.upper[:2]))
            ax.text(0.5 * (b.lower[0] + b.upper[0]), 0.5 * (b.lower[1] + b.upper[1]), name, ha="center",
                    va="center", fontsize=9, weight="bold")
    X = P.state_space
    ax.set_xlim(X.lower[0], X.upper[0])
    ax.set_ylim(X.lower[1], X.upper[1])
    ax.set_xlabel("x1")
    ax.set_ylabel("x2")


def _rect(lo: np.ndarray, hi: np.ndarray) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle(tuple(lo), hi[0] - lo[0], hi[1] - lo[1], fill=False, edgecolor="black", linewidth=1.2)


def plot_run(task: Any, tables: StrategyTables, out: Path, trajectories: list[np.ndarray] | None = None,
             at: np.ndarray | None = None) -> list[str]:
    """Write p_lower.png and q_map.png into ``out``; returns the file names."""
    from dkl2prism.io.atomic import atomic_path

    plt = _mpl()
    cmap = plt.get_cmap("viridis")
    p_lo, p_hi = tables.cell_bounds()
    thr = task.synthesis.threshold
    cells = slice_cells(tables, at)
    where = "" if tables.partition.dim <= 2 else " (slice through the centre of the other coordinates)"
    files = []

    fig, ax = plt.subplots(figsize=(7, 6) if tables.partition.dim != 3 else (10, 3.5))
    _draw(ax, tables, cells, cmap(np.nan_to_num(p_lo[cells])), task.regions)
    for tr in trajectories or []:
        ax.plot(tr[:, 0], tr[:, 1], color="white", linewidth=0.8, alpha=0.8)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, 1))
    fig.colorbar(sm, ax=ax, label="lower bound p̌ of P(φ)")
    ax.set_title(f"{task.name}: p̌ ({task.model.kind}){where}", fontsize=10)
    with atomic_path(out / "p_lower.png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    files.append("p_lower.png")

    cls = np.where(p_lo >= thr, 0, np.where(p_hi < thr, 1, 2))[cells]
    colors = np.array([QCOLORS["yes"], QCOLORS["no"], QCOLORS["maybe"]])[cls]
    fig, ax = plt.subplots(figsize=(7, 6) if tables.partition.dim != 3 else (10, 3.5))
    _draw(ax, tables, cells, colors, task.regions)
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(color=QCOLORS["yes"], label=f"Q^yes (p̌ ≥ {thr})"),
                       Patch(color=QCOLORS["no"], label=f"Q^no (p̂ < {thr})"),
                       Patch(color=QCOLORS["maybe"], label="Q^? (undecided)")],
              loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8)
    ax.set_title(f"{task.name}: Q^yes / Q^no / Q^?{where}", fontsize=10)
    with atomic_path(out / "q_map.png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    files.append("q_map.png")
    return files


CAUSE_COLORS = ("#6a1b9a", "#1565c0", "#00838f", "#ef6c00", "#8d6e63", "#ad1457", "#9e9e9e")


def plot_causes(task: Any, tables: StrategyTables, explanation: Any, out: Path, at: np.ndarray | None = None) -> str:
    """Write explain.png into ``out``: the undecided cells coloured by their first cause (dkl2prism/explain.py),
    decided cells white; returns the file name."""
    from matplotlib.patches import Patch

    from dkl2prism.explain import CAUSES, DESCRIPTION
    from dkl2prism.io.atomic import atomic_path

    plt = _mpl()
    cells = slice_cells(tables, at)
    palette = np.array([*CAUSE_COLORS, "#ffffff"])
    first = explanation.first[cells]
    colors = palette[np.where(first < 0, len(CAUSE_COLORS), first)]
    where = "" if tables.partition.dim <= 2 else " (slice through the centre of the other coordinates)"
    fig, ax = plt.subplots(figsize=(7, 6) if tables.partition.dim != 3 else (10, 3.5))
    _draw(ax, tables, cells, colors, task.regions)
    ax.legend(handles=[Patch(color=CAUSE_COLORS[i], label=DESCRIPTION[c]) for i, c in enumerate(CAUSES)],
              loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8, title="first cause (undecided cells)")
    ax.set_title(f"{task.name}: why cells are undecided{where}", fontsize=10)
    with atomic_path(out / "explain.png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    return "explain.png"
