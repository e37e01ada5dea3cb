"""The comparison's figures, drawn with OpenCV (no matplotlib dependency).

- :func:`joint_space_figure`: the paper's Figs. 2-4, the evolution in joint space; reference
  points in red, the stage's path in blue, in an orthographic 3D view of the stage's workspace
  (axes in mm and deg), one panel per noise level.
- :func:`index_chart`: one index across agents, one panel per noise level, a marker per point
  count with its 95% confidence interval; failed runs are written under the agent's name.

Images are BGR ``uint8`` arrays (OpenCV's convention); :func:`save_png` writes them.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
GREY = (170, 170, 170)
LIGHT_GREY = (225, 225, 225)
RED = (30, 30, 220)
BLUE = (190, 70, 20)
#: One colour per point count 2, 3, 4, 5 (BGR).
POINT_COLOURS = {2: (180, 119, 31), 3: (14, 127, 255), 4: (44, 160, 44), 5: (40, 39, 214)}
FONT = cv2.FONT_HERSHEY_SIMPLEX


# --- primitives -------------------------------------------------------------------------
def blank(width: int, height: int) -> np.ndarray:
    """A white BGR canvas."""
    return np.full((height, width, 3), 255, dtype=np.uint8)


def text(image, label: str, position, scale: float = 0.45, colour=BLACK, align: str = "left", valign: str = "base"):
    """Draw ``label`` at ``position`` (x, y px); ``align`` left/centre/right, ``valign`` base/middle/top."""
    (width, height), _ = cv2.getTextSize(label, FONT, scale, 1)
    x, y = position
    x -= {"left": 0, "centre": width / 2, "right": width}[align]
    y += {"base": 0, "middle": height / 2, "top": height}[valign]
    cv2.putText(image, label, (int(round(x)), int(round(y))), FONT, scale, colour, 1, cv2.LINE_AA)


def vertical_text(image, label: str, centre, scale: float = 0.45, colour=BLACK):
    """Draw ``label`` rotated a quarter turn anticlockwise, centred on ``centre`` (x, y px)."""
    (width, height), baseline = cv2.getTextSize(label, FONT, scale, 1)
    patch = blank(width + 4, height + baseline + 4)
    cv2.putText(patch, label, (2, height + 2), FONT, scale, colour, 1, cv2.LINE_AA)
    patch = cv2.rotate(patch, cv2.ROTATE_90_COUNTERCLOCKWISE)
    x0 = int(round(centre[0] - patch.shape[1] / 2))
    y0 = int(round(centre[1] - patch.shape[0] / 2))
    region = image[y0 : y0 + patch.shape[0], x0 : x0 + patch.shape[1]]
    np.minimum(region, patch[: region.shape[0], : region.shape[1]], out=region)


def nice_ticks(low: float, high: float, count: int = 5) -> np.ndarray:
    """Round tick values (1, 2, 5 times a power of ten) covering ``[low, high]``."""
    if not (math.isfinite(low) and math.isfinite(high)) or high <= low:
        return np.array([low])
    raw = (high - low) / max(count, 1)
    magnitude = 10 ** math.floor(math.log10(raw))
    step = next(m * magnitude for m in (1, 2, 5, 10) if m * magnitude >= raw)
    first = math.ceil(low / step - 1e-9) * step
    return np.arange(first, high + step * 1e-9, step)


def log_ticks(low_exponent: float, high_exponent: float) -> list[float]:
    """Ticks 1, 2, 5 times the powers of ten between ``10**low_exponent`` and ``10**high_exponent``."""
    ticks = []
    for exponent in range(math.floor(low_exponent), math.ceil(high_exponent) + 1):
        for mantissa in (1, 2, 5):
            value = mantissa * 10.0**exponent
            if 10**low_exponent <= value <= 10**high_exponent:
                ticks.append(value)
    return ticks


def tick_label(value: float) -> str:
    """A tick value without trailing zeros."""
    return f"{value:.6g}" if abs(value) >= 1e-12 else "0"


def save_png(path, image: np.ndarray) -> Path:
    """Write ``image`` as a PNG, creating the directory; raise OSError if OpenCV cannot."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")
    return path


