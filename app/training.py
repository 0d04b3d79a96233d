"""Live training in the lab: the Training panel, the lab's trainings, and what the class sees of them.

:class:`LabTraining` (one per lab) owns the :class:`~khepera_lab.rl.live.TrainingJob` processes: at most
``workers`` at once (a later Start waits in a queue and the browser is told why), each in its own
process, so the simulation and viser threads keep drawing in real time. Every action (Start, Pause,
Stop, Try it, Use this policy, Download) is posted to viser's loop and authorised there, when it acts:
in a classroom only a teacher trains; on a single-user ``serve`` anyone does.

What the class sees: the learning curve (each episode's return, its running mean and success) in the
teacher's plots, the control surfaces of the newest snapshot in the class world (the same 3D surfaces
the View shows, redrawn at every snapshot), the evaluation line (the snapshot's median total IAE on the
validation layouts against Villela's), and, with **Try it**, the snapshot driving the class world's
robots of the trained role. **Use this policy** copies the kept actor's folder into the lab's policies
and adds it to every Leader/Followers dropdown; **Download** sends the folder as ``khepera-lab train``
writes it, zipped.
"""

from __future__ import annotations

import io
import math
import re
import shutil
import tempfile
import time
import zipfile
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import viser
import viser.uplot

from khepera_lab.controllers.ddpg import check_role, load_policy
from khepera_lab.model.scenario import DDPGControllerConfig
from khepera_lab.model.validation import one_line
from khepera_lab.rl.live import (
    LESSON_STEPS,
    MAX_LESSON_STEPS,
    PAPER_WEIGHTS,
    SHAPED_WEIGHTS,
    WEIGHT_RANGE,
    Snapshot,
    TrainingJob,
    lesson_settings,
    reward_weights,
)
from khepera_lab.sim.commands import CommandError, SetController

from .loop import ViserLoop
from .notices import Notifier
from .world import LabWorld


class TrainingControls(Protocol):
    """What the Training panel asks for (a :class:`~app.session.Session` implements it): each call only
    posts the action to viser's loop, where the lab authorises it."""

    def start_training(self, values: dict[str, Any]) -> None: ...

    def pause_training(self) -> None: ...

    def stop_training(self) -> None: ...

    def try_training(self, on: bool) -> None: ...

    def use_training(self, name: str) -> None: ...

    def download_training(self) -> None: ...

    def upload_policy(self, name: str, content: bytes) -> None: ...


class Trainer(Protocol):
    """A browser as the lab's trainings see it (a :class:`~app.session.Session`)."""

    teacher: bool
    client: viser.ClientHandle
    panels: Any
    """Its panel (:class:`~app.panels.Panels`): the controller menus get the kept policies."""
    training_panel: TrainingPanel | None


class TrainingHost(Protocol):
    """What the lab's trainings ask of the lab (:class:`~app.server.Lab`)."""

    classroom: bool
    class_world: LabWorld
    sessions: dict[int, Any]
    """The browsers by client id (:class:`Trainer` each)."""
    loop: ViserLoop
    notices: Notifier

POLICY_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,39}$")
"""A kept policy's name, which is also its folder's: it starts with a letter or digit (never '.' or '..')."""
MAX_PENDING = 4
"""Starts waiting for a free worker at most; a further one is refused."""
KEPT_ENDED_JOBS = 4
"""Ended trainings the lab remembers besides the running ones (their folders stay on disk)."""
MAX_POLICIES = 20
"""Trained policies a lab keeps in its dropdowns at most."""
VERSUS_TITLE = "Against Villela (each snapshot, validation layouts; above 1 = lower IAE)"
"""The chart of the snapshots' greedy result: Villela's median total IAE over the snapshot's. The
training episodes' returns (the learning curve) are dominated by where each episode starts and by the
exploration noise; this is the curve that shows the policy learning within a lesson."""
SURFACE_REDRAW_PERIOD = 6.0
"""Seconds between two drawings of a training's snapshot surfaces (snapshots come every 3 to 5 s at the
lesson's pace; drawing each would cost every viewer about 10 kB/s more)."""
CURVE_POINTS = 400
"""The learning curve sends at most this many episodes (the newest)."""
ALL_WEIGHTS = tuple(dict.fromkeys([*PAPER_WEIGHTS["follower"], *PAPER_WEIGHTS["leader"], *SHAPED_WEIGHTS["leader"]]))


