"""Running a Simulation in real time: pacing, pause and single steps, the achieved real-time factor.

A :class:`Runner` owns one Simulation and decides when it steps: at real time × ``speed``, or one step at
a time while paused. It hands every frame to its listener (``on_frame``) and, at most ``render_hz``
times per wall-clock second, asks it to draw (``on_render``; ``slow_parts`` at most ``plot_hz`` times).
It never sleeps itself: a :class:`RunnerThread` polls one or several runners and sleeps until the
earliest of them is due, so one thread can drive a whole classroom of worlds.

Threads: only the RunnerThread calls ``Simulation.step()`` (one writer). Every other method of a Runner
(play, pause, step, speed, submit, reset) is safe from any thread: it sets a flag or queues a command
and wakes the thread. A listener that raises is reported through ``on_error`` and never stops stepping.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Protocol

from khepera_lab.model.scenario import Scenario
from khepera_lab.sim.commands import Command, Reset
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.simulation import Simulation

PAUSED_REDRAW_HZ = 2.0
"""How often a paused world is redrawn (notifications, status, a drag's resync)."""
MAX_LAG = 0.2
"""Seconds behind schedule after which a runner stops trying to catch up (slow machine, high speed)."""


class FrameListener(Protocol):
    """What a Runner tells about its frames (called from the runner's thread)."""

    def on_frame(self, frame: Frame) -> None:
        """Every frame, in order (bookkeeping: histories, trails, metrics)."""

    def on_render(self, frame: Frame, *, slow_parts: bool) -> None:
        """Draw ``frame``; ``slow_parts`` asks for the costly parts too (plots, tables, status)."""


ErrorHandler = Callable[[str, BaseException], None]


class Runner:
    """One Simulation stepped at real time × speed; see the module docstring."""

    def __init__(
        self,
        simulation: Simulation,
        listener: FrameListener,
        *,
        speed: float = 1.0,
        paused: bool = False,
        render_hz: float = 30.0,
        plot_hz: float = 2.0,
        on_error: ErrorHandler | None = None,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number, got {speed}")
        self.simulation = simulation
        self.listener = listener
        self.speed = float(speed)
        self.paused = paused
        self.render_hz = render_hz
        self.plot_hz = plot_hz
        self.on_error = on_error
        self.latest: Frame | None = None
        self.achieved_rtf = 0.0
        self.frames_rendered = 0
        self.listener_errors = 0
        self.settled = False
        self._step_requests = 0
        self._lock = threading.Lock()
        self._wake: Callable[[], None] = lambda: None
        self._next_tick = 0.0
        self._last_render = -math.inf
        self._last_slow = -math.inf
        self._rtf_window: deque[tuple[float, float]] = deque(maxlen=64)

    # ------------------------------------------------------------------ steering (any thread)
    def submit(self, command: Command) -> None:
        """Queue a command for the next step (raises CommandError at once for plainly bad values)."""
        self.simulation.submit(command)
        self._wake()

    def play(self) -> None:
        self.paused = False
        self.settled = False
        self._wake()

    def pause(self) -> None:
        """Stop stepping; ``settled`` turns true once no step is in flight any more."""
        self.settled = False
        self.paused = True

    def request_step(self) -> None:
        """Advance one control period (pauses the runner if it was running)."""
        with self._lock:
            self.paused = True
            self._step_requests += 1
        self._wake()

    def reset(self, scenario: Scenario | None = None) -> None:
        """Start the current (or the given) scenario over; when paused the reset state is shown (a
        preview frame) without a step."""
        self.simulation.submit(Reset(scenario))
        self._wake()

    def request_redraw(self) -> None:
        """Draw the latest frame again soon, slow parts included (a browser joined, a view changed)."""
        self._last_render = -math.inf
        self._last_slow = -math.inf
        self._wake()

    def set_speed(self, speed: float) -> None:
        """Simulated seconds per wall-clock second; non-positive or non-finite values are ignored."""
        if math.isfinite(speed) and speed > 0:
            self.speed = float(speed)
            self._wake()

    @property
    def scenario(self) -> Scenario:
        """The scenario the simulation runs now (after a reset into another one, that one)."""
        return self.simulation.scenario

    @property
    def commands_submitted(self) -> int:
        """Commands (resets included) submitted so far; a frame whose ``commands_applied`` is as many
        has taken them all."""
        return self.simulation.commands_submitted

    @property
    def falling_behind(self) -> bool:
        """Running, measured long enough, and slower than 85 % of the asked speed."""
        return not self.paused and len(self._rtf_window) > 20 and self.achieved_rtf < 0.85 * self.speed

    # ------------------------------------------------------------------ driving (its thread)
    def attach(self, wake: Callable[[], None]) -> None:
        """Called by the RunnerThread that drives this runner: ``wake`` interrupts its sleep."""
        self._wake = wake

    def _take_step_request(self) -> bool:
        with self._lock:
            if self._step_requests > 0:
                self._step_requests -= 1
                return True
            return False

    def _emit(self, frame: Frame, now: float, *, force_slow: bool = False) -> None:
        try:
            self.listener.on_frame(frame)
        except Exception as error:  # a drawing bug must never stop the world
            self._report("on_frame", error)
        self.latest = frame
        if frame.time == 0.0 or (self._rtf_window and frame.time < self._rtf_window[-1][1]):
            self._rtf_window.clear()  # a reset: simulated time starts over
        if not frame.preview:
            self._rtf_window.append((now, frame.time))
        window = self._rtf_window
        if len(window) >= 2 and window[-1][0] > window[0][0]:
            self.achieved_rtf = (window[-1][1] - window[0][1]) / (window[-1][0] - window[0][0])
        else:
            self.achieved_rtf = 0.0
        if force_slow or self.paused or now - self._last_render >= 1.0 / self.render_hz:
            self._render(frame, now, force_slow=force_slow)

    def _render(self, frame: Frame, now: float, *, force_slow: bool = False) -> None:
        slow = force_slow or self.paused or now - self._last_slow >= 1.0 / self.plot_hz
        try:
            self.listener.on_render(frame, slow_parts=slow)
        except Exception as error:
            self._report("on_render", error)
        self.frames_rendered += 1
        self._last_render = now
        if slow:
            self._last_slow = now

    def _report(self, where: str, error: BaseException) -> None:
        self.listener_errors += 1
        if self.on_error is not None:
            self.on_error(where, error)

    def poll(self, now: float) -> float:
        """Do what is due at ``now`` (perf_counter seconds); returns when this runner is next due."""
        if self.latest is None:
            frame = self.simulation.step()
            self._emit(frame, now, force_slow=True)
            self._next_tick = now
            return now + frame.control_period / self.speed
        if self.paused:
            self._rtf_window.clear()
            self.achieved_rtf = 0.0
            if self._take_step_request():
                self.settled = False
                self._emit(self.simulation.step(), now)
                return now
            if self.simulation.has_pending:  # edits while paused show at once
                self._emit(self.simulation.preview(), now, force_slow=True)
                return now
            self.settled = True
            if now - self._last_render >= 1.0 / PAUSED_REDRAW_HZ:
                self._render(self.latest, now)
            self._next_tick = now
            return now + 1.0 / PAUSED_REDRAW_HZ
        if now < self._next_tick:
            return self._next_tick
        frame = self.simulation.step()
        self._emit(frame, now)
        self._next_tick += frame.control_period / self.speed
        if self._next_tick < now - MAX_LAG:
            self._next_tick = now
        return self._next_tick


class RunnerThread:
    """One thread that drives one or several runners, sleeping until the earliest is due."""

    def __init__(self, name: str = "khepera-lab-runner") -> None:
        self.name = name
        self._runners: list[Runner] = []
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def add(self, runner: Runner) -> Runner:
        runner.attach(self._wake.set)
        with self._lock:
            self._runners.append(runner)
        self._wake.set()
        return runner

    def remove(self, runner: Runner) -> None:
        with self._lock:
            if runner in self._runners:
                self._runners.remove(runner)
        runner.attach(lambda: None)

    @property
    def runners(self) -> tuple[Runner, ...]:
        with self._lock:
            return tuple(self._runners)

    def start(self) -> RunnerThread:
        self._thread = threading.Thread(target=self._run_guarded, name=self.name, daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run_guarded(self) -> None:
        try:
            self._run()
        except BaseException as error:  # a simulation that cannot step: reported, never silent
            self.error = error
            raise

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.perf_counter()
            due = now + 0.05
            for runner in self.runners:
                due = min(due, runner.poll(now))
            delay = due - time.perf_counter()
            if delay > 0:
                self._wake.wait(delay)
                self._wake.clear()
