"""Live training (the lab's Training panel): what a lesson may set, the worker process, and the lab's side
over viser's wire format: Start, a second Start that waits, a SIGKILLed worker, forged messages from a
student, Use this policy in a student's sandbox, Download and ``run --ddpg`` on the downloaded folder.

The trainings here are real and short (1,000 steps, one validation): they check the plumbing, not the
learning. How fast a lesson beats Villela is measured in ``benchmarks/live_training.py``.
"""

from __future__ import annotations

import io
import json
import os
import shlex
import signal
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from app._viser import element_uuid, messages
from app.server import TOKEN_FIELD, Lab
from app.training import evaluation_line
from khepera_lab.cli.command import build_parser
from khepera_lab.cli.train import training_plan
from khepera_lab.rl.config import default_ddpg, default_task
from khepera_lab.rl.live import (
    LessonSettings,
    Snapshot,
    TrainingJob,
    lesson_command,
    lesson_settings,
    reward_weights,
)

from .helpers import ROOT, free_port, wait_for
from .wire import WireClient, connect, gui_set

TOKEN = "live-training-token"
SHORT = {"steps": 1000, "seed": 4}
"""A lesson that validates once (at its end) and writes its folder: the plumbing, not the learning."""


def click(wire: WireClient, handle) -> None:
    wire.send(messages.GuiUpdateMessage(uuid=element_uuid(handle), updates={"value": True}))


# ------------------------------------------------------------------------------ settings
@pytest.mark.parametrize(
    ("values", "field"),
    [
        ({"role": "pilot"}, "role"),
        ({"reward": "bonus"}, "reward"),
        ({"action": "teleport"}, "action"),
        ({"role": "leader", "action": "unicycle"}, "action"),
        ({"steps": 10**9}, "steps"),
        ({"steps": "many"}, "steps"),
        ({"seed": -1}, "seed"),
        ({"weights": {"follower_e": float("nan")}}, "weights"),
        ({"weights": {"follower_e": -5.0}}, "weights"),
        ({"weights": {"follower_e": 1e300}}, "weights"),
        ({"weights": {"leader_ds": 1.0}}, "leader_ds"),
        ({"weights": {"distance_weight": 1.0}, "reward": "paper"}, "distance_weight"),
        ({"weights": {"x" * 10_000: 1.0}}, "not a weight"),
        ({"out": "/etc"}, "out"),
        ({"task": {"features": ["e"]}}, "task"),
    ],
)
def test_a_lesson_refuses_hostile_values_in_one_line_naming_the_field(values: dict, field: str) -> None:
    with pytest.raises(ValueError) as refused:
        lesson_settings(values)
    message = str(refused.value)
    assert field in message and "\n" not in message and len(message) < 300


def test_a_lesson_is_a_train_command_line_and_nothing_else() -> None:
    settings = lesson_settings(
        {"reward": "paper", "weights": {"follower_e": 4.5, "follower_vd": 20}, "steps": 3000, "seed": 7}
    )
    assert settings.chosen_weights() == {"follower_e": 4.5, "follower_vd": 20.0}
    words = lesson_command(settings, Path("/tmp/lesson"))
    assert words[:3] == ["khepera-lab", "train", "follower"]
    plan = training_plan(build_parser().parse_args(words[1:]))
    task, ddpg = plan["task"], plan["ddpg"]
    assert plan["seed"] == 7 and plan["steps"] == 3000 and plan["out"] == Path("/tmp/lesson")
    assert task.rewards["follower_e"] == 4.5 and task.rewards["follower_vd"] == 20.0
    # The paper's reward exactly: every added term is 0.
    assert (task.distance_weight, task.heading_fade, task.arrival_bonus, task.conflict_weight) == (0, 0, 0, 0)
    assert ddpg.fast_updates and ddpg.smooth_temporal == 0 and task.validate_every == 1000
    # The lesson's words are the command line the run records (its command.txt), and that, parsed
    # again, is the same run.
    assert plan["command_line"] == shlex.join(words)
    again = training_plan(build_parser().parse_args(shlex.split(plan["command_line"])[1:]))
    assert again["command_line"] == plan["command_line"] and again["task"] == task and again["ddpg"] == ddpg
    shaped = reward_weights("leader", "shaped")
    assert {"leader_e", "leader_vd", "leader_ds", "d_s_weight"} <= set(shaped)
    # A leader lesson starts from the follower as it is: the recipe's waiting prior and anchor are off,
    # so what the leader learns is the reward's doing.
    leader_words = lesson_command(lesson_settings({"role": "leader"}), Path("/tmp/l"))
    leader = training_plan(build_parser().parse_args(leader_words[1:]))
    assert leader["task"].init_wait_gain == 0.0 and leader["ddpg"].anchor_weight == 0.0
    assert leader["task"].init_law == "none" and leader["task"].init_policy == "follower"
    assert leader["command_line"] == shlex.join(leader_words)
    # A follower lesson learns from scratch, at DDPG's usual pace (the recipe fine-tunes a law prior).
    follower = training_plan(build_parser().parse_args(lesson_command(lesson_settings({}), Path("/tmp/f"))[1:]))
    assert follower["task"].init_law == "none" and follower["task"].init_policy is None
    assert follower["ddpg"].anchor_weight == 0.0 and follower["ddpg"].critic_warmup_updates == 0
    assert default_task("leader").init_wait_gain > 0 and default_ddpg("leader").anchor_weight > 0