def snapshot_config(role: str, path: Path) -> DDPGControllerConfig:
    """The controller that runs the actor at ``path`` trained for ``role``: a follower policy drives any
    robot from (e, d); a cooperative leader policy drives a leader (a follower given it is driven by the
    shipped follower, as every DDPG follower is)."""
    if role == "leader":
        return DDPGControllerConfig(policy="follower", cooperative_policy=str(path))
    return DDPGControllerConfig(policy=str(path), cooperative_policy=None)


@dataclass(frozen=True)
class TrainedPolicy:
    """A policy trained in the lab and kept under a name: its folder, the role it was trained for."""

    label: str
    role: str
    folder: Path

    @property
    def config(self) -> DDPGControllerConfig:
        return snapshot_config(self.role, self.folder / "policy.safetensors")


MAX_POLICY_BYTES = 4_000_000
"""The largest policy upload read (the shipped actors are 20 kB; 2,048-unit layers would be 17 MB)."""
MAX_ZIP_MEMBERS = 64


def upload_name(source: str) -> str:
    """A kept upload's name: its file's name without the extension, in letters, digits, '_', '.', '-'."""
    stem = Path(source.replace("\\", "/")).name
    for suffix in (".zip", ".safetensors"):
        stem = stem.removesuffix(suffix)
    cleaned = re.sub(r"[^A-Za-z0-9_.-]", "_", stem).strip("._")[:40]
    return cleaned or "upload"


def policy_bytes(source: str, content: bytes) -> bytes:
    """The checkpoint's bytes in an upload: the file itself, or the one ``policy.safetensors`` in a zip
    (read from the archive, never extracted; its size checked before it is read)."""
    if len(content) > MAX_POLICY_BYTES:
        raise ValueError(f"the file has {len(content):,} bytes; a policy has at most {MAX_POLICY_BYTES:,}")
    if not source.lower().endswith(".zip"):
        return content
    with zipfile.ZipFile(io.BytesIO(content)) as archive:
        members = archive.infolist()
        if len(members) > MAX_ZIP_MEMBERS:
            raise ValueError(f"the archive has {len(members)} files; a policy folder has a handful")
        found = [m for m in members if Path(m.filename).name == "policy.safetensors" and not m.is_dir()]
        if len(found) != 1:
            raise ValueError(f"the archive holds {len(found)} policy.safetensors files, not one")
        if found[0].file_size > MAX_POLICY_BYTES:
            raise ValueError(f"its policy.safetensors has {found[0].file_size:,} bytes; at most {MAX_POLICY_BYTES:,}")
        with archive.open(found[0]) as member:
            data = member.read(MAX_POLICY_BYTES + 1)
        if len(data) > MAX_POLICY_BYTES:
            raise ValueError("its policy.safetensors is larger than it says")
        return data


def evaluation_line(snapshots: list[Snapshot]) -> str:
    """The panel's lines on the snapshots: the newest one's median total IAE on the validation layouts
    against Villela's, in words, and the best so far (the one Use this policy keeps)."""
    if not snapshots:
        return "No snapshot yet: the first comes with the first validation."
    newest = snapshots[-1]
    text = "newest " + _snapshot_words(newest)
    kept = [s for s in snapshots if s.kept]
    best = kept[-1] if kept else None
    if best is not None and best is not newest:
        text += "  \nbest so far (kept) " + _snapshot_words(best)
    return text


def _snapshot_words(snapshot: Snapshot) -> str:
    ratio = snapshot.ratio
    head = f"**step {snapshot.step:,}**: median total IAE **{snapshot.median_total_iae:.1f}**"
    if ratio is None:
        return head + " (Villela's reference not measured)"
    layouts = len(snapshot.result.get("layout_total_iae", []))
    won = round((snapshot.beats or 0.0) * layouts)
    if snapshot.beats_villela:
        verdict = "**beats Villela**"
    elif ratio < 1.0:
        verdict = "does not beat Villela yet (" + "; ".join(snapshot.shortfalls) + ")"
    else:
        verdict = "does not beat Villela"
    return (
        f"{head} against Villela's {snapshot.villela_median_total_iae:.1f} (ratio {ratio:.2f}): "
        f"{verdict}; lower on {won} of {layouts} layouts"
    )


