"""A lesson in real browsers: the teacher trains a follower from the Training panel, then a student
drives with it in a sandbox.

Within 90 s of the teacher's click on Start: the curve of the snapshots against Villela has risen,
the control surfaces beside the arena have changed (the pixels of the newest snapshot's surfaces
differ from the first one's), and the evaluation line says the snapshot beats Villela. Then **Use this
policy** makes it selectable in the student's sandbox, and **Download** gives a folder that
``khepera-lab run formation --ddpg FOLDER`` runs. The student opens the lab once the lesson is trained
(a second software-rendered page on this machine's 2 cores starves the lesson's validations). A
screenshot of the teacher's page mid-training goes to ``KHEPERA_SCREENSHOTS`` (default: the test's
temporary folder).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import Browser, BrowserContext, Locator, Page

from app.server import Lab
from app.surface_view import surface_extent
from app.training import VERSUS_TITLE
from tests.browser.conftest import RENDER_HZ, LabPage, new_context
from tests.helpers import ROOT, free_port, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.slow]

TOKEN = "training-browser-token"
LESSON_DEADLINE = 90.0
"""Seconds from Start within which the lesson must beat Villela (the issue's bar)."""


@pytest.fixture(scope="module")
def classroom() -> Iterator[Lab]:
    with Lab("formation", port=free_port(), speed=1.0, classroom=True, teacher_token=TOKEN,
             sandboxes_per_address=5, render_hz=RENDER_HZ, sandbox_render_hz=RENDER_HZ) as running:
        running.class_world.view.surface = True  # the surfaces are what the class watches form
        yield running


BROWSER_NICE = 10
"""A class's browsers run on their own machines; here they share the lab's 2 cores, and software WebGL
drawing the control surfaces takes a core's worth, so this module runs Chromium at the niceness of the
lesson's validations (the lab and the lesson's trainer stay at 0)."""


def set_chromium_niceness(value: int) -> int:
    """Set the niceness of every Chromium process on this machine (pages opened later inherit it)."""
    count = 0
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            program = (entry / "cmdline").read_bytes().split(b"\0")[0]
            if program.endswith(b"chromium"):
                os.setpriority(os.PRIO_PROCESS, int(entry.name), value)
                count += 1
        except OSError:  # the process ended, or is not ours
            continue
    return count


@pytest.fixture(scope="module")
def teacher(browser: Browser, classroom: Lab) -> Iterator[LabPage]:
    assert set_chromium_niceness(BROWSER_NICE) > 0, "no Chromium process found"
    context = new_context(browser, accept_downloads=True)
    page = LabPage(classroom, context.new_page(), query=f"?teacher={TOKEN}")
    wait_for(lambda: getattr(classroom.sessions.get(page.client_id), "teacher", False), what="the teacher")
    yield page
    context.close()
    set_chromium_niceness(0)


@pytest.fixture(scope="module")
def student_context(browser: Browser) -> Iterator[BrowserContext]:
    """The student's browser; their page opens once the lesson is trained (two software-rendered pages
    on this machine's 2 cores would starve the lesson's validations, not the lab)."""
    context = new_context(browser)
    yield context
    context.close()


def surface_patch(page: LabPage, path: Path) -> np.ndarray:
    """The screenshot's pixels over the control surfaces (the box their corners project to)."""
    page.screenshot(path)
    corners = [page.project(tuple(corner)) for corner in surface_extent(page.lab.class_world.arena)]
    xs, ys = zip(*corners, strict=True)
    image = np.asarray(Image.open(path).convert("RGB")).astype(float)
    height, width = image.shape[:2]
    x0, x1 = int(max(0, min(xs))), int(min(width, max(xs)))
    y0, y1 = int(max(0, min(ys))), int(min(height, max(ys)))
    assert x1 - x0 > 20 and y1 - y0 > 20, f"the surfaces are off the page: {(x0, x1, y0, y1)}"
    return image[y0:y1, x0:x1]


def shown_snapshot_step(lab: Lab) -> int:
    """The training step of the snapshot whose surfaces the class world shows (-1: none)."""
    override = lab.class_world.surface_tracker.override
    found = re.search(r"step ([\d,]+)", override[0]) if override is not None else None
    return int(found.group(1).replace(",", "")) if found else -1


def test_a_lesson_beats_villela_on_screen_and_is_kept(
    teacher: LabPage, student_context: BrowserContext, classroom: Lab, tmp_path: Path
) -> None:
    shots = Path(os.environ.get("KHEPERA_SCREENSHOTS") or tmp_path)
    shots.mkdir(parents=True, exist_ok=True)
    # The teacher opens the Training panel and presses Start.
    page = teacher.page
    page.get_by_text("Training (DDPG, live)", exact=True).first.click()
    page.get_by_role("button", name="Start training", exact=True).click()
    pressed = time.monotonic()
    job = wait_for(lambda: classroom.training.current, 30, "the training to start")
    wait_for(lambda: job.snapshots, LESSON_DEADLINE, "the first snapshot")
    first_step = job.snapshots[0].step
    wait_for(lambda: classroom.class_world.surface_tracker.override is not None
             and f"{first_step:,}" in classroom.class_world.surface_tracker.override[0], 30, "its surfaces")
    first = settled_patch(teacher, tmp_path / "surface_first.png")

    deadline = pressed + LESSON_DEADLINE
    while not any(s.beats_villela for s in job.snapshots):
        assert job.state in ("starting", "running"), f"the training ended first: {job.state} {job.why}"
        assert time.monotonic() < deadline, (
            f"no snapshot beat Villela within {LESSON_DEADLINE:.0f} s of Start: "
            f"{[(s.step, round(s.ratio or 0, 2)) for s in job.snapshots]}"
        )
        time.sleep(0.2)
    # ... and the page says so (the evaluation line of the newest snapshot, or of the one that did).
    page.get_by_text("beats Villela", exact=False).first.wait_for(timeout=max(1.0, deadline - time.monotonic()) * 1e3)
    beaten = next(s for s in job.snapshots if s.beats_villela)
    print(f"step {beaten.step:,} beat Villela on screen {time.monotonic() - pressed:.1f} s after Start")
    teacher.screenshot(shots / "training_panel_mid_training.png")
    # The curve rose: Villela's median IAE over the snapshots', as the page was sent it, from the first
    # snapshot to the one that beats; the training episodes' curve is drawn beside it.
    panel = teacher_panel(classroom, teacher)
    _steps, better, _one = (np.asarray(s) for s in panel.versus.data)
    assert len(better) >= 2 and better[-1] > 1.0 > better[0], better
    assert len(panel.curve.data[1]) >= 5
    for title in (VERSUS_TITLE, "Learning curve (training episodes)"):
        page.get_by_text(title, exact=True).first.wait_for()
    # The surfaces changed: the newest snapshot's differ from the first one's, pixel by pixel.
    newest = job.snapshots[-1].step
    assert newest > first_step
    # Redrawn for that snapshot or a newer one (the lab draws only the newest due, so one that came after
    # it within the redraw period replaces it).
    wait_for(lambda: shown_snapshot_step(classroom) >= newest, 30, "redraw")
    changes: list[float] = []

    def surfaces_changed() -> bool:
        later = surface_patch(teacher, tmp_path / "surface_later.png")
        changes.append(float(np.mean(np.abs(later - first).max(axis=2) > 30)))
        return changes[-1] > 0.01

    wait_for(surfaces_changed, 30, f"the surfaces' pixels to change (share changed, by screenshot: {changes})")

    # Use this policy: the student can pick it in the sandbox.
    name_field = text_field(page, "Name")
    name_field.fill("lesson")
    name_field.press("Enter")
    wait_for(lambda: teacher_panel(classroom, teacher).name.value == "lesson", what="the name")
    page.get_by_role("button", name="Use this policy", exact=True).click()
    wait_for(lambda: "DDPG · lesson" in classroom.training.policies, what="the kept policy")
    page.get_by_role("button", name="Stop training", exact=True).click()
    wait_for(lambda: job.ended, 120, "the training to stop")
    assert job.state in ("stopped", "finished"), job.why

    # A student picks it in a sandbox of their own.
    student = LabPage(classroom, student_context.new_page())
    student.page.get_by_role("button", name="My sandbox").click()
    sandbox = wait_for(lambda: classroom.sandboxes.get(student.client_id), what="the sandbox")
    student.page.get_by_role("button", name="Back to the class").wait_for()
    student.page.get_by_label("Followers").click()
    student.page.get_by_role("option", name="DDPG · lesson").click()
    wait_for(lambda: "policies/lesson" in str(getattr(sandbox.latest.controller_configs[1], "policy", "")),
             what="the sandbox's followers on the lesson's policy")

    # Download: the folder `train` writes, which `run --ddpg` runs.
    wait_for(lambda: not teacher_panel(classroom, teacher).download.disabled, what="Download to be enabled")
    with page.expect_download() as download:
        page.get_by_role("button", name="Download its folder", exact=True).click()
    archive = tmp_path / "lesson.zip"
    download.value.save_as(archive)
    with zipfile.ZipFile(archive) as opened:
        opened.extractall(tmp_path / "download")
    folder = next((tmp_path / "download").iterdir())
    names = {p.name for p in folder.iterdir()}
    assert {"policy.safetensors", "config.json", "command.txt", "learning_curve.csv", "learning_curve.png"} <= names
    done = subprocess.run(
        [sys.executable, "-m", "khepera_lab.cli", "run", "formation", "--ddpg", str(folder), "--duration", "5",
         "--out", str(tmp_path / "run")],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert teacher.errors == [] and student.errors == []


def settled_patch(page: LabPage, path: Path, timeout: float = 30.0) -> np.ndarray:
    """The surfaces' pixels once the page has drawn them: two screenshots in a row that agree."""
    patches = [surface_patch(page, path)]

    def settled() -> bool:
        patches.append(surface_patch(page, path))
        before, now = patches[-2], patches[-1]
        return before.shape == now.shape and float(np.mean(np.abs(now - before).max(axis=2) > 30)) < 0.002

    wait_for(settled, timeout, "the surfaces to be drawn")
    return patches[-1]


def text_field(page: Page, label: str) -> Locator:
    """The input of a viser text field: its <label for=...> names an id the input does not carry
    (viser 1.x), so the input is found beside its label's text instead."""
    return page.locator(
        f"xpath=//label[normalize-space(text())='{label}']"
        "/ancestor::div[contains(@class, 'mantine-Flex-root')][1]//input"
    )


def teacher_panel(classroom: Lab, teacher: LabPage):
    return classroom.sessions[teacher.client_id].training_panel
