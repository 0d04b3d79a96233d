"""Live training: a DDPG run in its own process, watched while it learns (the lab's Training panel).

A :class:`LessonSettings` is everything a user may choose for a lesson: the role, the reward (the
paper's, or the shaped one) and each of its weights, the step budget and the seed. Nothing else of
``TaskConfig``/``DDPGConfig`` can be reached from it: :func:`lesson_command` turns it into a
``khepera-lab train`` command line, and the worker runs exactly that command through the CLI's own
parser and :func:`~khepera_lab.cli.train.training_plan`. So the ``command.txt`` a lab's training writes,
run on the command line, trains the same weights (on the same machine).

A :class:`TrainingJob` starts the worker (``python -m khepera_lab.cli.lesson``: a fresh interpreter, no
thread, lock or viser state of the lab inherited), reads the JSON lines it writes on a thread of its own,
and pauses, resumes or stops it with a word on its standard input (the lab gone, the input ends and the
worker stops). The worker sends:

* ``reference``: Villela's total IAE on each validation layout (once, before the first step);
* ``episodes``: learning-curve rows (step, return, success), a batch at most every half second;
* ``snapshot``: at every validation, the greedy actor written as ``snapshots/step_N.safetensors``, the
  validation's figures and whether it is the best so far;
* ``finished``: the folder is written (``policy.safetensors``, ``config.json``, ``command.txt``, the
  learning curve), or ``failed`` with one line.

A worker that dies (a crash, SIGKILL) ends the job as ``failed`` with its exit code; the lab that
started it is untouched. Weights cross the process boundary only as safetensors files in the run's
folder, read back with the checkpoint loader's own checks; nothing is unpickled.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

LESSON_STEPS = 15_000
"""The default step budget of a lesson (see ``LESSON_SETTINGS`` for the rest of the recipe)."""
LESSON_TASK = ("features=[e, d, d_fine]", "validate_every=1000", "validation_layouts=4")
"""A lesson's task settings besides the reward: the position inputs without the IR (the Braitenberg
layer avoids obstacles, as in the paper), a validation every 1,000 steps on 4 layouts."""
LESSON_DDPG = ("learning_starts=1000", "smooth_temporal=0", "smooth_spatial=0", "fast_updates=true", "envs=1")
"""A lesson's DDPG settings: 1,000 random steps first, no CAPS terms (they cost a fifth of an update),
fused updates (see ``DDPGConfig.fast_updates``), the single pymunk env (a lesson's steps are its updates)."""
LESSON_START = {
    "follower": (("init_law=none",), ("anchor_weight=0.0", "critic_warmup_updates=0", "actor_lr=0.001")),
    "leader": (("init_law=none", "init_wait_gain=0.0"), ("anchor_weight=0.0",)),
}
"""A lesson's start, by role, as (task, DDPG) settings: it learns from its reward alone, without the
recipe's law prior and anchor (:mod:`khepera_lab.rl.prior`), so that what the class sees learnt is what
the reward taught. A follower learns from scratch, the actor from the first update at DDPG's usual rate
(the recipe's slower start is for fine-tuning its prior); a leader starts from the follower as it is,
without a waiting prior."""
MAX_LESSON_STEPS = 200_000
WEIGHT_RANGE = (0.0, 10_000.0)

PAPER_WEIGHTS = {
    "follower": {"follower_e": 10.0, "follower_vd": 36.0},
    "leader": {"leader_e": 10.0, "leader_vd": 12.0, "leader_ds": 10.0},
}
"""The paper's reward weights by role (SPEC §5): R_f = -w_e e² - w_vd v_d; R_l adds -w_ds d_s²."""
SHAPED_WEIGHTS = {
    "follower": {"distance_weight": 10.0, "arrival_bonus": 2.0, "conflict_weight": 50.0},
    "leader": {"distance_weight": 10.0, "arrival_bonus": 2.0, "conflict_weight": 50.0, "d_s_weight": 0.0},
}
"""The weights of the terms the shaped reward adds (``TaskConfig``'s defaults of the follower)."""


def reward_weights(role: str, reward: str) -> dict[str, float]:
    """The weights a reward has for a role, with their default values, in the order a panel shows them."""
    if role not in PAPER_WEIGHTS:
        raise ValueError(f"role: {role!r:.40} is neither 'follower' nor 'leader'")
    if reward not in ("shaped", "paper"):
        raise ValueError(f"reward: {reward!r:.40} is neither 'shaped' nor 'paper'")
    weights = dict(PAPER_WEIGHTS[role])
    if reward == "shaped":
        weights.update(SHAPED_WEIGHTS[role])
    return weights


class LessonSettings(BaseModel):
    """What a lesson's Training panel may set, each field bounded; anything else is refused."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    role: Literal["follower", "leader"] = "follower"
    reward: Literal["shaped", "paper"] = "shaped"
    action: Literal["wheels", "unicycle"] = "wheels"
    """The actor's outputs: the two wheels (the paper's), or (forward, turn) (``TaskConfig.action``)."""
    weights: dict[str, float] = Field(default_factory=dict, max_length=16)
    """The chosen reward's weights by name (:func:`reward_weights`); a missing one keeps its default."""
    steps: int = Field(LESSON_STEPS, ge=1_000, le=MAX_LESSON_STEPS)
    seed: int = Field(0, ge=0, le=2**31 - 1)

    @field_validator("weights")
    @classmethod
    def _finite(cls, weights: dict[str, float]) -> dict[str, float]:
        low, high = WEIGHT_RANGE
        for name, value in weights.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and low <= value <= high):
                raise ValueError(f"weight {name[:40]!r} must be a number from {low:g} to {high:g}, got {value!r:.40}")
        return weights

    @model_validator(mode="after")
    def _startable(self) -> LessonSettings:
        if self.role == "leader" and self.action != "wheels":
            raise ValueError(
                "action: a leader lesson starts from the shipped follower, whose actor drives the wheels; "
                "(forward, turn) is for follower lessons"
            )
        return self

    def chosen_weights(self) -> dict[str, float]:
        """Every weight of the chosen reward: the defaults, with the ones set here."""
        weights = reward_weights(self.role, self.reward)
        unknown = sorted(set(self.weights) - set(weights))
        if unknown:
            raise ValueError(
                f"weights: {unknown[0][:40]!r} is not a weight of the {self.reward} reward of a {self.role} "
                f"(its weights: {', '.join(weights)})"
            )
        return {**weights, **self.weights}