def status_line(job: TrainingJob | None, waiting: int) -> str:
    if job is None:
        return "No training yet." + (f" {waiting} waiting." if waiting else "")
    state = {"starting": "starting (measuring Villela on the validation layouts)"}.get(job.state, job.state)
    rate = job.step / job.elapsed if job.elapsed > 0 else 0.0
    text = (
        f"**{state}** · step {job.step:,} of {job.settings.steps:,} · {job.elapsed:.0f} s · "
        f"{rate:.0f} steps/s · {len(job.curve)} episodes"
    )
    if job.curve:
        recent = job.curve[-10:]
        text += f" · last 10: return {np.mean([r for _, r, _, _ in recent]):.0f}, "
        text += f"{np.mean([a for _, _, a, _ in recent]):.0%} arrive"
    if job.state == "failed":
        text += f"  \n**ended**: {job.why}"
    if waiting:
        text += f"  \n{waiting} training(s) waiting for a free worker"
    return text


class LabTraining:
    """The lab's trainings (see the module docstring). Everything but the job's reader thread runs on
    viser's loop; the reader only posts there."""

    def __init__(self, lab: TrainingHost, folder: Path | None = None, workers: int = 1) -> None:
        self.lab = lab
        self.workers = max(1, int(workers))
        self._temporary = folder is None
        self.folder = Path(tempfile.mkdtemp(prefix="khepera-lab-training-")) if folder is None else Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.jobs: list[TrainingJob] = []
        self.pending: deque[tuple[Trainer, Any]] = deque()
        self.policies: dict[str, TrainedPolicy] = {}
        self.trying = False
        self._tried_before: tuple[str, Any] | None = None
        self._references: dict[str, list[float]] = {}
        """Villela's totals on the validation layouts, by role (a leader's are cooperative runs)."""
        self._count = 0
        self._surface_due: tuple[TrainingJob, Snapshot] | None = None
        self._surface_shown_at = -math.inf
        self._surface_check_posted = False
        self.closed = False

    # ------------------------------------------------------------------------------ queries
    @property
    def current(self) -> TrainingJob | None:
        """The newest job (running or ended): what the panels show."""
        return self.jobs[-1] if self.jobs else None

    @property
    def running(self) -> list[TrainingJob]:
        return [job for job in self.jobs if not job.ended]

    def may_train(self, session: Trainer) -> bool:
        """Who trains: the teacher in a classroom; anyone on a single-user lab."""
        return session.teacher or not self.lab.classroom

    def controller_labels(self) -> tuple[str, ...]:
        return tuple(self.policies)

    def policy(self, label: str) -> TrainedPolicy | None:
        return self.policies.get(label)

    def label_of(self, config: object) -> str | None:
        """The dropdown label of a running controller config, if it is a kept policy's."""
        for label, policy in self.policies.items():
            if config == policy.config:
                return label
        return None

    # ------------------------------------------------------------------------------ actions
    def _refused(self, session: Trainer) -> bool:
        """Whether ``session`` may not train now: not allowed, no longer connected, or the lab closing."""
        connected = self.lab.sessions.get(session.client.client_id) is session
        if connected and self.may_train(session) and not self.closed:
            return False
        if not connected:
            return True
        self.lab.notices.notify(
            "Only the teacher trains policies in a classroom.", title="Not applied", clients=[session.client]
        )
        return True

    def start(self, session: Trainer, values: dict[str, Any]) -> None:
        """Start a training with the panel's values (checked here, now), or queue it behind the running."""
        if self._refused(session):
            return
        try:
            settings = lesson_settings(values)
        except ValueError as error:
            self.lab.notices.notify(str(error), title="Training not started", clients=[session.client])
            return
        if len(self.running) >= self.workers:
            if len(self.pending) >= MAX_PENDING:
                self.lab.notices.notify(
                    f"{MAX_PENDING} trainings are already waiting; try again when one has ended",
                    title="Training not started",
                    clients=[session.client],
                )
                return
            self.pending.append((session, settings))
            self.lab.notices.notify(
                f"It waits: this lab runs {self.workers} training(s) at a time (--training-workers) and "
                f"{len(self.running)} is running; it starts when that one ends ({len(self.pending)} waiting).",
                title="Training queued",
                clients=[session.client],
            )
            self._refresh()
            return
        self._launch(settings)

    def _launch(self, settings: Any) -> None:
        while True:  # a --training-dir reused by another lab keeps its runs
            self._count += 1
            folder = self.folder / f"run_{self._count:03d}_{settings.role}_seed{settings.seed}"
            if not folder.exists():
                break
        reference = self._references.get(settings.role)
        job = TrainingJob(settings, folder, reference=reference, on_change=self._from_reader)
        ended = [j for j in self.jobs if j.ended][-KEPT_ENDED_JOBS:]
        self.jobs = [j for j in self.jobs if not j.ended or j in ended] + [job]
        job.start()
        self._refresh()

    def _from_reader(self, job: TrainingJob, kind: str) -> None:
        """Called on the job's reader thread: hand over to viser's loop."""
        if not self.closed:
            self.lab.loop.post(lambda: self._changed(job, kind))

    def _changed(self, job: TrainingJob, kind: str) -> None:
        if self.closed:
            return
        if kind == "reference" and job.reference:
            self._references[job.settings.role] = list(job.reference)
        if kind == "snapshot" and job is self.current and job.snapshots:
            self._surface_due = (job, job.snapshots[-1])
            if self.trying:
                self._put_on_robots(job.settings.role, job.snapshots[-1].path)
        self._show_due_surface(force=job.ended)
        if job.ended and job is self.current:  # its last surfaces stay up until the world is reset
            self.lab.class_world.surface_tracker.override_until_reset = True
        if job.ended and kind in ("finished", "failed"):
            self._ended(job)
        self._refresh()

    def _ended(self, job: TrainingJob) -> None:
        viewers = [s.client for s in self.lab.sessions.values() if self.may_train(s)]
        if job.state == "failed":
            self.lab.notices.notify(f"The training ended: {job.why}", title="Training ended", clients=viewers)
        else:
            word = "stopped" if job.state == "stopped" else "finished"
            self.lab.notices.notify(
                f"The training {word} at step {job.step:,}; its best actor is ready to use or download.",
                title="Training " + word,
                clients=viewers,
                info=True,
            )
        while self.pending and len(self.running) < self.workers:
            session, settings = self.pending.popleft()
            if session.client.client_id in self.lab.sessions and self.may_train(session):
                self._launch(settings)

    def pause(self, session: Trainer) -> None:
        job = self.current
        if self._refused(session) or job is None:
            return
        if job.state == "paused":
            job.resume()
        else:
            job.pause()

    def stop(self, session: Trainer) -> None:
        if self._refused(session):
            return
        job = self.current
        if job is not None:
            job.stop()
        self._refresh()

    def try_it(self, session: Trainer, on: bool) -> None:
        """Put each new snapshot on the class world's robots of the trained role (or give them back)."""
        if self._refused(session):
            return
        world = self.lab.class_world
        job = self.current
        if on and not self.trying:
            frame = world.shown
            if frame is None or job is None:
                self._refresh()
                return
            role = "leader" if job.settings.role == "leader" else "followers"
            index = 0 if role == "leader" else min(1, frame.robot_count - 1)
            self._tried_before = (role, frame.controller_configs[index])
            self.trying = True
            if job.snapshots:
                self._put_on_robots(job.settings.role, job.snapshots[-1].path)
        elif not on and self.trying:
            self.trying = False
            if self._tried_before is not None and self._tried_before[1] is not None:
                self._submit(SetController(*self._tried_before))
            self._tried_before = None
        self._refresh()

    def _submit(self, command: Any) -> None:
        try:
            self.lab.class_world.submit(command)
        except CommandError as error:
            self.lab.notices.notify(str(error), title="Not applied")

    def _put_on_robots(self, role: str, path: Path) -> None:
        self._submit(SetController("leader" if role == "leader" else "followers", snapshot_config(role, path)))

    def _surface_check(self) -> None:
        self._surface_check_posted = False
        self._show_due_surface()

    def _show_due_surface(self, force: bool = False) -> None:
        """Draw the newest snapshot's surfaces on the class world, at most every
        :data:`SURFACE_REDRAW_PERIOD` s (each drawing sends every viewer two meshes); checked at each
        message from the worker, and at its end whatever the time."""
        due = self._surface_due
        now = time.monotonic()
        if due is None or self.closed:
            return
        wait = SURFACE_REDRAW_PERIOD - (now - self._surface_shown_at)
        if not force and wait > 0:
            if not self._surface_check_posted:  # look again when it is due, messages or not
                self._surface_check_posted = self.lab.loop.post_later(wait, self._surface_check)
            return
        self._surface_due, self._surface_shown_at = None, now
        job, snapshot = due
        world = self.lab.class_world
        world.surface_tracker.override = (
            f"· training snapshot, step {snapshot.step:,}",
            snapshot_config(job.settings.role, snapshot.path),
        )
        world.surface_tracker.override_until_reset = job.ended
        world.request_redraw()

    def use(self, session: Trainer, name: str) -> None:
        """Keep the current run's best actor under ``name`` in every world's controller dropdowns."""
        if self._refused(session):
            return
        job = self.current
        path = job.policy_path if job is not None else None
        name = str(name).strip()
        if not POLICY_NAME.match(name):
            self.lab.notices.notify(
                f"name: {name[:40]!r} must be 1-40 letters, digits, '_', '.' or '-', starting with a letter or digit",
                title="Not applied",
                clients=[session.client],
            )
            return
        if path is None:
            self.lab.notices.notify("There is no trained actor yet.", title="Not applied", clients=[session.client])
            return
        label = f"DDPG · {name}"
        if label not in self.policies and len(self.policies) >= MAX_POLICIES:
            self._keep(TrainedPolicy(label, job.settings.role, path.parent), session)  # says why, keeps nothing
            return
        policies = (self.folder / "policies").resolve()
        target = policies / name
        if target.resolve().parent != policies:  # the pattern allows no such name; the check is the last word
            return
        if target.exists():
            shutil.rmtree(target)
        target.mkdir(parents=True)
        shutil.copy2(path, target / "policy.safetensors")
        for extra in ("config.json", "command.txt", "learning_curve.csv", "learning_curve.png"):
            if (job.folder / extra).is_file() and path == job.folder / "policy.safetensors":
                shutil.copy2(job.folder / extra, target / extra)
        self._keep(TrainedPolicy(label, job.settings.role, target), session)

    def upload_policy(self, session: Trainer, name: str, content: bytes) -> None:
        """A policy from the browser (a ``.safetensors`` checkpoint, or the zipped folder Download gives):
        read with the checkpoint loader's checks, kept under its file's name in every world's menus.
        Refused in one line if it is not one; only who may train adds policies (for every world)."""
        if self._refused(session):
            return
        source = str(name)[:80]
        label = f"DDPG · {upload_name(source)}"
        target = self.folder / "uploads" / upload_name(source)
        incoming = Path(tempfile.mkdtemp(prefix="incoming-", dir=self.folder))
        try:
            try:
                checkpoint = policy_bytes(source, content)
                (incoming / "policy.safetensors").write_bytes(checkpoint)
                actor = load_policy(incoming / "policy.safetensors")
                check_role(actor, cooperative="d_s" in actor.observation_names)
            # Any failure of a hostile file (a corrupt deflate stream, an encrypted member, an unknown
            # compression method, ...) is the upload's, said in one line without the server's paths.
            except Exception as error:
                why = str(error).replace(str(incoming), "the upload") or type(error).__name__
                self.lab.notices.notify(one_line(f"{source}: {why}", 240), title="Policy not loaded",
                                        clients=[session.client])
                return
            shutil.rmtree(target, ignore_errors=True)
            target.parent.mkdir(parents=True, exist_ok=True)
            incoming.rename(target)
        finally:
            shutil.rmtree(incoming, ignore_errors=True)
        role = "leader" if "d_s" in actor.observation_names else "follower"
        self._keep(TrainedPolicy(label, role, target), session)

    def _keep(self, policy: TrainedPolicy, session: Trainer) -> None:
        if policy.label not in self.policies and len(self.policies) >= MAX_POLICIES:
            self.lab.notices.notify(
                f"this lab keeps {MAX_POLICIES} trained policies at most", title="Not applied", clients=[session.client]
            )
            return
        self.policies[policy.label] = policy
        for other in list(self.lab.sessions.values()):
            other.panels.set_extra_controllers(self.controller_labels())
        self.lab.notices.notify(
            f"'{policy.label}' is in the Leader and Followers menus of every world.", title="Policy kept", info=True,
            clients=[s.client for s in self.lab.sessions.values()],
        )

    def download(self, session: Trainer) -> None:
        """Send the current run's folder, zipped (a finished or stopped run's; the snapshots left out)."""
        if self._refused(session):
            return
        job = self.current
        if job is None or job.state not in ("finished", "stopped"):
            self.lab.notices.notify(
                "The folder is written when the training ends (Stop keeps the best actor so far).",
                title="Nothing to download yet",
                clients=[session.client],
            )
            return
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
            for path in sorted(job.folder.iterdir()):
                if path.is_file():
                    archive.write(path, f"{job.folder.name}/{path.name}")
        session.client.send_file_download(f"{job.folder.name}.zip", buffer.getvalue(), save_immediately=True)

    # ------------------------------------------------------------------------------ showing
    def _refresh(self) -> None:
        job = self.current
        for session in list(self.lab.sessions.values()):
            panel = session.training_panel
            if panel is not None:
                panel.show(job, len(self.pending), self.trying)

    def close(self) -> None:
        """End every worker (the lab is closing)."""
        self.closed = True
        self.pending.clear()
        for job in self.jobs:
            job.close(timeout=5.0)
        if self._temporary:
            shutil.rmtree(self.folder, ignore_errors=True)


