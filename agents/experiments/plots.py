"""The comparison's figures, drawn with matplotlib (Agg, imported only when a figure is drawn).

- :func:`joint_space_figure`: the paper's Figs. 2-4, the evolution in joint space, in 3-D
  (``mpl_toolkits.mplot3d``): reference points in red, the stage's path in blue, the axes the
  stage's joints over their ranges (mm, deg), one panel per noise level.
- :func:`index_chart`: one index across agents, one panel per noise level, a marker per point
  count with its 95% confidence interval; failed runs are counted under the agent's name.
- :func:`save_figure`: PNG for screens plus SVG or PDF (vector) for papers.

Figures are :class:`matplotlib.figure.Figure` objects drawn on an Agg canvas directly, never
through ``pyplot``: drawing them does not change the backend or the state of a user's session.
"""

from __future__ import annotations

import math
from pathlib import Path

from vs_gym.validation import check_choice

#: Colours of Figs. 2-4: reference points red, the joint system's path blue (the paper's).
REFERENCE_COLOUR = "red"
PATH_COLOUR = "blue"
#: One colour per point count 2, 3, 4, 5.
POINT_COLOURS = {2: "tab:blue", 3: "tab:orange", 4: "tab:green", 5: "tab:red"}
#: Vector formats :func:`save_figure` writes beside the PNG.
VECTOR_FORMATS = ("svg", "pdf")


