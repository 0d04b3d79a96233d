"""Worlds stepped in worker processes (issue 21, :mod:`khepera_lab.sim.pool`): real worker processes on
this machine, their frames against an in-process Simulation, commands, a SIGKILLed worker, recycling."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from khepera_lab.model.scenario import load_scenario
from khepera_lab.sim.commands import CommandError, SetCooperative, SetTarget
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.pool import RESTARTED, WorldPool
from khepera_lab.sim.simulation import Simulation

from .helpers import wait_for


class Listener:
    """Keeps every frame a world delivers, with the wall time it came (a LabWorld's part, headless)."""

    def __init__(self) -> None:
        self.frames: list[Frame] = []
        self.arrived: list[float] = []
        self.renders = 0
        self._lock = threading.Lock()

    def on_frame(self, frame: Frame) -> None:
        with self._lock:
            self.frames.append(frame)
            self.arrived.append(time.monotonic())

    def on_render(self, frame: Frame, *, slow_parts: bool) -> None:
        self.renders += 1

    def count(self) -> int:
        with self._lock:
            return len(self.frames)


@pytest.fixture
def pool() -> Iterator[WorldPool]:
    running = WorldPool(2, recycle_after=3)
    yield running
    running.close()


def test_a_world_in_a_worker_makes_the_frames_of_one_in_this_process(pool: WorldPool) -> None:
    scenario = load_scenario("obstacles")
    listener = Listener()
    runner = pool.open(scenario, listener, paused=True)
    for _ in range(40):
        runner.request_step()
    wait_for(lambda: listener.count() >= 41, what="41 frames (the first and 40 steps)")
    here = Simulation(scenario)
    expected = [here.step() for _ in range(41)]
    for got, want in zip(listener.frames, expected, strict=True):
        assert got.time == want.time and got.names == want.names and got.scenario == scenario
        assert np.array_equal(got.poses, want.poses) and np.array_equal(got.ir_raw, want.ir_raw)
        assert got.controller_configs == want.controller_configs and got.obstacles == want.obstacles
    wait_for(lambda: runner.settled, what="the paused world to settle")


def test_commands_reach_the_worker_and_plainly_bad_ones_are_refused_at_once(pool: WorldPool) -> None:
    listener = Listener()
    runner = pool.open(load_scenario("formation"), listener, speed=4.0)
    with pytest.raises(CommandError):
        runner.submit(SetTarget(float("nan"), 0.0))
    runner.submit(SetCooperative(True))
    runner.submit(SetTarget(0.5, -0.5))
    wait_for(lambda: listener.frames and listener.frames[-1].cooperative, what="cooperation on in the worker")
    wait_for(lambda: listener.frames[-1].goal == (0.5, -0.5), what="the new target")
    assert listener.frames[-1].commands_applied == runner.commands_submitted == 2
    runner.reset(load_scenario("single"))
    wait_for(lambda: runner.scenario.name == "single", what="the reset into another scenario")
    wait_for(lambda: listener.frames[-1].names == ("robot",), what="a frame of the new scenario")
    assert listener.frames[-1].scenario.name == "single"
    runner.pause()
    wait_for(lambda: runner.settled, what="the pause to settle")
    settled_at = listener.count()
    runner.set_speed(8.0)
    assert runner.speed == 8.0 and runner.achieved_rtf == 0.0
    time.sleep(0.3)  # a paused world delivers no new step frames (a fixed window: nothing to await)
    assert all(f.time == listener.frames[settled_at - 1].time for f in listener.frames[settled_at:])


def test_a_killed_worker_s_worlds_are_back_within_2_s_and_the_others_run_on(pool: WorldPool) -> None:
    teacher = Listener()
    class_world = pool.open(load_scenario("formation"), teacher, exclusive=True)
    restarts: list[str] = []
    students = [Listener() for _ in range(3)]
    sandboxes = [pool.open(load_scenario("obstacles"), s, on_restart=restarts.append) for s in students]
    assert all(s.worker is not class_world.worker for s in sandboxes)  # the class world's worker is its own
    victim = sandboxes[0].worker
    assert victim is not None and all(s.worker is victim for s in sandboxes)
    wait_for(lambda: all(s.count() > 20 for s in students), what="the sandboxes to run")
    before = [s.count() for s in students]
    teacher_before = teacher.count()
    killed = time.monotonic()
    os.kill(victim.pid, signal.SIGKILL)
    for student, count in zip(students, before, strict=True):
        wait_for(lambda s=student, c=count: s.count() > c + 1, what="the sandbox back")
        first = next(i for i in range(count, student.count()) if student.frames[i].time <= 0.1)  # a new run
        back = student.arrived[first]
        assert back - killed < 2.0, f"back {back - killed:.2f} s after the kill"
    assert restarts == [RESTARTED] * 3
    assert all(s.restarts == 1 and s.worker is not victim for s in sandboxes)
    # The teacher's world went on as if nothing happened: no restart, time never went back, no gap.
    wait_for(lambda: teacher.count() > teacher_before + 20, what="the class world to run on")
    assert class_world.restarts == 0
    times = [f.time for f in teacher.frames]
    assert times == sorted(times)
    assert max(np.diff(teacher.arrived[teacher_before - 1 :])) < 0.5
    wait_for(lambda: pool.replaced == 1 and all(w.alive for w in pool.workers), what="the worker replaced")
    assert victim.pid not in {w.pid for w in pool.workers}


def test_an_idle_worker_that_hosted_many_worlds_is_replaced_by_a_fresh_process(pool: WorldPool) -> None:
    worlds = [pool.open(load_scenario("single"), Listener()) for _ in range(6)]
    old = {w.pid for w in pool.workers}
    for world in worlds:
        world.close()
    wait_for(lambda: pool.recycled == 2, what="both idle workers recycled")
    wait_for(lambda: all(w.alive for w in pool.workers), what="their replacements")
    assert not old & {w.pid for w in pool.workers}
    listener = Listener()
    pool.open(load_scenario("single"), listener)
    wait_for(lambda: listener.count() > 5, what="a world on a fresh worker")


def test_a_pool_refuses_a_bad_size() -> None:
    for bad in (0, -1, 65, 2.5, "2"):
        with pytest.raises(ValueError, match="world workers"):
            WorldPool(bad)  # type: ignore[arg-type]


def test_a_worker_that_stops_answering_is_killed_and_its_worlds_start_again() -> None:
    """A stuck worker (SIGSTOP: alive, answering nothing, as with a controller that never returns)."""
    pool = WorldPool(2, hang_seconds=1.0)
    try:
        listener = Listener()
        restarts: list[str] = []
        runner = pool.open(load_scenario("single"), listener, on_restart=restarts.append)
        wait_for(lambda: listener.count() > 5, what="the world to run")
        stuck = runner.worker
        assert stuck is not None
        os.kill(stuck.pid, signal.SIGSTOP)
        stopped = time.monotonic()
        wait_for(lambda: restarts == [RESTARTED], what="the stuck worker's world restarted")
        count = listener.count()
        wait_for(lambda: listener.count() > count + 3, what="the world stepping again")
        assert pool.hung == 1 and runner.worker is not stuck
        assert time.monotonic() - stopped < 1.0 + 2.0  # the hang bound, then back within 2 s
        wait_for(lambda: stuck.process.poll() is not None, what="the stuck process killed")
    finally:
        pool.close()


def test_steering_while_a_world_waits_for_a_new_worker_is_kept_and_new_worlds_wait_too() -> None:
    """One worker, killed: until its replacement has started, a command, a pause and a new world wait;
    then they all reach it (nothing lost, counts right, the pause settles)."""
    pool = WorldPool(1)
    try:
        listener = Listener()
        runner = pool.open(load_scenario("formation"), listener)
        wait_for(lambda: listener.count() > 5, what="the world to run")
        victim = runner.worker
        assert victim is not None
        os.kill(victim.pid, signal.SIGKILL)
        wait_for(lambda: runner.worker is not victim, what="the world without its worker")
        runner.submit(SetCooperative(True))
        runner.pause()
        late = Listener()
        pool.open(load_scenario("single"), late)  # no live worker now: it waits for the new one
        wait_for(lambda: runner.restarts == 1, what="the world started again")
        wait_for(lambda: listener.frames[-1].cooperative, what="the command that waited")
        wait_for(lambda: runner.settled, what="the pause that waited to settle")
        assert runner.commands_submitted == 1 == listener.frames[-1].commands_applied
        wait_for(lambda: late.count() > 3, what="the world opened while no worker was alive")
        assert pool.replaced == 1
    finally:
        pool.close()