# ------------------------------------------------------------------------------------ the panel
def _on_loop(action: Callable[[], None]) -> Callable[[viser.GuiEvent], Any]:
    """A viser callback that runs ``action`` on viser's loop (an async callback), whatever the event."""

    async def callback(event: viser.GuiEvent) -> None:
        action()

    return callback


class TrainingPanel:
    """One browser's Training folder (built for whoever may train) and its learning-curve chart."""

    def __init__(self, gui: viser.GuiApi, session: TrainingControls, plots_folder: viser.GuiFolderHandle) -> None:
        self.gui = gui
        self.session = session
        self._curve_sent = -1
        self._snapshot_sent = -1
        with gui.add_folder("Training (DDPG, live)", expand_by_default=False):
            gui.add_markdown(
                "Train a follower (or a cooperative leader) here and watch it learn: the curve below the "
                "plots, the surfaces beside the arena, the line against Villela."
            )
            self.role = gui.add_dropdown("Role", ("follower", "leader"), initial_value="follower")
            self.reward = gui.add_dropdown("Reward", ("shaped", "paper"), initial_value="shaped")
            self.action = gui.add_dropdown(
                "Action", ("wheels", "unicycle"), initial_value="wheels",
                hint="wheels: the actor outputs (v_L, v_R), as the paper's; unicycle: (forward, turn)",
            )
            low, high = WEIGHT_RANGE
            self.weights: dict[str, viser.GuiNumberHandle] = {}
            defaults = {**PAPER_WEIGHTS["follower"], **PAPER_WEIGHTS["leader"], **SHAPED_WEIGHTS["leader"]}
            for name in ALL_WEIGHTS:
                self.weights[name] = gui.add_number(name, float(defaults[name]), min=low, max=high, step=0.5)
            self.steps = gui.add_number("Step budget", LESSON_STEPS, min=1_000, max=MAX_LESSON_STEPS, step=500)
            self.seed = gui.add_number("Seed", 0, min=0, max=2**31 - 1, step=1)
            self.start = gui.add_button("Start training", color="green")
            self.pause = gui.add_button("Pause training", disabled=True)
            self.stop = gui.add_button("Stop training", color="red", disabled=True)
            self.status = gui.add_markdown("No training yet.")
            self.evaluation = gui.add_markdown("")
            self.try_it = gui.add_checkbox(
                "Try it", initial_value=False, hint="each new snapshot drives the class world's robots of its role"
            )
            self.name = gui.add_text("Name", initial_value="lesson")
            self.use = gui.add_button("Use this policy", disabled=True)
            self.download = gui.add_button("Download its folder", disabled=True)
            self.upload = gui.add_upload_button("Load a policy (.safetensors or .zip)", mime_type=".safetensors,.zip")
        with plots_folder:
            self.curve = gui.add_uplot(
                data=(np.zeros(0),) * 4,
                series=(
                    viser.uplot.Series(label="step"),
                    viser.uplot.Series(label="return", stroke="#7f9fbf", width=0, points={"show": True, "size": 4}),
                    viser.uplot.Series(label="mean of 10", stroke="#1f4e99", width=2),
                    viser.uplot.Series(label="arrive % (10)", stroke="#2a9d4b", width=1, scale="pct"),
                ),
                title="Learning curve (training episodes)",
                scales={
                    "x": viser.uplot.Scale(time=False, auto=True),
                    "y": viser.uplot.Scale(auto=True),
                    "pct": viser.uplot.Scale(auto=False, range=(0, 100)),
                },
                axes=(viser.uplot.Axis(), viser.uplot.Axis(), viser.uplot.Axis(scale="pct", side=1)),
                legend=viser.uplot.Legend(show=True, live=False),
                aspect=1.6,
                visible=False,
            )
            self.versus = gui.add_uplot(
                data=(np.zeros(0),) * 3,
                series=(
                    viser.uplot.Series(label="step"),
                    viser.uplot.Series(label="Villela's IAE / the snapshot's", stroke="#c0392b", width=2,
                                       points={"show": True, "size": 6}),
                    viser.uplot.Series(label="Villela (1)", stroke="#888888", width=1, dash=(4.0, 4.0)),
                ),
                title=VERSUS_TITLE,
                scales={"x": viser.uplot.Scale(time=False, auto=True), "y": viser.uplot.Scale(auto=True)},
                legend=viser.uplot.Legend(show=True, live=False),
                aspect=1.6,
                visible=False,
            )
        self._show_weights()
        for field in (self.role, self.reward):
            field.on_update(_on_loop(self._show_weights))
        clicks: list[tuple[viser.GuiButtonHandle, Callable[[], None]]] = [
            (self.start, lambda: session.start_training(self.values())),
            (self.pause, session.pause_training),
            (self.stop, session.stop_training),
            (self.use, lambda: session.use_training(str(self.name.value))),
            (self.download, session.download_training),
        ]
        for button, action in clicks:  # each only posts to the lab, which authorises it when it acts
            button.on_click(_on_loop(action))

        @self.try_it.on_update
        async def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                session.try_training(bool(self.try_it.value))

        @self.upload.on_upload
        def _(event: viser.GuiEvent) -> None:
            file = self.upload.value
            session.upload_policy(file.name, file.content)

    def _show_weights(self) -> None:
        try:
            shown = reward_weights(str(self.role.value), str(self.reward.value))
        except ValueError:
            shown = {}
        for name, handle in self.weights.items():
            handle.visible = name in shown

    def values(self) -> dict[str, Any]:
        """The panel's fields as the settings they ask for (checked by the lab when it acts)."""
        role, reward = str(self.role.value), str(self.reward.value)
        try:
            names = reward_weights(role, reward)
        except ValueError:
            names = {}
        return {
            "role": role,
            "reward": reward,
            "action": str(self.action.value),
            "weights": {name: self.weights[name].value for name in names},
            "steps": self.steps.value,
            "seed": self.seed.value,
        }

    def show(self, job: TrainingJob | None, waiting: int, trying: bool) -> None:
        """Bring the panel and the curve to ``job``'s state (on viser's loop)."""
        running = job is not None and not job.ended
        self.pause.disabled = not running
        self.pause.label = "Resume training" if job is not None and job.state == "paused" else "Pause training"
        self.stop.disabled = not running
        self.use.disabled = job is None or job.policy_path is None
        self.download.disabled = job is None or job.state not in ("finished", "stopped")
        if self.try_it.value != trying:
            self.try_it.value = trying
        self.status.content = status_line(job, waiting)
        if job is None:
            return
        if len(job.snapshots) != self._snapshot_sent:
            self._snapshot_sent = len(job.snapshots)
            self.evaluation.content = evaluation_line(job.snapshots)
            rated = [(s.step, 1.0 / s.ratio) for s in job.snapshots if s.ratio is not None and s.ratio > 0]
            if rated:
                steps, better = (np.array(column, dtype=float) for column in zip(*rated, strict=True))
                self.versus.data = (steps, better, np.ones_like(steps))
                self.versus.visible = True
        if len(job.curve) != self._curve_sent and job.curve:
            self._curve_sent = len(job.curve)
            rows = np.array(job.curve[-CURVE_POINTS:], dtype=float)
            steps, returns, arrived = rows[:, 0], rows[:, 1], rows[:, 2]
            window = np.ones(min(10, len(returns)))
            mean = np.convolve(returns, window, mode="full")[: len(returns)] / np.minimum(
                np.arange(1, len(returns) + 1), window.size
            )
            share = 100.0 * np.convolve(arrived, window, mode="full")[: len(arrived)] / np.minimum(
                np.arange(1, len(arrived) + 1), window.size
            )
            self.curve.data = (steps, returns, mean, share)
            self.curve.visible = True
