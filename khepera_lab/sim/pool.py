"""Worlds stepped in worker processes: a :class:`WorldPool` of processes, each hosting many worlds.

One Python process cannot step 40 sandboxes and draw them at real time on a 2-core laptop: every world
and all the drawing share one GIL. A pool moves the stepping out: each worker process runs a
:class:`~khepera_lab.sim.runner.RunnerThread` over the Runners of the worlds it hosts, and the process
that draws (the lab) holds a :class:`RemoteRunner` per world, with the Runner's face (play, pause,
step, reset, speed, submit, latest, the achieved real-time factor), so the lab cannot tell it from a
Runner of its own. The :class:`~khepera_lab.sim.frame.Frame` stays the contract: the worker sends each
frame and each drawing request to the lab; commands go the other way.

Transport: one ``multiprocessing.connection`` over a Unix socket per worker (a plain process, see
:func:`_start_worker`), carrying pickled tuples. A frame is sent without the fields that did not change
since the world's previous frame (the scenario, names, controller settings, faults, obstacles); the lab
fills them from the one before. Measured on the ``obstacles`` scenario: 2.6 kB and 80 + 70 µs to pickle
and unpickle such a frame, against 5.1 kB and 140 + 140 µs for the whole frame; shared memory would save
part of that at the cost of a fixed frame layout, and Ray actors are the choice only when the worlds live
on other machines (README, "Performance").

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

SHARED_FIELDS = ("names", "roles", "controllers", "controller_configs", "faults", "obstacles")
"""Frame fields a worker sends only when they changed since the world's previous frame (and the scenario,
only with the first frame of each)."""
WAIT_FOR_A_WORKER = ("submit", "reset", "step")
"""Steering that waits while a world has no worker (the rest is in its ``open``)."""
RESTARTS_RUNNING = 2
"""A world started again this many times after its worker died starts paused from then on."""
FRAME_FIELDS = tuple(field.name for field in dataclasses.fields(Frame))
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
        exclusive: bool = False,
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
        self.exclusive = exclusive
        """Whether it gets a worker of its own (see :meth:`WorldPool.open`)."""
        self.worker: _Worker | None = None
        self._state = RunnerState(paused, False, 0.0, 0, False, 0)
        self._sent = 0
        self._pending: list[tuple[str, tuple]] = []
        self._previous: Frame | None = None
        self._closed = False
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ steering (any thread)
    def submit(self, command: Command) -> None:
        """Queue a command for the next step (raises CommandError at once for plainly bad values)."""
        precheck(command, self.scenario)
        self._send("submit", command, counted=True)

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
        self._send("reset", scenario, counted=True)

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
    def _send(self, kind: str, *args: object, counted: bool = False) -> None:
        """Send a steering message to the worker (under this runner's lock, so that it follows the world's
        ``open``). Between a worker's death and the world's new start, commands and steps wait and are
        sent after the ``open``; play, pause and speed are in the ``open`` itself."""
        with self._lock:
            if self._closed:
                return
            if counted:
                self.commands_submitted += 1
            if self.worker is None:
                if kind in WAIT_FOR_A_WORKER:
                    self._pending.append((kind, args))
                return
            self._sent += 1
            self.worker.send((kind, self.world_id, *args))

    def _attach(self, worker: _Worker) -> None:
        """Start on ``worker`` (the pool's lock held): the ``open``, then what waited for it."""
        with self._lock:
            self.worker = worker
            worker.send(self._opening())
            for kind, args in self._pending:
                self._sent += 1
                worker.send((kind, self.world_id, *args))
            self._pending.clear()

    def _refused(self) -> None:
        """The worker refused a command the lab had passed (its scenario had changed meanwhile)."""
        with self._lock:
            self.commands_submitted = max(0, self.commands_submitted - 1)

    def _opening(self) -> tuple:
        """The message that starts this world on a worker."""
        return ("open", self.world_id, self.scenario, self.speed, self.paused, self.render_hz, self.plot_hz)

    def _deliver(self, packed: list[dict], render: bool | None, state: RunnerState) -> None:
        """One batch from the worker (its reader thread): the frames in order, then a drawing if asked."""
        if self._closed:
            return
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
        if "scenario" in fields:  # sent with the first frame of a scenario
            self.scenario = fields["scenario"]
        else:
            fields["scenario"] = self.scenario
        for name in SHARED_FIELDS:
            if name not in fields:
                fields[name] = getattr(previous, name)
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
            self._pending.clear()
            if self.restarts >= RESTARTS_RUNNING:
                self.paused = True  # it keeps taking workers down: it waits for someone to press Play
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
    try:
        ready = bool(accepted) and accepted[0].poll(START_TIMEOUT) and accepted[0].recv() == ("ready",)
    except (OSError, EOFError):
        ready = False
    if not ready:
        for connection in accepted:
            connection.close()
        process.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(5.0)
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
            if runner is None or runner.worker is not self:
                continue
            if kind == "refused":
                runner._refused()
                continue
            try:
                runner._deliver(*rest)
            except Exception:  # a malformed batch must not end the reader (the worker lives on)
                runner.listener_errors += 1
        self.alive = False
        self.pool._worker_gone(self)

    def stop(self, timeout: float = 5.0) -> None:
        """End the process (asked to stop, then killed if it does not)."""
        with self._send_lock, contextlib.suppress(OSError, ValueError):
            self.connection.send(("stop", -1))
        try:
            self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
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
        self._waiting: list[tuple[RemoteRunner, bool]] = []
        """Worlds with no live worker to go to (with whether they are restarting), placed on the next."""
        self.hang_seconds = hang_seconds
        self.hung = 0
        """Workers killed because they had stopped answering."""
        self.workers: list[_Worker] = []
        try:
            for index in range(count):
                self.workers.append(_Worker(self, index))
        except BaseException:
            for worker in self.workers:
                worker.stop()
            raise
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
        than one: a sandbox whose worker dies then never takes the teacher's world with it. With no live
        worker (one is starting again), the world starts on the next one."""
        with self._lock:
            world_id = self._next_id
            self._next_id += 1
            runner = RemoteRunner(
                self, world_id, scenario, listener, speed=speed, paused=paused, render_hz=render_hz,
                plot_hz=plot_hz, on_restart=on_restart, exclusive=exclusive,
            )
            self._place(runner)
        return runner

    def _place(self, runner: RemoteRunner, restarting: bool = False) -> None:
        """Start ``runner`` on a live worker (the lock held): an exclusive world on an empty one, any other
        away from exclusive worlds, both preferring workers that are not retiring; with none, it waits."""
        live = [w for w in self.workers if w.alive]
        if not live:
            self._waiting.append((runner, restarting))
            return
        if runner.exclusive:
            fitting = [w for w in live if not w.worlds] or live
        else:
            fitting = [w for w in live if not any(r.exclusive for r in w.worlds.values())] or live
        ready = [w for w in fitting if not w.retiring] or fitting
        worker = min(ready, key=lambda w: len(w.worlds))
        worker.retiring = False
        if not worker.worlds:
            worker.last_heard = time.monotonic()  # silent until now because it had nothing to say
        worker.worlds[runner.world_id] = runner
        worker.hosted += 1
        runner._attach(worker)
        if restarting:
            runner._restarted(RESTARTED)

    def _close_world(self, runner: RemoteRunner) -> None:
        with self._lock:
            self._waiting = [(r, again) for r, again in self._waiting if r is not runner]
            worker = runner.worker
            if worker is None or worker.worlds.pop(runner.world_id, None) is None:
                return
            worker.send(("close", runner.world_id))
            retire = not worker.worlds and worker.hosted >= self.recycle_after and not self._closing
            if retire:
                worker.retiring = True
        if retire:
            threading.Thread(target=self._recycle, args=(worker,), name="khepera-lab-recycle", daemon=True).start()

    def _spawn(self, index: int) -> _Worker | None:
        """A new worker (three tries a second apart), or None if none would start or the pool is closing."""
        for attempt in range(3):
            if self._closing:
                return None
            try:
                return _Worker(self, index)
            except (RuntimeError, OSError):
                if attempt < 2:
                    time.sleep(1.0)
        return None

    def _install(self, old: _Worker, fresh: _Worker) -> bool:
        """Put ``fresh`` in ``old``'s place (the lock held) and start the worlds waiting for a worker;
        False (and ``fresh`` is stopped) when the pool is closing or ``old`` is no longer in it."""
        if self._closing or old not in self.workers:
            threading.Thread(target=fresh.stop, daemon=True).start()
            return False
        self.workers[self.workers.index(old)] = fresh
        waiting, self._waiting = self._waiting, []
        for runner, restarting in waiting:
            if not runner.closed:
                self._place(runner, restarting)
        if not fresh.alive:  # it died before it was in the pool: its reader's report was ignored
            threading.Thread(target=self._worker_gone, args=(fresh,), daemon=True).start()
        return True

    def _recycle(self, worker: _Worker) -> None:
        """Replace an idle worker by a fresh process (off the caller's thread: starting one takes a second)."""
        fresh = self._spawn(worker.index)
        with self._lock:
            if fresh is None or worker.worlds or not worker.alive:
                # it was given a world meanwhile, died (its reader mends that), or no process would start
                worker.retiring = False
                if fresh is not None:
                    threading.Thread(target=fresh.stop, daemon=True).start()
                return
            if not self._install(worker, fresh):
                return
            self.recycled += 1
        worker.stop()  # no longer in the pool: its reader's end is not a death to mend

    def _worker_gone(self, worker: _Worker) -> None:
        """A worker's pipe closed: unless the pool stopped or retired it, its worlds start again at once
        on the live workers (never onto an exclusive world's: the class world must not pay for a sandbox
        worker's death; they wait the second its replacement takes), and a new process takes its place."""
        with self._lock:
            if self._closing or worker not in self.workers:
                return
            worker.alive = False
            orphans = [runner for runner in worker.worlds.values() if not runner.closed]
            worker.worlds.clear()
            for runner in orphans:
                runner._orphaned()
            others = [w for w in self.workers if w.alive and not any(r.exclusive for r in w.worlds.values())]
            for runner in orphans:
                if others or runner.exclusive:
                    self._place(runner, restarting=True)
                else:
                    self._waiting.append((runner, True))
        fresh = self._spawn(worker.index)
        if fresh is None:
            return  # the waiting worlds start when some worker does (none would start now)
        with self._lock:
            if self._install(worker, fresh):
                self.replaced += 1

    def close(self) -> None:
        """Stop every worker (their worlds end); a worker still starting is stopped once it has."""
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
        fields = {name: getattr(frame, name) for name in FRAME_FIELDS}
        previous = self._previous
        if previous is not None:
            for name in SHARED_FIELDS:
                value = fields[name]
                if value is getattr(previous, name) or value == getattr(previous, name):
                    del fields[name]
        scenario = fields.pop("scenario")
        if scenario is not self._scenario:  # with the first frame of each scenario only
            fields["scenario"] = self._scenario = scenario
        self._previous = frame
        self._waiting.append(fields)
        if len(self._waiting) >= BATCH_FRAMES:
            self.flush(None)

    def on_render(self, frame: Frame, *, slow_parts: bool) -> None:
        self.flush(slow_parts)

    def flush(self, render: bool | None) -> None:
        runner = self.runner
        state = RunnerState(
            runner.paused,
            runner.settled,
            runner.achieved_rtf,
            runner.frames_rendered + (1 if render is not None else 0),
            runner.falling_behind,
            self.handled,
        )
        waiting, self._waiting = self._waiting, []
        self.send(("frames", self.world_id, waiting, render, state))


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
    while thread.alive:  # a world whose step raised ended the thread: end, and the lab restarts the worlds
        try:
            if not connection.poll(0.5):
                continue
            kind, world_id, *args = connection.recv()
        except (EOFError, OSError):
            break  # the lab has gone
        if kind == "stop":
            break
        if kind == "open":
            scenario, speed, paused, render_hz, plot_hz = args
            shipper = _Shipper(world_id, send)
            try:
                simulation = Simulation(scenario)
            except Exception:  # a layout that cannot be built: the lab is told (as a refusal), the rest runs on
                send(("refused", world_id))
                continue
            runner = Runner(simulation, shipper, speed=speed, paused=paused, render_hz=render_hz, plot_hz=plot_hz)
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
            try:
                runner.submit(args[0])
            except Exception:  # checked in the lab already, against a scenario that has changed since
                send(("refused", world_id))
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