def new_figure(width_in: float, height_in: float):
    """A matplotlib Figure on its own Agg canvas (no pyplot, no global backend change)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # Fixed margins rather than a layout engine: constrained layout doubles the drawing time.
    figure = Figure(figsize=(width_in, height_in), dpi=100)
    FigureCanvasAgg(figure)
    return figure


def save_figure(figure, stem, formats=("png", "svg")) -> list[Path]:
    """Write ``figure`` as ``stem.<format>`` for each format (``png``, ``svg``, ``pdf``); the paths.

    The directory is created if needed.
    """
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    for file_format in formats:
        check_choice("formats", file_format, ("png",) + VECTOR_FORMATS)
        path = stem.with_name(stem.name + "." + file_format)
        figure.savefig(path, format=file_format, dpi=100 if file_format == "png" else None)
        paths.append(path)
    return paths


# --- Figs. 2-4: joint space -------------------------------------------------------------
def joint_space_axes(figure, position, title: str, path: dict):
    """Draw one panel of Figs. 2-4 in a 3-D axes of ``figure`` (``position`` as add_subplot's); the axes.

    Parameters
    ----------
    figure : matplotlib.figure.Figure
    position : tuple
        ``(rows, columns, index)`` of :meth:`matplotlib.figure.Figure.add_subplot`.
    title : str
        Panel title.
    path : dict
        ``joints`` and ``references`` ``(T, 3)`` (mm, deg, deg) of every tracking step,
        ``lower`` and ``upper`` (the stage's ranges: the axes' limits), ``joint_names`` and
        ``joint_units``.
    """
    import numpy as np
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the 3d projection)

    axes = figure.add_subplot(*position, projection="3d")
    joints = np.asarray(path["joints"], dtype=float).reshape(-1, 3)
    references = np.asarray(path["references"], dtype=float).reshape(-1, 3)
    axes.plot(joints[:, 0], joints[:, 1], joints[:, 2], color=PATH_COLOUR, linewidth=0.8, label="joint system path")
    axes.scatter(
        references[:, 0],
        references[:, 1],
        references[:, 2],
        color=REFERENCE_COLOUR,
        s=4,
        depthshade=False,
        label="reference points",
    )
    lower, upper = np.asarray(path["lower"], dtype=float), np.asarray(path["upper"], dtype=float)
    names, units = [str(n) for n in path["joint_names"]], [str(u) for u in path["joint_units"]]
    for axis, set_limits, set_label in zip(
        range(3),
        (axes.set_xlim, axes.set_ylim, axes.set_zlim),
        (axes.set_xlabel, axes.set_ylabel, axes.set_zlabel),
        strict=True,
    ):
        set_limits(lower[axis], upper[axis])
        set_label(f"{names[axis]} ({units[axis]})")
    axes.set_title(title, fontsize=9)
    axes.legend(loc="upper left", fontsize=7)
    return axes


def joint_space_figure(panels: list[tuple[str, dict]]):
    """Figs. 2-4: a 3-D panel per (title, path) pair side by side (for example without and with noise).

    Returns
    -------
    matplotlib.figure.Figure
    """
    if not panels:
        raise ValueError("panels must hold at least one (title, path) pair")
    figure = new_figure(5.0 * len(panels), 4.6)
    for index, (title, path) in enumerate(panels, 1):
        joint_space_axes(figure, (1, len(panels), index), title, path)
    figure.subplots_adjust(left=0.02, right=0.95, bottom=0.05, top=0.92, wspace=0.15)
    return figure


# --- index charts ------------------------------------------------------------------------
def index_chart(cells: dict, index_name: str, agents: list[str], points: list[int], noise: list, law="predictive"):
    """Chart of one index across agents: a panel per noise level, a marker per point count.

    Markers are the cell means over completed runs, error bars their 95% confidence intervals
    (Student's t over the seeds; none with one seed). The value axis is logarithmic when the
    values span more than a factor of 30. Under each agent, ``kF`` counts its failed runs in
    that panel. Privileged agents carry their mark (``ORACLE*``).

    Parameters
    ----------
    cells : dict
        :func:`agents.experiments.report.aggregate` of the records.
    index_name : str
        A statistic of :data:`agents.experiments.report.CELL_INDICES`.
    agents, points, noise : list
        What to draw, in order (agent specs, dot counts, noise specs).
    law : str
        The control law of the runs (for the privileged marks).

    Returns
    -------
    matplotlib.figure.Figure
    """
    from agents.experiments.report import ROW_LABELS, display_names, noise_title

    labels = display_names(agents, law=law)
    bounds = [
        bound
        for cell in cells.values()
        if cell.index == index_name and cell.agent in agents and math.isfinite(cell.mean)
        for bound in (
            cell.mean - (cell.ci95 if math.isfinite(cell.ci95) else 0),
            cell.mean + (cell.ci95 if math.isfinite(cell.ci95) else 0),
        )
    ]
    positive = [value for value in bounds if value > 0]
    logarithmic = bool(positive) and max(positive) / min(positive) > 30
    panel_width = max(4.0, 0.6 * len(agents) + 1.2)
    figure = new_figure(panel_width * len(noise), 3.8)
    name = index_name.replace("_", " ") if index_name.startswith("index") else ROW_LABELS.get(index_name, index_name)
    first = None
    for panel, level in enumerate(noise, 1):
        axes = figure.add_subplot(1, len(noise), panel, sharey=first)  # one scale: panels compare
        first = first or axes
        tick_labels = []
        # One errorbar call per point count (and per presence of an interval), not one per
        # marker: the same markers, drawn as a few artists instead of one each.
        series = {p: [] for p in points}
        for i, agent in enumerate(agents):
            failed = 0
            for j, p in enumerate(points):
                cell = cells.get((index_name, agent, p, level))
                if cell is None:
                    continue
                failed += cell.n_failed
                if not math.isfinite(cell.mean):
                    continue
                x = i + 0.6 * ((j + 0.5) / len(points) - 0.5)
                series[p].append((x, cell.mean, cell.ci95 if math.isfinite(cell.ci95) else None))
            tick_labels.append(labels[agent] + (f"\n{failed}F" if failed else ""))
        for p, markers in series.items():
            for with_interval in (False, True):
                chosen = [(x, mean, error) for x, mean, error in markers if (error is not None) == with_interval]
                if not chosen:
                    continue
                xs, means, errors = (list(values) for values in zip(*chosen, strict=True))
                axes.errorbar(
                    xs,
                    means,
                    yerr=[errors, errors] if with_interval else None,
                    fmt="o",
                    markersize=4,
                    capsize=2,
                    color=POINT_COLOURS.get(p, "black"),
                    label=f"{p} pts",
                )
        axes.set_xticks(range(len(agents)), tick_labels, rotation=45, ha="right", fontsize=7)
        if logarithmic:
            axes.set_yscale("log")
        axes.grid(axis="y", color="0.9")
        # y given: the title is not placed automatically, which measures every tick label again
        # (half the drawing time); with the ticks below, the automatic place is this one.
        axes.set_title(f"{name}, {noise_title(level)}" + (" (log scale)" if logarithmic else ""), fontsize=9, y=1.0)
        axes.set_ylabel(name)
        handles, names = axes.get_legend_handles_labels()
        unique = dict(zip(names, handles, strict=True))
        if unique:
            axes.legend(unique.values(), unique.keys(), fontsize=7, title="95% CI", title_fontsize=7)
    figure.subplots_adjust(left=0.08, right=0.98, bottom=0.3, top=0.9, wspace=0.2)
    return figure
