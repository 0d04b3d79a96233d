"""Worlds stepped in worker processes: a :class:`WorldPool` of processes, each hosting many worlds.

One Python process cannot step 40 sandboxes and draw them at real time on a 2-core laptop: every world
and all the drawing share one GIL. A pool moves the stepping out: each worker process runs a
:class:`~khepera_lab.sim.runner.RunnerThread` over the Runners of the worlds it hosts, and the process
that draws (the lab) holds a :class:`RemoteRunner` per world, with the Runner's face (play, pause,
step, reset, speed, submit, latest, the achieved real-time factor), so the lab cannot tell it from a
Runner of its own. The :class:`~khepera_lab.sim.frame.Frame` stays the contract: the worker sends each
frame and each drawing request to the lab; commands go the other way.

Transport: one ``multiprocessing.connection`` over a Unix socket per worker (a plain process, see
:func:`_start_worker`), carrying
pickled tuples. A frame is sent without the fields that did not change since the world's previous frame
(the scenario, names, controller settings, faults, obstacles); the lab fills them from the one before.
Measured (``benchmarks/classroom.py`` and the README): about 1.2 kB and 60 µs of the lab's time to
receive one such frame, against 5 kB and 140 µs for the whole frame, so at 41 worlds × 20 frames/s the
lab spends about 5 % of a core receiving; shared memory would save part of that at the cost of a
fixed-size frame layout, and Ray actors are the choice only when the worlds live on other machines.

Faults: a worker that dies (killed, out of memory, a crash in native code) is replaced; each world it
hosted is started again on a live worker from its last layout (the robots at their start), and its
``on_restart`` callback is told. A worker that has become idle after hosting ``recycle_after`` worlds is
replaced by a fresh one, so that the memory those worlds took goes back to the system.

Threads (lab side): any thread may steer a RemoteRunner; one reader thread per worker delivers its frames
to the listeners, in order. One writer per world: only its worker's RunnerThread steps it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import secrets
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection, Listener
from typing import Any

from khepera_lab.model.scenario import Scenario
from khepera_lab.sim.commands import Command, Reset, precheck
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.interaction import live_scenario
from khepera_lab.sim.runner import FrameListener

SHARED_FIELDS = ("scenario", "names", "roles", "controllers", "controller_configs", "faults", "obstacles")
"""Frame fields a worker sends only when they changed since the world's previous frame."""
BATCH_FRAMES = 16
"""A worker sends a world's frames at its drawing requests, or once this many are waiting."""
RECYCLE_AFTER = 4
"""A worker that has hosted this many worlds is replaced once it hosts none (its memory goes back)."""
RESTARTED = "its worker process stopped; it was started again from its last layout"
HANG_SECONDS = 5.0
"""A worker hosting worlds that has sent nothing for this long is stuck (a controller that never returns,
a stopped process): it is killed, and its worlds start again elsewhere. A running world reports at every
drawing, a paused one twice a second."""
START_TIMEOUT = 60.0
"""Seconds a new worker may take to report that it is ready."""


@dataclasses.dataclass(frozen=True)
class RunnerState:
    """What a worker reports of one of its Runners with each batch of frames."""

    paused: bool
    settled: bool
    achieved_rtf: float
    frames_rendered: int
    falling_behind: bool
    handled: int
    """How many of this world's steering messages the worker had taken when it sent this."""


