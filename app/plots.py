"""Live plots (uPlot): the paper's time series, distance errors and d_s (Fig. 9, 13, 16), wheel speeds
(Fig. 10-12, 17) and rewards.

A world keeps one :class:`PlotHistory`, a fixed-size ring buffer sampled every ``sample_period`` of
simulated time, so a lab left running for hours keeps and sends the same amount of data. Each browser
has a :class:`PlotView` that shows one chart at a time and sends it only when the history changed
(viser resends a uPlot's whole arrays, so the history is short, 30 s at 2 samples/s, sent at most once a
second). With many robots only the first ``max_plotted`` are drawn.
"""

from __future__ import annotations

import math
import time

import numpy as np
import viser
import viser.uplot

from khepera_lab.sim.frame import Frame

from .look import robot_colour

NO_CHART = "None"
"""The choice that shows no chart: a browser that wants none is sent none."""
PUSH_INTERVAL = 1.0
"""Wall seconds between two sends of a chart (viser resends its whole arrays, as float64: a 30 s history of
four series is 2.4 kB a send). A new chart, a restart or another choice is sent at once."""


def _hex(colour: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*colour)


class RingHistory:
    """The last ``capacity`` samples of a few named series of equal length."""

    def __init__(self, capacity: int, widths: dict[str, int]) -> None:
        self.capacity = capacity
        self._data = {name: np.zeros((capacity, width)) for name, width in widths.items()}
        self._time = np.zeros(capacity)
        self._next = 0
        self.count = 0

    def append(self, time: float, **rows: np.ndarray) -> None:
        slot = self._next
        self._time[slot] = time
        for name, values in rows.items():
            self._data[name][slot] = values
        self._next = (slot + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)

    def _order(self) -> np.ndarray:
        if self.count < self.capacity:
            return np.arange(self.count)
        return (np.arange(self.capacity) + self._next) % self.capacity

    def time(self) -> np.ndarray:
        return self._time[self._order()]

    def series(self, name: str) -> np.ndarray:
        """Samples × width, oldest first."""
        return self._data[name][self._order()]

    def clear(self) -> None:
        self._next = 0
        self.count = 0


class PlotHistory:
    """A world's recent time series: the last ``capacity`` samples, one every ``sample_period`` of
    simulated time, of d and d_s, wheel speeds and rewards of the first ``max_plotted`` robots."""

    def __init__(self, *, capacity: int = 60, sample_period: float = 0.5, max_plotted: int = 6) -> None:
        self.capacity = capacity
        self.sample_period = sample_period
        self.max_plotted = max_plotted
        self.names: tuple[str, ...] = ()
        self.roles: tuple[str, ...] = ()
        self.ring: RingHistory | None = None
        self.version = 0
        self._last_sample = -np.inf

    def restart(self, frame: Frame) -> None:
        """Empty, for the robots of ``frame`` (a reset or a new scenario)."""
        self.names = frame.names[: self.max_plotted]
        self.roles = frame.roles[: self.max_plotted]
        n = len(self.names)
        self.ring = RingHistory(self.capacity, {"d": n + 1, "reward": n, "wheels": 2 * n})
        self._last_sample = -np.inf
        self.version += 1

    def add(self, frame: Frame) -> None:
        """Sample ``frame`` (every ``sample_period`` of simulated time)."""
        if self.ring is None or frame.time - self._last_sample < self.sample_period - 1e-9:
            return
        self._last_sample = frame.time
        n = len(self.names)
        self.ring.append(
            frame.time,
            d=np.append(frame.distance_error[:n], frame.d_s),
            reward=frame.rewards[:n],
            wheels=frame.wheel_speeds[:n].reshape(-1),
        )
        self.version += 1


CHART_SPECS = {
    "Distance": ("Distance errors d (m)", "d"),
    "Wheels": ("Wheel speeds (m/s)", "wheels"),
    "Rewards": ("Rewards", "reward"),
}


class PlotView:
    """One browser's chart of a world's history: one uPlot at a time (the chosen one), created when first
    shown so that it is sized while visible, and sent only when the history changed."""

    def __init__(self, gui: viser.GuiApi, folder: viser.GuiFolderHandle) -> None:
        self.gui = gui
        self.folder = folder
        """The charts go in here, however late they are made (viser puts an element in the container
        entered on the thread that makes it: outside this folder, the panel's root, below everything)."""
        self.chosen = "Distance"
        self._charts: dict[tuple[str, tuple[str, ...]], viser.GuiUplotHandle] = {}
        self._names: tuple[str, ...] = ()
        self._roles: tuple[str, ...] = ()
        self._sent_version = -1
        self._sent_at = -math.inf

    def restart(self, frame: Frame) -> None:
        """Show charts for the robots of ``frame``."""
        self._names, self._roles = frame.names[:6], frame.roles[:6]
        self._sent_version = -1
        self._show_only(self.chosen)

    def show(self, chart: str) -> None:
        """Show ``chart`` (Distance, Wheels or Rewards) instead of the one shown; "None": no chart, and
        nothing is sent for it."""
        if chart in CHART_SPECS or chart == NO_CHART:
            self.chosen = chart
            self._sent_version = -1
            self._show_only(chart)

    def _show_only(self, chart: str) -> None:
        for handle in self._charts.values():
            handle.visible = False
        if chart != NO_CHART:
            self._chart(chart).visible = True

    def _chart(self, chart: str) -> viser.GuiUplotHandle:
        key = (chart, self._names)
        handle = self._charts.get(key)
        if handle is not None:
            return handle
        colours = [_hex(robot_colour(i, r)) for i, r in enumerate(self._roles)]
        names = self._names
        if chart == "Distance":
            series = [
                viser.uplot.Series(label=f"d {n}", stroke=c, width=2)
                for n, c in zip(names, colours, strict=True)
            ]
            series.append(viser.uplot.Series(label="d_s", stroke="#222222", width=2, dash=[6, 4]))
        elif chart == "Wheels":
            series = []
            for n, c in zip(names, colours, strict=True):
                series.append(viser.uplot.Series(label=f"vL {n}", stroke=c, width=2))
                series.append(viser.uplot.Series(label=f"vR {n}", stroke=c, width=1, dash=[5, 3]))
        else:
            series = [
                viser.uplot.Series(label=f"R {n}", stroke=c, width=2)
                for n, c in zip(names, colours, strict=True)
            ]
        empty = np.zeros(0)
        with self.folder:
            handle = self.gui.add_uplot(
                data=tuple([empty] * (len(series) + 1)),
                series=(viser.uplot.Series(label="t (s)"), *series),
                title=CHART_SPECS[chart][0],
                scales={"x": viser.uplot.Scale(time=False, auto=True), "y": viser.uplot.Scale(auto=True)},
                legend=viser.uplot.Legend(show=True, live=False),
                aspect=1.6,
            )
        self._charts[key] = handle
        return handle

    def push(self, history: PlotHistory) -> None:
        """Send the chosen chart's data if the history changed since it was last sent."""
        ring = history.ring
        if self.chosen == NO_CHART:
            return
        if ring is None or ring.count < 2 or history.version == self._sent_version:
            return
        if history.names != self._names:
            return  # a restart is on its way
        now = time.monotonic()
        if self._sent_version >= 0 and now - self._sent_at < PUSH_INTERVAL:
            return  # sent again at the next push after the interval
        self._sent_version = history.version
        self._sent_at = now
        values = ring.series(CHART_SPECS[self.chosen][1])
        handle = self._chart(self.chosen)
        handle.data = (ring.time(), *(values[:, j].copy() for j in range(values.shape[1])))
