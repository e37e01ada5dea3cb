"""A small progress bar on stderr (no tqdm dependency)."""

from __future__ import annotations

import sys
import time


def _duration(seconds: float) -> str:
    minutes, seconds = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{seconds:02d}" if hours else f"{minutes:02d}:{seconds:02d}"


class ProgressBar:
    """One line, redrawn in place: ``[#####.....] 12/72 17% 00:09 eta 00:44 FUNDMAT 5 pts``.

    Parameters
    ----------
    total : int
        Number of runs to do (runs skipped because they were already done are not counted).
    enabled : bool, optional
        Draw at all; default: only when ``stream`` is a terminal.
    stream : file, optional
        Where to draw; default ``sys.stderr``.
    width : int
        Characters of the bar itself.
    """

    def __init__(self, total: int, enabled: bool | None = None, stream=None, width: int = 28):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = bool(self.stream.isatty()) if enabled is None else bool(enabled)
        self.total = max(int(total), 0)
        self.width = width
        self.done = 0
        self.started = time.perf_counter()

    def update(self, label: str = "", advance: int = 1) -> None:
        """Count ``advance`` finished runs and redraw, showing ``label`` (the last run)."""
        self.done += advance
        if not self.enabled:
            return
        fraction = self.done / self.total if self.total else 1.0
        filled = int(round(fraction * self.width))
        elapsed = time.perf_counter() - self.started
        eta = elapsed / self.done * (self.total - self.done) if self.done else 0.0
        line = (
            f"[{'#' * filled}{'.' * (self.width - filled)}] {self.done}/{self.total} {fraction:4.0%} "
            f"{_duration(elapsed)} eta {_duration(eta)} {label}"
        )
        self.stream.write("\r" + line[:120].ljust(120))
        self.stream.flush()

    def close(self) -> None:
        """End the line."""
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