class RemoteRunner:
    """A Runner whose Simulation steps in a worker process of a :class:`WorldPool`; see the module
    docstring. Its methods are safe from any thread and never wait for the worker."""

    def __init__(
        self,
        pool: WorldPool,
        world_id: int,
        scenario: Scenario,
        listener: FrameListener,
        *,
        speed: float,
        paused: bool,
        render_hz: float,
        plot_hz: float,
        on_restart: Callable[[str], None] | None,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number, got {speed}")
        self.pool = pool
        self.world_id = world_id
        self.listener = listener
        self.scenario = scenario
        """The scenario the world runs (after a reset into another one, that one)."""
        self.speed = float(speed)
        self.paused = paused
        self.render_hz, self.plot_hz = render_hz, plot_hz
        self.on_restart = on_restart
        self.latest: Frame | None = None
        self.commands_submitted = 0
        self.listener_errors = 0
        self.restarts = 0
        self.exclusive = False
        """Whether it gets a worker of its own (see :meth:`WorldPool.open`)."""
        self.worker: _Worker | None = None
        self._state = RunnerState(paused, False, 0.0, 0, False, 0)
        self._sent = 0
        self._previous: Frame | None = None
        self._closed = False
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ steering (any thread)
    def submit(self, command: Command) -> None:
        """Queue a command for the next step (raises CommandError at once for plainly bad values)."""
        precheck(command, self.scenario)
        self.commands_submitted += 1
        self._send("submit", command)

    def play(self) -> None:
        self.paused = False
        self._send("play")

    def pause(self) -> None:
        self.paused = True
        self._send("pause")

    def request_step(self) -> None:
        self.paused = True
        self._send("step")

    def reset(self, scenario: Scenario | None = None) -> None:
        """Start the current (or the given) scenario over (counted as a command, as Runner.reset)."""
        precheck(Reset(scenario), self.scenario)
        self.commands_submitted += 1
        self._send("reset", scenario)

    def request_redraw(self) -> None:
        self._send("redraw")

    def set_speed(self, speed: float) -> None:
        if math.isfinite(speed) and speed > 0:
            self.speed = float(speed)
            self._send("speed", self.speed)

    def close(self) -> None:
        """The world is gone: its worker drops it, and nothing more is delivered."""
        self._closed = True
        self.pool._close_world(self)

    # ------------------------------------------------------------------ reading (any thread)
    @property
    def settled(self) -> bool:
        """Paused, and the worker has taken every steering message and has no step in flight."""
        state = self._state
        return self.paused and state.settled and state.handled >= self._sent

    @property
    def achieved_rtf(self) -> float:
        return 0.0 if self.paused else self._state.achieved_rtf

    @property
    def frames_rendered(self) -> int:
        return self._state.frames_rendered

    @property
    def falling_behind(self) -> bool:
        return not self.paused and self._state.falling_behind

    @property
    def closed(self) -> bool:
        return self._closed

    # ------------------------------------------------------------------ the pool's side
    def _send(self, kind: str, *args: object) -> None:
        with self._lock:
            self._sent += 1
            worker = self.worker
        if worker is not None and not self._closed:
            worker.send((kind, self.world_id, *args))

    def _opening(self) -> tuple:
        """The message that starts this world on a worker."""
        return ("open", self.world_id, self.scenario, self.speed, self.paused, self.render_hz, self.plot_hz)

    def _deliver(self, packed: list[dict], render: bool | None, state: RunnerState, scenario: Scenario | None) -> None:
        """One batch from the worker (its reader thread): the frames in order, then a drawing if asked."""
        if self._closed:
            return
        if scenario is not None:
            self.scenario = scenario
        for fields in packed:
            frame = self._unpack(fields)
            try:
                self.listener.on_frame(frame)
            except Exception:  # a drawing bug must never stop the world
                self.listener_errors += 1
            self.latest = frame
        self._state = state
        if render is not None and self.latest is not None:
            try:
                self.listener.on_render(self.latest, slow_parts=render)
            except Exception:
                self.listener_errors += 1

    def _unpack(self, fields: dict) -> Frame:
        previous = self._previous
        for name in SHARED_FIELDS:
            if name not in fields:
                fields[name] = self.scenario if name == "scenario" else getattr(previous, name)
        frame = Frame(**fields)
        self._previous = frame
        return frame

    def _orphaned(self) -> None:
        """Its worker died: it starts again, in a new Simulation whose counts start over, from its last
        layout (called before it is placed on another worker)."""
        frame = self.latest
        if frame is not None:
            self.scenario = live_scenario(frame, robots_at="start")
        with self._lock:
            self.worker = None
            self._previous = None
            self.commands_submitted = 0
            self._sent = 0
            self._state = RunnerState(self.paused, False, 0.0, self._state.frames_rendered, False, 0)

    def _restarted(self, why: str) -> None:
        """Placed on a live worker again: tell its owner."""
        self.restarts += 1
        if self.on_restart is not None:
            try:
                self.on_restart(why)
            except Exception:
                self.listener_errors += 1


def _start_worker(index: int) -> tuple[Connection, subprocess.Popen]:
    """A new worker process and its connection (a Unix socket with a one-time key, given on its stdin).

    A plain ``python -m`` process, not a multiprocessing child: spawn re-runs the lab's main module in
    every worker (a user's script without a ``__main__`` guard would start a lab per worker), and fork
    is unsafe in a process with threads."""
    key = secrets.token_bytes(32)
    listener = Listener(family="AF_UNIX", authkey=key)
    process = subprocess.Popen(
        [sys.executable, "-m", "khepera_lab.sim._world_worker"], stdin=subprocess.PIPE, close_fds=True
    )
    accepted: list[Connection] = []
    try:
        assert process.stdin is not None
        process.stdin.write(json.dumps({"address": listener.address, "key": key.hex()}).encode() + b"\n")
        process.stdin.close()
        waiter = threading.Thread(target=lambda: accepted.append(listener.accept()), daemon=True)
        waiter.start()
        waiter.join(START_TIMEOUT)
    except (OSError, EOFError):
        pass
    finally:
        listener.close()
    if not accepted or not accepted[0].poll(START_TIMEOUT) or accepted[0].recv() != ("ready",):
        process.kill()
        raise RuntimeError(f"world worker {index} did not start within {START_TIMEOUT:.0f} s")
    return accepted[0], process


class _Worker:
    """One worker process, its pipe, and the reader thread that delivers its frames (lab side)."""

    def __init__(self, pool: WorldPool, index: int) -> None:
        self.pool = pool
        self.index = index
        self.worlds: dict[int, RemoteRunner] = {}
        self.hosted = 0
        """Worlds it has been given since it started."""
        self.alive = True
        self.retiring = False
        """Idle and about to be replaced by a fresh process (given a world only when no other can take it)."""
        self._send_lock = threading.Lock()
        self.connection, self.process = _start_worker(index)
        self.last_heard = time.monotonic()
        self.reader = threading.Thread(target=self._read, name=f"khepera-lab-worlds-{index}-reader", daemon=True)
        self.reader.start()

    @property
    def pid(self) -> int:
        return self.process.pid

    def send(self, message: tuple) -> None:
        with self._send_lock:
            if not self.alive:
                return
            with contextlib.suppress(OSError, ValueError):  # it died: its reader tells the pool
                self.connection.send(message)

    def _read(self) -> None:
        while True:
            try:
                message = self.connection.recv()
            except (EOFError, OSError):
                break
            self.last_heard = time.monotonic()
            kind, world_id, *rest = message
            runner = self.worlds.get(world_id)
            if runner is not None and kind == "frames" and runner.worker is self:
                try:
                    runner._deliver(*rest)
                except Exception:  # a malformed batch must not end the reader (the worker lives on)
                    runner.listener_errors += 1
        self.alive = False
        self.pool._worker_gone(self)

    def stop(self, timeout: float = 5.0) -> None:
        """End the process (asked to stop, then killed if it does not)."""
        self.send(("stop", -1))
        try:
            self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout)
        with self._send_lock:
            self.alive = False
            self.connection.close()


