"""The students' sandboxes: each a private world started from the class world, and the teacher's tools.

A :class:`Classroom` belongs to a :class:`~app.server.Lab` (what it needs of it: :class:`ClassHost`);
every method runs on viser's event loop. A sandbox is a :class:`~app.world.LabWorld` drawn only into its
student's scene (the class's nodes are hidden for that browser meanwhile), stepped by one shared
:class:`~khepera_lab.sim.runner.RunnerThread`; the lab hears its events and drags through the same hooks
as the class world's.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

from khepera_lab.sim.frame import Frame
from khepera_lab.sim.interaction import live_scenario
from khepera_lab.sim.pool import WorldPool
from khepera_lab.sim.runner import RunnerThread

from .controls import Client
from .loop import ViserLoop
from .notices import Notifier
from .session import Session, counted
from .world import LabWorld

CLASS_ROOT = "/class"
SANDBOX_ROOT = "/mine"
PUSHES = {"Push": "start", "Push current": "now"}
"""The teacher's two pushes: the class's layout with the robots at their start, or as they are now."""


class ClassHost(Protocol):
    """What the classroom needs of its lab."""

    loop: ViserLoop
    notices: Notifier
    sessions: dict[int, Session]
    class_world: LabWorld
    max_sandboxes: int
    pool: WorldPool | None
    sandboxes_per_address: int
    sandbox_render_hz: float
    plot_hz: float

    def on_world_events(self, world: LabWorld, frame: Frame) -> None:
        """A world's frame carried events (told to the browsers looking at it)."""
        ...

    def on_world_drag(
        self, world: LabWorld, what: str, x: float, y: float, yaw: float | None, client: Client
    ) -> None:
        """A browser dragged a gizmo of ``world`` (applied if that browser may change it)."""
        ...

    def scope_class_world(self, session: Session) -> None:
        """Send the class world to ``session``'s browser only while it shows it."""
        ...

    def on_world_restart(self, world: LabWorld, why: str) -> None:
        """A world's worker died and it was started again (its viewers are told)."""
        ...


class Classroom:
    """Opens, closes and frees the sandboxes of a lab; pushes, resets and pauses them for the teacher."""

    def __init__(self, lab: ClassHost) -> None:
        self.lab = lab
        self.sandboxes: dict[int, LabWorld] = {}
        self.thread = RunnerThread("khepera-lab-sandboxes")

    def open(self, session: Session) -> None:
        """A world of the student's own, from the class world's layout with its robots at their start
        (if the limits allow): a student starts the run, not its end. The teacher's "Push current"
        copies the class's state as it is now instead."""
        lab = self.lab
        if session.sandbox is not None or session.client.client_id not in lab.sessions:
            return
        if len(self.sandboxes) >= lab.max_sandboxes:
            lab.notices.notify(
                f"The class has {lab.max_sandboxes} sandboxes open, the most this lab allows; "
                "ask the teacher, or try again when one closes.",
                title="No sandbox free",
                clients=[session.client],
            )
            return
        owners = [lab.sessions.get(cid) for cid in self.sandboxes]
        mine = [owner for owner in owners if owner is not None and owner.address == session.address]
        if session.address is not None and len(mine) >= lab.sandboxes_per_address:
            allowed = lab.sandboxes_per_address
            lab.notices.notify(
                f"This computer already has {counted(len(mine), 'sandbox', 'sandboxes')} open, the most one "
                f"computer may have ({allowed}; the teacher sets it with --sandboxes-per-address); close "
                "the other tab's sandbox first.",
                title="No sandbox free",
                clients=[session.client],
            )
            return
        frame = lab.class_world.latest
        scenario = live_scenario(frame, robots_at="start") if frame is not None else lab.class_world.scenario
        client = session.client
        world = LabWorld(
            f"sandbox-{client.client_id}",
            scenario,
            client.scene,
            lab.loop,
            root=SANDBOX_ROOT,
            speed=lab.class_world.speed,
            paused=session.hidden,
            render_hz=lab.sandbox_render_hz,
            plot_hz=lab.plot_hz,
            on_event=lab.on_world_events,
            pool=lab.pool,
            on_restart=lab.on_world_restart,
        )
        world.scene.on_drag = lambda *drag: lab.on_world_drag(world, *drag)
        session.sandbox = world
        lab.scope_class_world(session)
        self.sandboxes[client.client_id] = world
        session.show_world(world)
        world.run_on(self.thread)

    def close(self, session: Session) -> None:
        """Back to the class: the sandbox is closed and its nodes removed."""
        world = session.sandbox
        if world is None:
            return
        self.sandboxes.pop(session.client.client_id, None)
        world.leave(self.thread)
        session.sandbox = None
        session.show_world(self.lab.class_world)
        world.close()
        self.lab.scope_class_world(session)
        self.lab.class_world.request_redraw()

    def forget(self, session: Session) -> None:
        """The student's browser has gone: stop its sandbox (its scene went with it). The lab hands the
        lesson's memory back once the last has gone (:func:`release_memory`)."""
        world = self.sandboxes.pop(session.client.client_id, None)
        if world is not None:
            world.leave(self.thread)
            world.detach()
        session.sandbox = None

    def teacher_action(self, action: str, session: Session) -> None:
        """Push the class's layout (robots at their start) or its current state into every sandbox,
        reset them all, or pause them all (``action``: a button of the panel's
        :data:`~app.panels.TEACHER_ACTIONS`)."""
        lab = self.lab
        frame = lab.class_world.latest
        worlds = list(self.sandboxes.items())
        if action in PUSHES and frame is not None:
            scenario = live_scenario(frame, robots_at=PUSHES[action])
            for _, world in worlds:
                world.reset(scenario)
            note = (
                "The teacher pushed the class's layout into your sandbox (robots at their start)."
                if PUSHES[action] == "start"
                else "The teacher pushed the class's world as it is now into your sandbox."
            )
        elif action == "Reset all":
            for _, world in worlds:
                world.reset()
            note = "The teacher reset every sandbox."
        elif action == "Pause all":
            for _, world in worlds:
                world.pause()
            note = "The teacher paused every sandbox."
        else:
            return
        students = [lab.sessions[cid].client for cid, _ in worlds if cid in lab.sessions]
        if students:
            lab.notices.notify(note, title="From the teacher", clients=students, info=True)
        lab.notices.notify(
            f"{action}: {counted(len(worlds), 'sandbox', 'sandboxes')}.", title="Classroom", clients=[session.client],
            info=True,
        )