def lesson_settings(data: dict[str, Any]) -> LessonSettings:
    """Settings from untrusted values (a panel's fields): one line naming the field, never a traceback."""
    try:
        settings = LessonSettings.model_validate(data)
        settings.chosen_weights()
        return settings
    except ValidationError as error:
        first = error.errors()[0]
        message = first["msg"].removeprefix("Value error, ")
        if not first["loc"]:  # a rule across fields names its field itself
            raise ValueError(message) from None
        where = ".".join(str(part) for part in first["loc"])
        raise ValueError(f"{where}: {message} (got {str(first.get('input'))[:40]!r})") from None


def lesson_command(settings: LessonSettings, out: Path) -> list[str]:
    """The ``khepera-lab train`` command line of a lesson, as words, in the order ``train`` records a
    command (so ``command.txt`` is these words); the worker runs them with ``--no-progress`` added."""
    words = ["khepera-lab", "train", settings.role, "--seed", str(settings.seed), "--steps", str(settings.steps)]
    words += ["--out", str(out), "--reward", settings.reward]
    weights = settings.chosen_weights()
    for name, value in weights.items():
        if name in PAPER_WEIGHTS[settings.role]:
            words += ["--reward-weight", f"{name}={value!r}"]
    words += ["--eval-episodes", "0", "--validation-workers", "1"]
    for name, value in weights.items():
        if name not in PAPER_WEIGHTS[settings.role]:
            words += ["--task", f"{name}={value!r}"]
    if settings.action != "wheels":
        words += ["--task", f"action={settings.action}"]
    task_start, ddpg_start = LESSON_START[settings.role]
    for setting in (*LESSON_TASK, *task_start):
        words += ["--task", setting]
    for setting in (*LESSON_DDPG, *ddpg_start):
        words += ["--ddpg", setting]
    return words


MAX_MESSAGE_BYTES = 1_000_000
"""A line from the worker longer than this is not read (a validation row is a few hundred bytes)."""
MAX_COMMANDS = 1_000
"""Pause/resume words a run takes at most (a client clicking in a loop must not fill the worker's pipe)."""
WORKER_MODULE = "khepera_lab.cli.lesson"
"""The worker's entry point (``python -m``): it runs a command line, so it lives with the CLI."""


# ---------------------------------------------------------------------------------------- the job
JobState = Literal["starting", "running", "paused", "stopping", "finished", "stopped", "failed"]
ENDED: tuple[str, ...] = ("finished", "stopped", "failed")