# --- Figs. 2-4: joint space -------------------------------------------------------------
class OrthographicView:
    """Orthographic view of the unit cube, the normalised joint space.

    Each joint is mapped to [0, 1] over its range; the cube is seen from azimuth ``azimuth`` and
    elevation ``elevation`` (deg, matplotlib's convention; its default view is -60, 30), the third
    joint vertical.
    """

    def __init__(self, lower, upper, origin, size: float, azimuth: float = -60.0, elevation: float = 25.0):
        self.lower = np.asarray(lower, dtype=float)
        self.span = np.asarray(upper, dtype=float) - self.lower
        a, e = math.radians(azimuth), math.radians(elevation)
        self.right = np.array([-math.sin(a), math.cos(a), 0.0])
        self.up = np.array([-math.cos(a) * math.sin(e), -math.sin(a) * math.sin(e), math.cos(e)])
        self.origin = np.asarray(origin, dtype=float)
        self.size = float(size)

    def unit(self, joints) -> np.ndarray:
        """Joint positions ``(..., 3)`` mapped to the unit cube."""
        return (np.asarray(joints, dtype=float) - self.lower) / self.span

    def pixels_of_unit(self, unit) -> np.ndarray:
        """Unit-cube points ``(..., 3)`` to image pixels ``(..., 2)`` (float)."""
        centred = np.asarray(unit, dtype=float) - 0.5
        return self.origin + self.size * np.stack([centred @ self.right, -(centred @ self.up)], axis=-1)

    def pixels(self, joints) -> np.ndarray:
        """Joint positions ``(..., 3)`` to image pixels ``(..., 2)`` (float)."""
        return self.pixels_of_unit(self.unit(joints))


def _labelled_edge(view: OrthographicView, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """The box edge along ``axis`` that carries its ticks: for the two horizontal joints the floor
    edge lowest on screen, for the vertical one the leftmost vertical edge."""
    others = [k for k in range(3) if k != axis]
    best = None
    for a in (0.0, 1.0):
        for b in (0.0, 1.0):
            start = np.zeros(3)
            start[others] = a, b
            if axis != 2 and start[2] != 0.0:
                continue
            end = start.copy()
            end[axis] = 1.0
            middle = view.pixels_of_unit((start + end) / 2)
            score = -middle[0] if axis == 2 else middle[1]
            if best is None or score > best[0]:
                best = (score, start, end)
    return best[1], best[2]


def _draw_cube_axes(image, view: OrthographicView, names, units):
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if np.abs(corners[i] - corners[j]).sum() == 1]
    for i, j in edges:
        a, b = view.pixels_of_unit(corners[i]), view.pixels_of_unit(corners[j])
        cv2.line(image, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)), GREY, 1, cv2.LINE_AA)
    centre = view.pixels_of_unit([0.5, 0.5, 0.5])
    for axis in range(3):
        start, end = _labelled_edge(view, axis)
        # Ticks and labels point away from the box, perpendicular to the edge on screen.
        middle = view.pixels_of_unit((start + end) / 2)
        along = view.pixels_of_unit(end) - view.pixels_of_unit(start)
        outward = np.array([-along[1], along[0]]) / (np.linalg.norm(along) or 1.0)
        if outward @ (middle - centre) < 0:
            outward = -outward
        low, high = view.lower[axis], view.lower[axis] + view.span[axis]
        for value in nice_ticks(low, high, 4):
            point = start.copy()
            point[axis] = (value - low) / view.span[axis]
            pixel = view.pixels_of_unit(point)
            tick_end = pixel + 6 * outward
            cv2.line(image, tuple(np.round(pixel).astype(int)), tuple(np.round(tick_end).astype(int)), BLACK, 1)
            text(image, tick_label(value), pixel + 20 * outward, 0.4, align="centre", valign="middle")
        label = f"{names[axis]} ({units[axis]})"
        if axis == 2:  # the vertical axis: its label reads upwards, beside the tick labels
            vertical_text(image, label, middle + 48 * outward, 0.5)
        else:
            text(image, label, middle + 42 * outward, 0.5, align="centre", valign="middle")


def joint_space_panel(title: str, path: dict, width: int = 700, height: int = 640) -> np.ndarray:
    """One panel of Figs. 2-4: references (red) and the stage's path (blue) in joint space.

    Parameters
    ----------
    title : str
        Panel title.
    path : dict
        ``joints`` and ``references`` ``(T, 3)`` (mm, deg, deg) of every tracking step,
        ``lower`` and ``upper`` (the stage's ranges, the box drawn), ``joint_names`` and
        ``joint_units``.
    """
    image = blank(width, height)
    view = OrthographicView(path["lower"], path["upper"], origin=(width / 2, height / 2), size=0.46 * width)
    _draw_cube_axes(image, view, [str(n) for n in path["joint_names"]], [str(u) for u in path["joint_units"]])
    joints = np.asarray(path["joints"], dtype=float)
    references = np.asarray(path["references"], dtype=float)
    if len(joints) > 1:
        polyline = np.round(view.pixels(joints) * 16).astype(np.int32)  # 4 fractional bits: sub-pixel lines
        cv2.polylines(image, [polyline.reshape(-1, 1, 2)], False, BLUE, 1, cv2.LINE_AA, shift=4)
    for pixel in np.round(view.pixels(references)).astype(int):
        cv2.circle(image, (int(pixel[0]), int(pixel[1])), 1, RED, -1, cv2.LINE_AA)
    text(image, title, (width / 2, 28), 0.55, align="centre")
    cv2.circle(image, (20, height - 22), 3, RED, -1, cv2.LINE_AA)
    text(image, "reference points", (30, height - 22), 0.45, valign="middle")
    cv2.line(image, (180, height - 22), (205, height - 22), BLUE, 2, cv2.LINE_AA)
    text(image, "joint system path", (212, height - 22), 0.45, valign="middle")
    return image