class WorldPool:
    """``workers`` processes stepping worlds for one lab (see the module docstring)."""

    def __init__(
        self, workers: int | None = None, *, recycle_after: int = RECYCLE_AFTER, hang_seconds: float = HANG_SECONDS
    ) -> None:
        count = os.cpu_count() or 1 if workers is None else workers
        if not (isinstance(count, int) and 1 <= count <= 64):
            raise ValueError(f"world workers must be a whole number from 1 to 64, got {workers!r}")
        self.recycle_after = recycle_after
        self.replaced = 0
        """Workers started again after one died."""
        self.recycled = 0
        """Idle workers replaced to give their memory back."""
        self._lock = threading.RLock()
        self._next_id = 0
        self._closing = False
        self.hang_seconds = hang_seconds
        self.hung = 0
        """Workers killed because they had stopped answering."""
        self.workers: list[_Worker] = [_Worker(self, index) for index in range(count)]
        self._stopped = threading.Event()
        threading.Thread(target=self._watch, name="khepera-lab-worlds-watchdog", daemon=True).start()

    def _watch(self) -> None:
        """Kill a worker that hosts worlds and has gone silent (its reader then restarts its worlds)."""
        while not self._stopped.wait(min(0.5, self.hang_seconds / 4)):
            now = time.monotonic()
            with self._lock:
                stuck = [w for w in self.workers if w.alive and w.worlds and now - w.last_heard > self.hang_seconds]
            for worker in stuck:
                self.hung += 1
                with contextlib.suppress(OSError):
                    worker.process.kill()

    def open(
        self,
        scenario: Scenario,
        listener: FrameListener,
        *,
        speed: float = 1.0,
        paused: bool = False,
        render_hz: float = 30.0,
        plot_hz: float = 2.0,
        on_restart: Callable[[str], None] | None = None,
        exclusive: bool = False,
    ) -> RemoteRunner:
        """Start a world on the least loaded worker; its frames go to ``listener`` (from a reader thread).
        An ``exclusive`` world (the lab's class world) gets a worker of its own while the pool has more
        than one: a sandbox whose worker dies then never takes the teacher's world with it."""
        with self._lock:
            world_id = self._next_id
            self._next_id += 1
            runner = RemoteRunner(
                self, world_id, scenario, listener, speed=speed, paused=paused, render_hz=render_hz,
                plot_hz=plot_hz, on_restart=on_restart,
            )
            runner.exclusive = exclusive
            self._place(runner)
        return runner

    def _place(self, runner: RemoteRunner) -> None:
        live = [w for w in self.workers if w.alive]
        ready = [w for w in live if not w.retiring] or live
        if runner.exclusive:
            ready = [w for w in ready if not w.worlds] or ready
        else:
            ready = [w for w in ready if not any(r.exclusive for r in w.worlds.values())] or ready
        worker = min(ready, key=lambda w: len(w.worlds))
        worker.retiring = False
        if not worker.worlds:
            worker.last_heard = time.monotonic()  # silent until now because it had nothing to say
        worker.worlds[runner.world_id] = runner
        worker.hosted += 1
        runner.worker = worker
        worker.send(runner._opening())

    def _close_world(self, runner: RemoteRunner) -> None:
        with self._lock:
            worker = runner.worker
            if worker is None or worker.worlds.pop(runner.world_id, None) is None:
                return
            worker.send(("close", runner.world_id))
            retire = not worker.worlds and worker.hosted >= self.recycle_after and not self._closing
            if retire:
                worker.retiring = True
        if retire:
            threading.Thread(target=self._recycle, args=(worker,), name="khepera-lab-recycle", daemon=True).start()

    def _recycle(self, worker: _Worker) -> None:
        """Replace an idle worker by a fresh process (off the caller's thread: starting one takes a second)."""
        fresh = _Worker(self, worker.index)
        with self._lock:
            if self._closing or worker not in self.workers or worker.worlds:
                fresh.stop()  # it was given a world meanwhile, or the pool is closing: keep things as they are
                worker.retiring = False
                return
            self.workers[self.workers.index(worker)] = fresh
            worker.alive = False  # its pipe closing is a retirement, not a death to mend
            self.recycled += 1
        worker.stop()

    def _worker_gone(self, worker: _Worker) -> None:
        """A worker's pipe closed: unless the pool stopped or retired it, its worlds start again at once
        on the live workers (or on its replacement when none is left), and a new process takes its place."""
        with self._lock:
            if self._closing or worker not in self.workers:
                return
            orphans = [runner for runner in worker.worlds.values() if not runner.closed]
            worker.worlds.clear()
            for runner in orphans:
                runner._orphaned()
            # At once on a live worker, but never onto an exclusive world's: the class world must not
            # pay for a sandbox worker's death (they wait the second its replacement takes to start).
            if any(w.alive and not any(r.exclusive for r in w.worlds.values()) for w in self.workers):
                for runner in orphans:
                    self._place(runner)
                    runner._restarted(RESTARTED)
                orphans = []
        fresh = _Worker(self, worker.index)
        with self._lock:
            if self._closing:
                fresh.stop()
                return
            self.workers[self.workers.index(worker)] = fresh
            self.replaced += 1
            for runner in orphans:
                if not runner.closed:
                    self._place(runner)
                    runner._restarted(RESTARTED)

    def close(self) -> None:
        """Stop every worker (their worlds end)."""
        self._stopped.set()
        with self._lock:
            self._closing = True
            workers = list(self.workers)
        for worker in workers:
            worker.stop()