@dataclass
class Snapshot:
    """One validated actor of a run: where its checkpoint is, and how it did against Villela."""

    step: int
    path: Path
    median_total_iae: float
    villela_median_total_iae: float | None
    beats: float | None
    """The share of validation layouts on which its total IAE is below Villela's."""
    result: dict[str, Any]
    kept: bool
    elapsed: float = 0.0
    """Seconds from the job's start to this snapshot's arrival in the lab (wall time)."""

    @property
    def ratio(self) -> float | None:
        """Its median total IAE over Villela's (below 1: it beats Villela)."""
        if self.villela_median_total_iae is None or self.villela_median_total_iae <= 0:
            return None
        return self.median_total_iae / self.villela_median_total_iae

    @property
    def shortfalls(self) -> list[str]:
        """What keeps a snapshot with a lower median IAE from beating Villela: on its validation layouts
        every robot must arrive, none stall and none collide (a lower IAE from a formation that stops
        short is not a win; on held-out suite layouts such snapshots lose to Villela)."""
        result = self.result
        words = []
        if result.get("formation_arrivals", 1.0) < 1.0:
            words.append(f"the leader misses its goal on {1.0 - result['formation_arrivals']:.0%} of the layouts")
        if result.get("formation_stalls", 0.0) > 0.0:
            words.append(f"{result['formation_stalls']:g} stalled robots per layout")
        if result.get("formation_collisions", 0.0) > 0.0:
            words.append(f"{result['formation_collisions']:g} collisions per layout")
        return words

    @property
    def beats_villela(self) -> bool:
        """Its median total IAE is below Villela's and nothing in :attr:`shortfalls` holds."""
        ratio = self.ratio
        return ratio is not None and ratio < 1.0 and not self.shortfalls