def validated(iae: list[float], arrivals: float = 1.0, stalls: float = 0.0, collisions: float = 0.0) -> Snapshot:
    result = {"layout_total_iae": iae, "formation_arrivals": arrivals, "formation_stalls": stalls,
              "formation_collisions": collisions}
    return Snapshot(step=4200, path=Path("step.safetensors"), median_total_iae=float(np.median(iae)),
                    villela_median_total_iae=67.3, beats=0.75, result=result, kept=True)


def test_a_snapshot_beats_villela_only_with_a_lower_iae_and_every_robot_arriving_unstalled() -> None:
    assert validated([41.2, 95.2, 39.0, 61.0]).beats_villela
    assert not validated([70.0, 95.2, 69.0, 81.0]).beats_villela  # ratio above 1
    stalled = validated([41.2, 95.2, 39.0, 61.0], stalls=0.25)  # the lesson's seed 0 at step 4,200
    assert not stalled.beats_villela and stalled.ratio < 1.0
    assert "does not beat Villela yet (0.25 stalled robots per layout)" in evaluation_line([stalled])
    short = validated([41.2, 95.2, 39.0, 61.0], arrivals=0.75, collisions=0.5)
    assert short.shortfalls == ["the leader misses its goal on 25% of the layouts", "0.5 collisions per layout"]
    assert "**beats Villela**" in evaluation_line([validated([41.2, 95.2, 39.0, 61.0])])


def test_train_refuses_a_bad_reward_weight_in_one_line() -> None:
    for bad in ("bogus=1", "follower_e=nan", "follower_e=many"):
        done = subprocess.run(
            [sys.executable, "-m", "khepera_lab.cli", "train", "follower", "--reward-weight", bad, "--steps", "10"],
            capture_output=True, text=True, timeout=120, cwd=ROOT,
        )
        assert done.returncode == 2, done.stderr
        assert "--reward-weight" in done.stderr and "Traceback" not in done.stderr
        assert len(done.stderr.strip().splitlines()) == 1


