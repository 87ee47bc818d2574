"""The side panel: current frame and last keyframe images, live statistics, tuning-loss plot and prompt version.

All elements are created through ``server.gui`` so that viser replays them to browsers that join late.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import viser
import viser.uplot

from viewer import convert
from viewer.config import ViewerConfig
from viewer.state import RunStats, TuningSample

SERIES_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")
"""Line colours of the tuning-loss terms, in order of first appearance."""


def stats_markdown(stats: RunStats) -> str:
    """The statistics table shown in the panel, as markdown."""
    state = "paused" if stats.paused and stats.status != "finished" else (stats.status or "running")
    tuning = "on" if stats.tuning_enabled else "off"
    rows = [
        ("state", state),
        ("frames/s", f"{stats.fps:.1f}" if stats.fps > 0 else "-"),
        ("frames", f"{stats.frames}"),
        ("keyframes", f"{stats.keyframes}"),
        ("backend iterations", f"{stats.backend_iterations}"),
        ("relocalisations", f"{stats.relocalisations}"),
        ("prompt version", f"{stats.prompt_version}"),
        ("tuning", tuning),
    ]
    return "| | |\n|---|---|\n" + "\n".join(f"| {k} | **{v}** |" for k, v in rows)


def _blank(side: int) -> np.ndarray:
    return np.full((max(1, side * 3 // 4), side, 3), 235, np.uint8)


class Panels:
    """Images, statistics and the tuning plot. Thread-safe."""

    def __init__(self, server: viser.ViserServer, *, config: ViewerConfig) -> None:
        """Create the panel elements on ``server.gui``."""
        self._server = server
        self._side = config.panel_image_side
        self._lock = threading.Lock()
        gui = server.gui
        with gui.add_folder("Camera", order=1):
            # hidden until a frame image arrives (the runtime may send frames without images)
            self._current_img = gui.add_image(_blank(self._side), label="current frame", format="jpeg",
                                              visible=False)
            self._keyframe_img = gui.add_image(_blank(self._side), label="last keyframe", format="jpeg")
        with gui.add_folder("Statistics", order=2):
            self._stats_md = gui.add_markdown(stats_markdown(RunStats()))
        self._tuning_folder = gui.add_folder("Tuning", order=3)
        with self._tuning_folder:
            self._prompt_md = gui.add_markdown("prompt version **0**")
        self._plot: viser.GuiUplotHandle | None = None
        self._terms: list[str] = []
        self._xs: list[float] = []
        self._ys: dict[str, list[float]] = {}
        self.stats = RunStats()

    def set_current_image(self, rgb: np.ndarray) -> None:
        """Show the newest frame (``uint8 [H, W, 3]``)."""
        img = convert.resize_longest(rgb, self._side)
        with self._lock:
            self._current_img.image = img
            if not self._current_img.visible:
                self._current_img.visible = True

    def set_keyframe_image(self, rgb: np.ndarray) -> None:
        """Show the last keyframe's image (``uint8 [H, W, 3]``)."""
        img = convert.resize_longest(rgb, self._side)
        with self._lock:
            self._keyframe_img.image = img

    def set_stats(self, stats: RunStats) -> None:
        """Replace the statistics table (sent only when its text changes)."""
        text = stats_markdown(stats)
        with self._lock:
            self.stats = stats
            if text != self._stats_md.content:
                self._stats_md.content = text
            prompt = f"prompt version **{stats.prompt_version}**"
            if prompt != self._prompt_md.content:
                self._prompt_md.content = prompt

    def add_tuning(self, sample: TuningSample) -> None:
        """Append one tuning step's loss terms to the plot (a new term name adds a line)."""
        with self._lock:
            self._xs.append(float(sample.keyframe))
            new_terms = [t for t in sample.terms if t not in self._ys]
            for t in new_terms:
                self._ys[t] = [math.nan] * (len(self._xs) - 1)
                self._terms.append(t)
            for t in self._terms:
                self._ys[t].append(float(sample.terms.get(t, math.nan)))
            prompt = f"prompt version **{sample.prompt_version}**"
            if prompt != self._prompt_md.content:
                self._prompt_md.content = prompt
            self._refresh_plot(rebuild=bool(new_terms) or self._plot is None)

    @property
    def tuning_points(self) -> int:
        """Number of tuning steps plotted."""
        with self._lock:
            return len(self._xs)

    def _refresh_plot(self, *, rebuild: bool) -> None:
        data = (np.asarray(self._xs, np.float64),) + tuple(np.asarray(self._ys[t], np.float64) for t in self._terms)
        if not rebuild and self._plot is not None:
            self._plot.data = data
            return
        if self._plot is not None:
            self._plot.remove()
        series = (viser.uplot.Series(label="keyframes"),) + tuple(
            viser.uplot.Series(label=t, stroke=SERIES_COLOURS[i % len(SERIES_COLOURS)], width=2)
            for i, t in enumerate(self._terms))
        with self._tuning_folder:
            self._plot = self._server.gui.add_uplot(data=data, series=series, title="tuning loss", aspect=1.6)
