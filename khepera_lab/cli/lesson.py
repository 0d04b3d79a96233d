"""The live-training worker: ``python -m khepera_lab.cli.lesson REQUEST`` (started by
:class:`khepera_lab.rl.live.TrainingJob`; REQUEST is JSON: the ``train`` command's words and Villela's
reference, if the lab already measured it).

It parses the words with the CLI's own parser and runs :func:`~khepera_lab.cli.train.training_plan`'s
plan, so a lab's training is exactly the command in its ``command.txt``. It writes JSON lines to its
standard output (see :mod:`khepera_lab.rl.live` for the messages), reads ``pause``, ``resume`` and
``stop`` from its standard input (end of input: the lab is gone, it stops), and sends everything the run
prints to ``training.log`` in the run's folder.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

LESSON_NICE = 5
"""The worker's niceness: below the lab that spawned it (whose worlds must keep real time), and its
snapshot validations at the same level as its training (measured: at +10 below a trainer and a
software-rendered browser on 2 cores they lagged 40 s behind the training)."""
EPISODE_BATCH_SECONDS = 0.5


class _Reporter:
    """The worker's side: a :class:`~khepera_lab.rl.train.TrainingObserver` that writes JSON lines to
    the lab and honours pause and stop (read from its standard input) between episodes."""

    def __init__(self, channel: Any, out: Path) -> None:
        self.channel, self.out = channel, out
        self.running, self.stopping = threading.Event(), threading.Event()
        self.running.set()
        self._rows: list[tuple[int, float, int, float]] = []
        self._sent = time.monotonic()

    def listen(self, commands: Any) -> None:
        """Read ``pause``, ``resume`` and ``stop`` lines; the lab gone (end of input) is a stop."""
        for line in commands:
            word = line.strip()
            if word == "stop" or self.stopping.is_set():
                self.stopping.set()
                self.running.set()
                continue  # read on to the end: a lab writing more words must never find the pipe full
            if word == "pause":
                self.running.clear()
            elif word == "resume":
                self.running.set()
        self.stopping.set()
        self.running.set()

    def send(self, kind: str, **payload: Any) -> None:
        self.channel.write(json.dumps({"kind": kind, **payload}, allow_nan=False, default=float) + "\n")
        self.channel.flush()

    def flush(self) -> None:
        if self._rows:
            self.send("episodes", rows=self._rows)
            self._rows = []
        self._sent = time.monotonic()

    def episode(self, row: Any) -> bool:
        final_d = float(row.final_d) if math.isfinite(row.final_d) else -1.0
        self._rows.append((int(row.step), float(row.episode_return), int(row.arrived), final_d))
        if time.monotonic() - self._sent >= EPISODE_BATCH_SECONDS:
            self.flush()
        if not self.running.is_set() and not self.stopping.is_set():
            self.flush()
            self.send("paused", step=int(row.step))
            self.running.wait()
            if not self.stopping.is_set():
                self.send("resumed", step=int(row.step))
        return self.stopping.is_set()

    def validated(self, step: int, actor: Any, result: dict[str, Any], kept: bool) -> None:
        from khepera_lab.controllers.ddpg import save_actor_checkpoint

        self.flush()
        folder = self.out / "snapshots"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"step_{step:07d}.safetensors"
        if not path.is_file():  # a validation worker wrote it already
            save_actor_checkpoint(path, actor.spec, actor.layers)
        self.send("snapshot", step=int(step), path=str(path), result=result, kept=bool(kept))


def _record_stop(out: Path, command_line: str, steps_done: int) -> None:
    """A stopped lesson's command is the command that stops where it did: ``--stop-at-step`` added to
    ``command.txt`` and ``config.json`` (not to the weights' file, which records no command line)."""
    command = f"{command_line} --stop-at-step {steps_done}"
    (out / "command.txt").write_text(command + "\n")
    config = json.loads((out / "config.json").read_text())
    config["command_line"] = command
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")


def worker_main(words: list[str], reference: list[float] | None) -> int:
    """The training process: parse ``words`` as the CLI does, send Villela's reference, train, report.

    Messages go to the real standard output; everything else the run prints goes to ``training.log``
    in its folder. An error ends it with one ``failed`` line."""
    # The lab reads this process's standard output to its end: only this process may hold it. The
    # channel is a private, non-inheritable copy; descriptor 1 itself becomes /dev/null, so that the
    # validation workers this run spawns (which inherit 0-2) cannot keep the lab's pipe open after us.
    channel = os.fdopen(os.dup(sys.stdout.fileno()), "w", buffering=1)
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, sys.stdout.fileno())
    os.close(null)
    sys.stdout = sys.stderr
    with contextlib.suppress(OSError, AttributeError):
        os.nice(LESSON_NICE)  # the lab's worlds first; its validations (spawned from here) inherit it
    try:
        from khepera_lab.cli.command import build_parser
        from khepera_lab.cli.train import training_plan

        args = build_parser().parse_args(words[1:])
        plan = training_plan(args)
        out = Path(plan["out"])
        out.mkdir(parents=True, exist_ok=True)
        log = open(out / "training.log", "w", buffering=1)  # noqa: SIM115 - the process's whole life
        sys.stdout = sys.stderr = log
        reporter = _Reporter(channel, out)
        threading.Thread(target=reporter.listen, args=(sys.stdin,), daemon=True).start()
        from khepera_lab.rl.train import run_training, villela_reference

        task = plan["task"]
        if reference is None or len(reference) != task.validation_layouts:
            reference = villela_reference(task, task.validation_layouts)
        reporter.send("reference", totals=reference)
        summary = run_training(**plan, observer=reporter, validation_nice=0)
        if reporter.stopping.is_set():
            _record_stop(out, plan["command_line"], int(summary["steps_done"]))
        reporter.flush()
        reporter.send(
            "finished",
            folder=str(out),
            steps=int(summary["steps_done"]),
            kept_step=int(summary["kept_step"]),
            stopped=reporter.stopping.is_set(),
        )
        return 0
    except BaseException as error:  # the lab must hear why, whatever it was (argparse's exit too)
        line = " ".join(str(error).split())[:300] or type(error).__name__
        with contextlib.suppress(OSError, ValueError):
            channel.write(json.dumps({"kind": "failed", "why": f"{type(error).__name__}: {line}"}) + "\n")
            channel.flush()
        return 1



def main(argv: list[str] | None = None) -> int:
    """``python -m khepera_lab.cli.lesson REQUEST``: the worker (REQUEST: JSON words and reference)."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        request = json.loads(argv[0])
        words = [str(w) for w in request["words"]]
        reference = request.get("reference")
        reference = None if reference is None else [float(v) for v in reference]
    except (IndexError, KeyError, TypeError, ValueError):
        print(json.dumps({"kind": "failed", "why": "the worker's request is not readable"}), flush=True)
        return 2
    return worker_main(words, reference)


if __name__ == "__main__":
    sys.exit(main())
