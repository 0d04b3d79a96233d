"""Live plots (uPlot) and the running metrics table.

The plots are the paper's time series: distance errors and d_s (Fig. 9, 13, 16), wheel speeds
(Fig. 10-12, 17) and rewards. Their history is a fixed-size ring buffer sampled every ``sample_period``
of simulated time, so a lab left running for hours sends and keeps the same amount of data. With many
robots only the first ``max_plotted`` are drawn (the leader and its nearest followers in scenario order).

The metrics are accumulated step by step, IAE = Σ|d|·Ts and ISE = Σd²·Ts since the last reset, exactly
what :func:`khepera_lab.metrics.compute_metrics` gives for the same frames, but in constant memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser
import viser.uplot

from khepera_lab.frame import Frame
from khepera_lab.tables import markdown_table

from .look import robot_colour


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


@dataclass
class RunningMetrics:
    """IAE and ISE per robot since the last reset, in constant memory."""

    names: tuple[str, ...]
    roles: tuple[str, ...]
    control_period: float
    iae: np.ndarray
    ise: np.ndarray
    steps: int = 0

    @classmethod
    def start(cls, frame: Frame) -> RunningMetrics:
        n = frame.robot_count
        return cls(frame.names, frame.roles, frame.control_period, np.zeros(n), np.zeros(n))

    def add(self, frame: Frame) -> None:
        d = np.asarray(frame.distance_error)
        self.iae += np.abs(d) * self.control_period
        self.ise += d * d * self.control_period
        self.steps += 1

    def markdown(self, frame: Frame | None, max_rows: int = 12) -> str:
        """The table as Markdown: robot, role, controller, IAE, ISE, and the totals."""
        rows: list[list] = []
        for i, name in enumerate(self.names[:max_rows]):
            controller = frame.controllers[i] if frame is not None and i < frame.robot_count else ""
            rows.append([name, controller, float(self.iae[i]), float(self.ise[i])])
        if len(self.names) > max_rows:
            rows.append([f"… {len(self.names) - max_rows} more", "", None, None])
        rows.append(["**total**", "", f"**{self.iae.sum():.3f}**", f"**{self.ise.sum():.3f}**"])
        table = markdown_table(("robot", "controller", "IAE", "ISE"), rows, right_aligned=(2, 3))
        seconds = self.steps * self.control_period
        return table + f"\n\nover {seconds:.1f} s simulated since the last reset"


class LivePlots:
    """Three uPlot charts in a tab group, fed from frames, refreshed at most ``refresh_hz`` per second."""

    def __init__(
        self,
        gui: viser.GuiApi,
        *,
        capacity: int = 600,
        sample_period: float = 0.1,
        max_plotted: int = 6,
    ) -> None:
        self.gui = gui
        self.capacity = capacity
        self.sample_period = sample_period
        self.max_plotted = max_plotted
        self.history: RingHistory | None = None
        self.handles: dict[str, viser.GuiUplotHandle] = {}
        self._tabs: viser.GuiTabGroupHandle | None = None
        self._last_sample = -np.inf
        self._names: tuple[str, ...] = ()
        # One chart set per robot line-up, hidden when another scenario runs: removing charts while
        # updates to them are in flight makes the browser log errors, and the line-ups are few.
        ChartSet = tuple[viser.GuiTabGroupHandle, dict[str, viser.GuiUplotHandle]]
        self._sets: dict[tuple[str, ...], ChartSet] = {}

    def rebuild(self, frame: Frame) -> None:
        """Show empty charts for the robots of ``frame`` (after a reset or a new scenario)."""
        names = frame.names[: self.max_plotted]
        n = len(names)
        self.history = RingHistory(self.capacity, {"d": n + 1, "reward": n, "wheels": 2 * n})
        self._last_sample = -np.inf
        if self._tabs is not None and names != self._names:
            self._tabs.visible = False
        if names in self._sets:
            self._tabs, self.handles = self._sets[names]
            self._tabs.visible = True
            self._names = names
            return
        self.handles = {}
        roles = frame.roles[: self.max_plotted]
        self._names = names
        colours = [_hex(robot_colour(i, r)) for i, r in enumerate(roles)]
        empty = np.zeros(0)
        x_series = viser.uplot.Series(label="t (s)")
        scales = {"x": viser.uplot.Scale(time=False, auto=True), "y": viser.uplot.Scale(auto=True)}
        legend = viser.uplot.Legend(show=True, live=False)
        distance_series = [
            viser.uplot.Series(label=f"d {name}", stroke=c, width=2)
            for name, c in zip(names, colours, strict=True)
        ]
        distance_series.append(viser.uplot.Series(label="d_s", stroke="#222222", width=2, dash=[6, 4]))
        wheel_series = []
        for name, c in zip(names, colours, strict=True):
            wheel_series.append(viser.uplot.Series(label=f"vL {name}", stroke=c, width=2))
            wheel_series.append(viser.uplot.Series(label=f"vR {name}", stroke=c, width=1, dash=[5, 3]))
        reward_series = [
            viser.uplot.Series(label=f"R {name}", stroke=c, width=2)
            for name, c in zip(names, colours, strict=True)
        ]
        self._tabs = self.gui.add_tab_group(order=None)
        specs = {
            "distance": ("Distance errors d (m)", distance_series, "Distance"),
            "wheels": ("Wheel speeds (m/s)", wheel_series, "Wheels"),
            "rewards": ("Rewards", reward_series, "Rewards"),
        }
        for key, (title, series, tab_label) in specs.items():
            with self._tabs.add_tab(tab_label):
                self.handles[key] = self.gui.add_uplot(
                    data=tuple([empty] * (len(series) + 1)),
                    series=(x_series, *series),
                    title=title,
                    scales=scales,
                    legend=legend,
                    aspect=1.6,
                )
        self._sets[names] = (self._tabs, self.handles)

    def add(self, frame: Frame) -> None:
        """Sample ``frame`` into the history (every ``sample_period`` of simulated time)."""
        if self.history is None or frame.time - self._last_sample < self.sample_period - 1e-9:
            return
        self._last_sample = frame.time
        n = len(self._names)
        self.history.append(
            frame.time,
            d=np.append(frame.distance_error[:n], frame.d_s),
            reward=frame.rewards[:n],
            wheels=frame.wheel_speeds[:n].reshape(-1),
        )

    def push(self) -> None:
        """Send the current history to the charts."""
        if self.history is None or self.history.count < 2:
            return
        t = self.history.time()
        for key, name in (("distance", "d"), ("wheels", "wheels"), ("rewards", "reward")):
            values = self.history.series(name)
            self.handles[key].data = (t, *(values[:, j].copy() for j in range(values.shape[1])))