# -------------------------------------------------------------------------------- worker
@pytest.mark.slow
def test_the_worker_streams_its_run_and_its_command_gives_the_same_weights(tmp_path: Path) -> None:
    kinds: list[str] = []
    job = TrainingJob(LessonSettings(**SHORT), tmp_path / "lab", on_change=lambda _, kind: kinds.append(kind))
    job.start()
    assert job.wait(300), f"the training did not end: {job.state}"
    assert job.state == "finished", job.why
    assert {"reference", "episodes", "snapshot", "finished"} <= set(kinds)
    assert job.reference is not None and len(job.reference) == 4 and all(v > 0 for v in job.reference)
    assert job.step == 1000 and len(job.curve) >= 3
    snapshot = job.snapshots[-1]
    assert snapshot.path.is_file() and snapshot.path.parent == (tmp_path / "lab" / "snapshots").resolve()
    assert snapshot.ratio is not None and np.isfinite(snapshot.ratio)
    for name in ("policy.safetensors", "config.json", "command.txt", "learning_curve.csv", "learning_curve.png"):
        assert (tmp_path / "lab" / name).is_file(), name
    command = (tmp_path / "lab" / "command.txt").read_text().strip()
    assert command == job.command_line
    # The same command on the command line (another folder): the same weights.
    words = shlex.split(command)
    words[words.index("--out") + 1] = str(tmp_path / "cli")
    done = subprocess.run(
        [sys.executable, "-m", "khepera_lab.cli", *words[1:]], capture_output=True, text=True, timeout=600, cwd=ROOT
    )
    assert done.returncode == 0, done.stderr[-2000:]
    lab_weights = load_file(tmp_path / "lab" / "policy.safetensors")
    cli_weights = load_file(tmp_path / "cli" / "policy.safetensors")
    assert lab_weights.keys() == cli_weights.keys()
    for key in lab_weights:
        np.testing.assert_array_equal(lab_weights[key], cli_weights[key], err_msg=key)


@pytest.mark.slow
def test_validating_in_a_worker_process_keeps_the_same_actor_as_in_line(tmp_path: Path) -> None:
    from khepera_lab.rl.config import default_ddpg, default_task
    from khepera_lab.rl.train import run_training

    summaries = {}
    for workers in (0, 1):
        task = default_task("follower")
        task.validate_every, task.validation_layouts, task.init_law = 300, 1, "none"
        ddpg = default_ddpg("follower")
        ddpg.learning_starts, ddpg.envs = 200, 1  # the single env: an episode (and a validation) every 300 steps
        summaries[workers] = run_training(
            "follower", tmp_path / str(workers), seed=2, steps=900, task=task, ddpg=ddpg, progress=False,
            eval_episodes=0, validation_workers=workers,
        )
    assert summaries[0]["validations"] == summaries[1]["validations"]
    assert len(summaries[0]["validations"]) >= 3 and summaries[0]["kept_step"] == summaries[1]["kept_step"]
    assert sorted(p.name for p in (tmp_path / "1" / "snapshots").iterdir())  # the worker read these
    inline, pooled = (load_file(tmp_path / str(w) / "policy.safetensors") for w in (0, 1))
    for key in inline:
        np.testing.assert_array_equal(inline[key], pooled[key], err_msg=key)


# ----------------------------------------------------------------------------------- lab
@pytest.fixture
def single() -> Iterator[Lab]:
    with Lab("formation", port=free_port(), speed=2.0) as running:
        running.class_world.view.surface = True
        yield running


@pytest.fixture
def classroom(tmp_path: Path) -> Iterator[Lab]:
    with Lab("formation", port=free_port(), speed=2.0, classroom=True, teacher_token=TOKEN,
             sandboxes_per_address=3, training_dir=tmp_path / "training") as running:
        yield running


def teacher_of(lab: Lab) -> WireClient:
    wire = connect(lab)
    gui_set(wire, TOKEN_FIELD, TOKEN)
    wait_for(lambda: wire.session.training_panel is not None, what="the teacher's Training panel")
    return wire


def start(wire: WireClient, **fields: object) -> None:
    """Set the Training panel's ``steps``/``seed`` fields as a browser does, then press Start."""
    panel = wire.session.training_panel
    for name, value in fields.items():
        gui_set(wire, getattr(panel, name), value)
    wait_for(lambda: all(getattr(panel, k).value == v for k, v in fields.items()), what="the fields")
    click(wire, panel.start)