# ---------------------------------------------------------------------------- the worker process
class _Shipper:
    """A Runner's listener in the worker: packs its frames and sends them at its drawing requests."""

    def __init__(self, world_id: int, send: Callable[[tuple], None]) -> None:
        self.world_id = world_id
        self.send = send
        self.runner: Any = None
        self.handled = 0
        self._waiting: list[dict] = []
        self._previous: Frame | None = None
        self._scenario: Scenario | None = None

    def on_frame(self, frame: Frame) -> None:
        fields = {f.name: getattr(frame, f.name) for f in dataclasses.fields(frame)}
        previous = self._previous
        if previous is not None:
            for name in SHARED_FIELDS:
                value = fields[name]
                if value is getattr(previous, name) or value == getattr(previous, name):
                    del fields[name]
        fields.pop("scenario", None)  # sent on its own, when it changes
        self._previous = frame
        self._waiting.append(fields)
        if len(self._waiting) >= BATCH_FRAMES:
            self.flush(None)

    def on_render(self, frame: Frame, *, slow_parts: bool) -> None:
        self.flush(slow_parts)

    def flush(self, render: bool | None) -> None:
        runner = self.runner
        scenario = runner.simulation.scenario
        changed = scenario if scenario is not self._scenario else None
        self._scenario = scenario
        state = RunnerState(
            runner.paused,
            runner.settled,
            runner.achieved_rtf,
            runner.frames_rendered + (1 if render is not None else 0),
            runner.falling_behind,
            self.handled,
        )
        waiting, self._waiting = self._waiting, []
        self.send(("frames", self.world_id, waiting, render, state, changed))