@dataclass
class TrainingJob:
    """One lesson's training, in its own process. ``start()`` it; watch ``state``, ``curve``,
    ``snapshots``; ``pause()``, ``resume()``, ``stop()``; ``close()`` ends the process for good.

    ``on_change(job, kind)`` is called on the job's reader thread after each message is applied."""

    settings: LessonSettings
    folder: Path
    reference: list[float] | None = None
    on_change: Callable[[TrainingJob, str], None] | None = None
    state: JobState = "starting"
    why: str = ""
    """Why the job failed (one line)."""
    curve: list[tuple[int, float, int, float]] = field(default_factory=list)
    """(step, return, arrived, final distance) per episode."""
    snapshots: list[Snapshot] = field(default_factory=list)
    step: int = 0
    started_at: float = 0.0
    ended_at: float | None = None
    max_curve: int = 20_000

    def __post_init__(self) -> None:
        self.words = lesson_command(self.settings, self.folder)
        self.command_line = shlex.join(self.words)
        self._process: subprocess.Popen | None = None
        self._reader: threading.Thread | None = None
        self._lock = threading.Lock()
        self._commands = 0

    # ----------------------------------------------------------------------------- control
    @property
    def pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    @property
    def ended(self) -> bool:
        return self.state in ENDED

    def start(self) -> TrainingJob:
        """Start the worker: ``python -m khepera_lab.cli.lesson`` with the command's words (no pickle,
        no inherited state: it imports the package afresh, on the same interpreter and path)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        package_root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([package_root, *filter(None, [env.get("PYTHONPATH")])])
        env.setdefault("OMP_NUM_THREADS", "1")
        request = json.dumps({"words": [*self.words, "--no-progress"], "reference": self.reference})
        self.started_at = time.monotonic()
        self._process = subprocess.Popen(
            [sys.executable, "-m", WORKER_MODULE, request],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            env=env,
            text=True,
            bufsize=1,
            start_new_session=True,  # its own process group: close() ends its validation workers with it
        )
        self._reader = threading.Thread(target=self._read, name="khepera-lab-training-reader", daemon=True)
        self._reader.start()
        return self

    def _command(self, word: str) -> None:
        """Send one word to the worker, never blocking the caller (viser's loop): the worker reads its
        input to the end, and past :data:`MAX_COMMANDS` words a run takes no more."""
        process = self._process
        if process is None or process.stdin is None or process.stdin.closed:
            return
        with self._lock:
            if self._commands >= MAX_COMMANDS and word != "stop":
                return
            self._commands += 1
        with contextlib.suppress(OSError, ValueError):  # the worker may just have ended
            os.set_blocking(process.stdin.fileno(), False)
            process.stdin.write(word + "\n")
            process.stdin.flush()

    def pause(self) -> None:
        if not self.ended and self.state != "stopping":
            self._command("pause")

    def resume(self) -> None:
        if not self.ended and self.state != "stopping":
            self._command("resume")

    def stop(self) -> None:
        """End the run at its next episode; it still writes its folder with the best actor so far."""
        if not self.ended and self.state != "stopping":
            self._command("stop")
            self._set_state("stopping")

    def close(self, timeout: float = 10.0) -> None:
        """End the process and its validation workers: asked to stop, then its process group
        terminated, then killed, each with a deadline."""
        process = self._process
        if process is None:
            return
        self._command("stop")
        for signal_number in (None, signal.SIGTERM, signal.SIGKILL):
            if signal_number is not None:
                with contextlib.suppress(OSError):
                    os.killpg(process.pid, signal_number)
            try:
                process.wait(timeout)
                break
            except subprocess.TimeoutExpired:
                continue
        with contextlib.suppress(OSError):  # the group's last members (a validation in progress)
            os.killpg(process.pid, signal.SIGKILL)
        if self._reader is not None:
            self._reader.join(timeout)
        with contextlib.suppress(OSError, ValueError):
            if process.stdin is not None:
                process.stdin.close()

    def wait(self, timeout: float) -> bool:
        """Block until the job has ended (True) or ``timeout`` seconds passed (False)."""
        deadline = time.monotonic() + timeout
        while not self.ended:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True

    @property
    def elapsed(self) -> float:
        end = self.ended_at if self.ended_at is not None else time.monotonic()
        return end - self.started_at if self.started_at else 0.0

    @property
    def best(self) -> Snapshot | None:
        """The snapshot the run would keep now (the best validated so far)."""
        kept = [s for s in self.snapshots if s.kept]
        return kept[-1] if kept else None

    @property
    def policy_path(self) -> Path | None:
        """The finished (or stopped) run's kept actor, else the best snapshot so far."""
        final = self.folder / "policy.safetensors"
        if self.state in ("finished", "stopped") and final.is_file():
            return final
        best = self.best
        return best.path if best is not None else None

    # ------------------------------------------------------------------------------ reading
    def _set_state(self, state: JobState) -> None:
        with self._lock:
            if self.state in ENDED:
                return
            if self.state == "stopping" and state in ("running", "paused"):
                return  # a message sent before the worker read "stop"
            self.state = state
            if state in ENDED:
                self.ended_at = time.monotonic()

    def _read(self) -> None:
        process = self._process
        assert process is not None and process.stdout is not None
        for line in process.stdout:
            if len(line) > MAX_MESSAGE_BYTES:
                continue
            try:
                message = json.loads(line)
            except ValueError:
                continue
            if not isinstance(message, dict):
                continue
            kind = str(message.get("kind"))
            try:
                self._apply(kind, message)
            except (KeyError, TypeError, ValueError) as error:  # a malformed message is the worker's bug
                self.why = f"unreadable message from the training worker: {error}"[:300]
                kind = "failed"
                self._set_state("failed")
            self._tell(kind)
            if self.ended:
                break
        try:
            code = process.wait(10.0)
        except subprocess.TimeoutExpired:
            code = None
        if not self.ended:
            self.why = f"the training worker ended unexpectedly (exit code {code})"
            self._set_state("failed")
            self._tell("failed")
        with contextlib.suppress(OSError):  # its validation workers, if it died with some running
            os.killpg(process.pid, signal.SIGKILL)
        with contextlib.suppress(OSError, ValueError):
            process.stdout.close()
        with contextlib.suppress(OSError, ValueError):
            if process.stdin is not None:
                process.stdin.close()

    def _tell(self, kind: str) -> None:
        if self.on_change is not None:
            with contextlib.suppress(Exception):  # a listener's bug must not end the reading
                self.on_change(self, kind)

    def _apply(self, kind: str, message: dict[str, Any]) -> None:
        if kind == "reference":
            self.reference = [float(v) for v in message["totals"]]
            self._set_state("running")
        elif kind == "episodes":
            rows = [(int(s), float(r), int(a), float(d)) for s, r, a, d in message["rows"]]
            self.curve.extend(rows)
            if len(self.curve) > self.max_curve:
                del self.curve[: len(self.curve) - self.max_curve]
            if rows:
                self.step = rows[-1][0]
        elif kind == "snapshot":
            self._add_snapshot(message)
        elif kind == "paused":
            self._set_state("paused")
        elif kind == "resumed":
            self._set_state("running")
        elif kind == "finished":
            self.step = int(message["steps"])
            self._set_state("stopped" if message.get("stopped") else "finished")
        elif kind == "failed":
            self.why = str(message.get("why", "the training failed"))[:300]
            self._set_state("failed")

    def _add_snapshot(self, message: dict[str, Any]) -> None:
        import numpy as np

        path = Path(message["path"]).resolve()
        if path.parent != (self.folder / "snapshots").resolve():
            raise ValueError(f"a snapshot outside the run's folder: {path}")
        result = dict(message["result"])
        totals = [float(v) for v in result.get("layout_total_iae", [])]
        median = float(np.median(totals)) if totals else math.inf
        villela = beats = None
        if self.reference and len(self.reference) == len(totals):
            villela = float(np.median(self.reference))
            beats = float(np.mean([t < v for t, v in zip(totals, self.reference, strict=True)]))
        snapshot = Snapshot(
            step=int(message["step"]),
            path=path,
            median_total_iae=median,
            villela_median_total_iae=villela,
            beats=beats,
            result=result,
            kept=bool(message.get("kept")),
            elapsed=time.monotonic() - self.started_at,
        )
        self.snapshots.append(snapshot)
        self.step = max(self.step, snapshot.step)