def process_group_alive(group: int) -> bool:
    try:
        os.killpg(group, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow
def test_a_killed_worker_leaves_the_lab_up_and_a_new_start_works(single: Lab, tmp_path: Path) -> None:
    wire = connect(single)
    wait_for(lambda: wire.session.drawn, what="the panel")
    panel = wire.session.training_panel
    assert panel is not None  # a single-user lab: whoever opens it may train
    start(wire, seed=1)
    job = wait_for(lambda: single.training.current, what="the job")
    wait_for(lambda: job.state == "running" and job.curve, 120, "the training to run")
    # A second Start while one runs waits, and says why.
    click(wire, panel.start)
    wait_for(lambda: any("It waits" in n for n in wire.notifications()), what="the queued notice")
    assert len(single.training.pending) == 1 and len(single.training.running) == 1
    # Killed once its validation worker runs (a child that inherited its output could keep the lab's
    # pipe open): the lab sees it die, and nothing of its process group is left.
    wait_for(lambda: job.snapshots, 120, "the first snapshot")
    frames = single.class_world.frames_rendered
    group = job.pid
    os.kill(job.pid, signal.SIGKILL)
    wait_for(lambda: job.state == "failed", 30, "the lab to see the worker die")
    assert "exit code -9" in job.why
    wait_for(lambda: not process_group_alive(group), 30, "the worker's validation processes to end")
    wait_for(lambda: any("Training ended" in n and "-9" in n for n in wire.notifications()), what="the notice")
    # The lab is untouched: it keeps drawing, and the waiting Start runs now.
    wait_for(lambda: single.class_world.frames_rendered > frames + 5, what="the lab to keep drawing")
    assert single.error is None
    second = wait_for(lambda: single.training.current is not job and single.training.current, what="the next job")
    wait_for(lambda: second.state == "running" and second.snapshots, 120, "the queued training to validate")
    click(wire, panel.stop)
    for _ in range(50):  # clicks on Pause after Stop change nothing and never block the lab
        click(wire, panel.pause)
    wait_for(lambda: second.ended, 120, "the stop")
    assert second.state == "stopped" and (second.folder / "policy.safetensors").is_file()
    # A stopped lesson's command stops where it did, and trains the same weights on the command line.
    command = (second.folder / "command.txt").read_text().strip()
    assert command.endswith(f"--stop-at-step {second.step}"), (command, second.step)
    words = shlex.split(command)
    words[words.index("--out") + 1] = str(tmp_path / "cli")
    done = subprocess.run(
        [sys.executable, "-m", "khepera_lab.cli", *words[1:], "--no-progress"],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    lab_weights = load_file(second.folder / "policy.safetensors")
    cli_weights = load_file(tmp_path / "cli" / "policy.safetensors")
    assert lab_weights.keys() == cli_weights.keys()
    assert all(np.array_equal(lab_weights[key], cli_weights[key]) for key in lab_weights)


def test_forged_training_messages_from_a_student_change_nothing(classroom: Lab) -> None:
    teacher = teacher_of(classroom)
    student = connect(classroom)
    wait_for(lambda: student.session.drawn, what="the student's panel")
    assert student.session.training_panel is None
    assert "Step budget" not in student.labels.values() and "Start training" not in student.labels.values()
    panel = teacher.session.training_panel
    before = panel.values()
    # The student forges updates to the teacher's own controls (it can learn no ids but guesses them).
    for handle, value in ((panel.steps, 200_000), (panel.seed, 99), (panel.weights["follower_e"], 0.0),
                          (panel.role, "leader")):
        student.send(messages.GuiUpdateMessage(uuid=element_uuid(handle), updates={"value": value}))
    for handle in (panel.start, panel.stop, panel.pause, panel.use, panel.download):
        click(student, handle)
    # ... and a request that reached the lab's own entry points is authorised there, when it acts.
    student.session.start_training({"steps": 1000})
    student.session.use_training("stolen")
    student.session.download_training()
    wait_for(lambda: any("Only the teacher trains" in n for n in student.notifications()), what="the refusal")
    assert classroom.training.jobs == [] and classroom.training.policies == {}
    assert panel.values() == before
    # A teacher's hostile value (typed past the field's bounds) is one line, and starts nothing.
    teacher.session.start_training({**before, "steps": 10**12})
    wait_for(lambda: any("Training not started" in n and "steps" in n for n in teacher.notifications()),
             what="the teacher's notice")
    assert classroom.training.jobs == []


@pytest.mark.slow
def test_use_this_policy_reaches_a_students_sandbox_and_download_runs(classroom: Lab, tmp_path: Path) -> None:
    teacher = teacher_of(classroom)
    student = connect(classroom)
    wait_for(lambda: student.session.drawn, what="the student's panel")
    click(student, student.session.panels.sandbox_button)
    sandbox = wait_for(lambda: classroom.sandboxes.get(student.client_id), what="the sandbox")
    wait_for(lambda: student.session.world is sandbox and student.session.drawn, what="the student in the sandbox")
    start(teacher, **SHORT)
    job = wait_for(lambda: classroom.training.current, what="the job")
    wait_for(lambda: job.ended, 300, "the training to end")
    assert job.state == "finished", job.why
    # The class world's surfaces are the last snapshot's, and stay until the world is reset.
    tracker = classroom.class_world.surface_tracker
    # The job's end reaches viser's loop as its own message, after the last snapshot may have been drawn.
    wait_for(lambda: tracker.override is not None and f"step {job.snapshots[-1].step:,}" in tracker.override[0]
             and tracker.override_until_reset, what="the last snapshot's surfaces, kept until a reset")
    panel = teacher.session.training_panel
    wait_for(lambda: not panel.use.disabled, what="Use this policy to be enabled")
    gui_set(teacher, "Name", "lesson-1")
    wait_for(lambda: panel.name.value == "lesson-1", what="the name")
    click(teacher, panel.use)
    label = "DDPG · lesson-1"
    wait_for(lambda: label in student.session.panels.follower_controller.options, what="the student's menu")
    gui_set(student, "Followers", label)
    wait_for(lambda: sandbox.latest is not None
             and str(classroom.training.folder) in str(getattr(sandbox.latest.controller_configs[1], "policy", "")),
             what="the sandbox's followers on the kept policy")
    assert classroom.latest.controller_configs[1].type == "villela"  # the class world is the teacher's
    # Try it: the newest snapshot drives the class world's followers; switched off, Villela is back.
    gui_set(teacher, panel.try_it, True)
    snapshot = str(job.snapshots[-1].path)
    wait_for(lambda: all(getattr(c, "policy", None) == snapshot for c in classroom.latest.controller_configs[1:]),
             what="the snapshot on the class world's followers")
    assert classroom.latest.controller_configs[0].type == "villela"  # a follower lesson leaves the leader
    gui_set(teacher, panel.try_it, False)
    wait_for(lambda: classroom.latest.controller_configs[1].type == "villela", what="Villela back")
    # Download: the folder as `train` writes it, which `run --ddpg` runs.
    transfers = len(teacher.messages("FileTransferStartDownload"))
    click(teacher, panel.download)
    wait_for(lambda: len(teacher.messages("FileTransferStartDownload")) > transfers, what="the download")
    transfer = teacher.messages("FileTransferStartDownload")[-1]

    def parts() -> list[dict]:
        return [m for m in teacher.messages("FileTransferPart") if m["transfer_uuid"] == transfer["transfer_uuid"]]

    wait_for(lambda: len(parts()) == transfer["part_count"], what="every part of the download")
    content = b"".join(m["content"] for m in sorted(parts(), key=lambda m: m["part_index"]))
    with zipfile.ZipFile(io.BytesIO(content)) as archive:
        archive.extractall(tmp_path / "download")
    folder = next((tmp_path / "download").iterdir())
    assert {"policy.safetensors", "config.json", "command.txt", "learning_curve.csv", "learning_curve.png"} <= {
        p.name for p in folder.iterdir()
    }
    assert json.loads((folder / "config.json").read_text())["role"] == "follower"
    done = subprocess.run(
        [sys.executable, "-m", "khepera_lab.cli", "run", "formation", "--ddpg", str(folder), "--duration", "5",
         "--out", str(tmp_path / "run")],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert str(folder / "policy.safetensors") in (tmp_path / "run" / "scenario.yaml").read_text()
    classroom.class_world.reset()
    wait_for(lambda: tracker.override is None, what="the robots' own surfaces after a reset")


def damaged_archives(checkpoint: bytes) -> dict[str, bytes]:
    """Zipped folders whose one policy.safetensors cannot be read: its deflate stream corrupted, flagged
    encrypted, or packed with a compression method zipfile does not know."""
    clean = io.BytesIO()
    with zipfile.ZipFile(clean, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("run/policy.safetensors", checkpoint)
    data = clean.getvalue()
    header = zipfile.sizeFileHeader + len("run/policy.safetensors")
    corrupt = bytearray(data)
    corrupt[header + 5 : header + 40] = b"\xff" * 35
    def patched(offset_in_local: int, offset_in_central: int, value: bytes) -> bytes:
        out = bytearray(data)
        central = data.rindex(b"PK\x01\x02")
        out[offset_in_local : offset_in_local + len(value)] = value
        out[central + offset_in_central : central + offset_in_central + len(value)] = value
        return bytes(out)
    return {
        "corrupt.zip": bytes(corrupt),
        "encrypted.zip": patched(6, 8, b"\x01\x00"),  # general purpose flag bit 0
        "unknown-method.zip": patched(8, 10, b"\x63\x00"),  # method 99 (AES)
    }


def test_a_policy_upload_is_kept_for_every_world_or_refused_in_one_line(classroom: Lab, tmp_path: Path) -> None:
    from khepera_lab.model.assets import resolve_policy

    teacher = teacher_of(classroom)
    student = connect(classroom)
    wait_for(lambda: student.session.drawn, what="the student's panel")
    shipped = resolve_policy("follower").read_bytes()
    folder = io.BytesIO()
    with zipfile.ZipFile(folder, "w") as archive:
        archive.writestr("run/policy.safetensors", shipped)
        archive.writestr("run/config.json", "{}")
    twice = io.BytesIO()
    with zipfile.ZipFile(twice, "w") as archive:
        archive.writestr("a/policy.safetensors", shipped)
        archive.writestr("b/policy.safetensors", shipped)
    bad = {
        **damaged_archives(shipped),
        "garbage.safetensors": b"not a checkpoint at all",
        "passwd.safetensors": b"root:x:0:0:root:/root:/bin/bash\n" * 10,
        "huge.safetensors": b"0" * 5_000_000,
        "empty.zip": b"PK\x05\x06" + b"\x00" * 18,
        "twice.zip": twice.getvalue(),
        "broken.zip": b"PK\x03\x04 broken",
    }
    for name, content in bad.items():
        teacher.session.upload_policy(name, content)
    wait_for(lambda: sum("Policy not loaded" in n for n in teacher.notifications()) >= len(bad), what="the refusals")
    refusals = [n for n in teacher.notifications() if "Policy not loaded" in n]
    assert all("\n" not in n and len(n) < 320 and "incoming-" not in n for n in refusals), refusals
    assert classroom.loop.failures == 0, classroom.loop.last_failure
    assert classroom.training.policies == {}
    assert not any(p.name.startswith("incoming-") for p in (tmp_path / "training").iterdir())
    # A student may not add a policy to every world's menu, whatever the file.
    student.session.upload_policy("mine.safetensors", shipped)
    wait_for(lambda: any("Only the teacher trains" in n for n in student.notifications()), what="the refusal")
    # The teacher's good uploads: a checkpoint, and a zipped folder as Download gives it.
    teacher.session.upload_policy("../../evil name!.safetensors", shipped)
    teacher.session.upload_policy("lesson-folder.zip", folder.getvalue())
    # A kept policy's name is a folder's: '..' and '.' are refused and touch nothing.
    for name in ("..", ".", "../x", ".hidden"):
        teacher.session.use_training(name)
    wait_for(lambda: sum("must be 1-40 letters" in n for n in teacher.notifications()) >= 4, what="the name refusals")
    assert (tmp_path / "training").is_dir()
    for label in ("DDPG · evil_name", "DDPG · lesson-folder"):
        wait_for(lambda label=label: label in student.session.panels.follower_controller.options, what=label)
    kept = classroom.training.policies["DDPG · evil_name"].folder
    assert kept.parent == tmp_path / "training" / "uploads" and (kept / "policy.safetensors").read_bytes() == shipped
