"""The lab with its worlds in worker processes (issue 21): a student's sandbox whose worker is killed is
back within 2 s with a notice, and the teacher's world does not notice."""

from __future__ import annotations

import os
import signal
import time

import numpy as np

from app.server import Lab

from .helpers import free_port, wait_for
from .test_classroom import TOKEN, as_student, as_teacher, open_sandbox


def test_a_sandbox_whose_worker_is_killed_is_back_with_a_notice_and_the_class_world_runs_on() -> None:
    with Lab("formation", port=free_port(), classroom=True, teacher_token=TOKEN, world_workers=2) as lab:
        teacher, student = as_teacher(lab), as_student(lab)
        try:
            sandbox = open_sandbox(lab, student)
            wait_for(lambda: sandbox.latest is not None and sandbox.latest.time > 1.0, what="the sandbox to run")
            class_runner, sandbox_runner = lab.class_world.runner, sandbox.runner
            assert class_runner.worker is not sandbox_runner.worker  # the class world has a worker of its own
            class_time, killed = lab.latest.time, time.monotonic()
            os.kill(sandbox_runner.worker.pid, signal.SIGKILL)
            wait_for(lambda: sandbox_runner.restarts == 1, what="the sandbox restarted")
            wait_for(lambda: sandbox.latest.time < 1.0, what="the sandbox's new run")
            wait_for(lambda: sandbox.latest.time > 0.3, what="the new run to step")
            assert time.monotonic() - killed < 2.0 + 0.3  # back within 2 s (and 0.3 s of its new run)
            wait_for(
                lambda: any("World restarted" in n for n in student.notifications()), what="the student's notice"
            )
            assert not any("World restarted" in n for n in teacher.notifications())
            assert class_runner.restarts == 0 and lab.latest.time > class_time
            assert np.isfinite(lab.class_world.achieved_rtf) and lab.class_world.achieved_rtf > 0.9
        finally:
            for wire in (teacher, student):
                wire.close()