LEAN_ALLOCATOR = {"PYTHONMALLOC": "malloc", "MALLOC_ARENA_MAX": "1"}
"""The allocator the lab's process runs on under glibc: Python's objects straight from glibc's malloc, in
one arena. Python's own small-object allocator keeps a 1 MiB arena while any object made during a lesson
lives in it, and a thread arena of glibc's gives back less to ``malloc_trim``; so after a lesson of 40
students the lab's process had grown 24.9 MB with the default allocator and 16.8 MB with this one (one
120-s run each of ``benchmarks/classroom.py``; the README's classroom section)."""
RELAUNCHED = "KHEPERA_LAB_RELAUNCHED"
"""Set in the environment of a lab restarted on :data:`LEAN_ALLOCATOR`, so that it restarts once at most."""


def lean_allocator_environment(environ: Mapping[str, str], libc: str) -> dict[str, str] | None:
    """The environment to restart the lab's process in, so that a lesson's memory can go back to the
    system (:data:`LEAN_ALLOCATOR`); None where that cannot help or was not wanted: the C library
    (``platform.libc_ver()[0]``) is not glibc, the user chose an allocator (``PYTHONMALLOC`` is set), or
    this process is the restarted one. A ``MALLOC_ARENA_MAX`` the user set is kept."""
    if libc != "glibc" or "PYTHONMALLOC" in environ or RELAUNCHED in environ:
        return None
    return {**LEAN_ALLOCATOR, **environ, RELAUNCHED: "1"}


def restart_on_lean_allocator() -> None:
    """Restart this process (same PID, same command line) on :data:`LEAN_ALLOCATOR` when
    :func:`lean_allocator_environment` says so; otherwise return at once."""
    import os
    import platform
    import sys

    environment = lean_allocator_environment(os.environ, platform.libc_ver()[0])
    if environment is None or not sys.executable:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], environment)


def release_memory() -> None:
    """Collect garbage and give freed heap pages back to the system (glibc's malloc_trim), so a server
    that ran a class of sandboxes shrinks again; elsewhere only the collection runs."""
    import contextlib
    import ctypes
    import gc

    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)