def joint_space_figure(panels: list[tuple[str, dict]]) -> np.ndarray:
    """Panels of :func:`joint_space_panel` side by side (for example without and with noise)."""
    if not panels:
        raise ValueError("panels must hold at least one (title, path) pair")
    return np.hstack([joint_space_panel(title, path) for title, path in panels])


# --- index charts ------------------------------------------------------------------------
def index_chart(cells: dict, index_name: str, agents: list[str], points: list[int], noise: list[float]) -> np.ndarray:
    """Chart of one index across agents: a panel per noise level, a marker per point count.

    Markers are the cell means over completed runs, whiskers their 95% confidence intervals.
    The value axis is logarithmic when the values span more than a factor of 30. Under each
    agent, ``kF`` in red counts its failed runs in that panel.

    Parameters
    ----------
    cells : dict
        :func:`agents.experiments.report.aggregate` of the records.
    index_name : str
        ``"index_0"``, ``"index_1"`` or ``"index_2"``.
    agents, points, noise : list
        What to draw, in order.
    """
    from agents.experiments.report import display_name

    panel_width = max(420, 70 * len(agents) + 90)
    height = 460
    panels = []
    values = [
        bound
        for cell in cells.values()
        if cell.index == index_name and cell.agent in agents and math.isfinite(cell.mean)
        for bound in (
            cell.mean - (cell.ci95 if math.isfinite(cell.ci95) else 0),
            cell.mean + (cell.ci95 if math.isfinite(cell.ci95) else 0),
        )
    ]
    positive = [v for v in values if v > 0]
    logarithmic = bool(positive) and max(positive) / min(positive) > 30
    if logarithmic:
        low, high = math.log10(min(positive)) - 0.1, math.log10(max(positive)) + 0.1
    else:
        low, high = min([0.0, *values]), (max(values) * 1.1 if values and max(values) > 0 else 1.0)
    left, right, top, bottom = 80, 15, 50, 80
    for level in noise:
        image = blank(panel_width, height)
        plot_width, plot_height = panel_width - left - right, height - top - bottom

        def y_of(value, plot_height=plot_height):
            v = math.log10(max(value, 10**low)) if logarithmic else value
            return top + plot_height * (1 - (v - low) / (high - low))

        ticks = log_ticks(low, high) if logarithmic else nice_ticks(low, high, 5)
        for tick in ticks:
            y = int(round(y_of(tick)))
            cv2.line(image, (left, y), (left + plot_width, y), LIGHT_GREY, 1)
            text(image, tick_label(tick), (left - 6, y), 0.4, align="right", valign="middle")
        cv2.rectangle(image, (left, top), (left + plot_width, top + plot_height), BLACK, 1)
        slot = plot_width / max(len(agents), 1)
        for i, agent in enumerate(agents):
            centre = left + slot * (i + 0.5)
            failed = 0
            for j, p in enumerate(points):
                cell = cells.get((index_name, agent, p, level))
                if cell is None:
                    continue
                failed += cell.n_failed
                if not math.isfinite(cell.mean):
                    continue
                x = int(round(centre + slot * 0.6 * ((j + 0.5) / len(points) - 0.5)))
                colour = POINT_COLOURS.get(p, BLACK)
                if math.isfinite(cell.ci95):
                    y_low, y_high = int(round(y_of(cell.mean - cell.ci95))), int(round(y_of(cell.mean + cell.ci95)))
                    cv2.line(image, (x, y_low), (x, y_high), colour, 1, cv2.LINE_AA)
                    cv2.line(image, (x - 3, y_low), (x + 3, y_low), colour, 1)
                    cv2.line(image, (x - 3, y_high), (x + 3, y_high), colour, 1)
                cv2.circle(image, (x, int(round(y_of(cell.mean)))), 4, colour, -1, cv2.LINE_AA)
            label_y = top + plot_height + 18
            text(image, display_name(agent)[:10], (centre, label_y), 0.4, align="centre")
            if failed:
                text(image, f"{failed}F", (centre, label_y + 16), 0.4, RED, align="centre")
        title = f"{index_name.replace('_', ' ')}, noise {level:g} px" + (" (log scale)" if logarithmic else "")
        text(image, title, (panel_width / 2, 30), 0.55, align="centre")
        vertical_text(image, index_name.replace("_", " "), (22, top + plot_height / 2), 0.45)
        x = left
        for p in points:
            cv2.circle(image, (x + 5, height - 25), 4, POINT_COLOURS.get(p, BLACK), -1, cv2.LINE_AA)
            text(image, f"{p} pts", (x + 13, height - 25), 0.4, valign="middle")
            x += 70
        text(image, "whiskers: 95% CI", (x + 10, height - 25), 0.4, GREY, valign="middle")
        panels.append(image)
    return np.hstack(panels)