def serve_worlds(connection: Connection) -> None:
    """A worker process's main: host the worlds the lab opens, until told to stop or the lab goes."""
    from khepera_lab.sim.runner import Runner, RunnerThread
    from khepera_lab.sim.simulation import Simulation

    lock = threading.Lock()

    def send(message: tuple) -> None:
        with lock, contextlib.suppress(OSError, ValueError):  # the lab has gone
            connection.send(message)

    thread = RunnerThread("khepera-lab-worker").start()
    worlds: dict[int, tuple[Runner, _Shipper]] = {}
    send(("ready",))
    while True:
        try:
            kind, world_id, *args = connection.recv()
        except (EOFError, OSError):
            break  # the lab has gone
        if kind == "stop":
            break
        if kind == "open":
            scenario, speed, paused, render_hz, plot_hz = args
            shipper = _Shipper(world_id, send)
            runner = Runner(
                Simulation(scenario), shipper, speed=speed, paused=paused, render_hz=render_hz, plot_hz=plot_hz
            )
            shipper.runner = runner
            worlds[world_id] = (runner, shipper)
            thread.add(runner)
            continue
        if world_id not in worlds:
            continue
        runner, shipper = worlds[world_id]
        shipper.handled += 1
        if kind == "close":
            thread.remove(runner)
            del worlds[world_id]
        elif kind == "submit":
            with contextlib.suppress(Exception):  # checked in the lab already; a late refusal must not kill it
                runner.submit(args[0])
        elif kind == "play":
            runner.play()
        elif kind == "pause":
            runner.pause()
            runner.request_redraw()  # report the pause once settled
        elif kind == "step":
            runner.request_step()
        elif kind == "reset":
            runner.reset(args[0])
        elif kind == "redraw":
            runner.request_redraw()
        elif kind == "speed":
            runner.set_speed(args[0])
    thread.stop()
    time.sleep(0)  # let the runner thread see the stop before the process exits
