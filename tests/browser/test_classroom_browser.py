"""The classroom in real browsers: a teacher's page (with the token in its URL) and a student's page.

Checks what a raw websocket client cannot: a student is shown none of the teacher's controls, the sandbox
and the class world are drawn only where they belong (pixels of the leader's orange where each one's
leader is, none where the other's is), the teacher's buttons reach the student's sandbox, a run
downloads as a zip whose CSV rows are the run's, and a good and a bad scenario file upload as specified.
Screenshots of both pages go to ``KHEPERA_SCREENSHOTS`` (default: the test's temporary folder).
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser

from app.server import UPLOAD_DONE_TEXT, Lab
from khepera_lab.experiments.recorder import COLUMNS
from tests.browser.conftest import RENDER_HZ, LabPage, new_context
from tests.browser.test_lab_browser import orange_pixels_near
from tests.helpers import free_port, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.slow]

TOKEN = "browser-test-token"
SEEN_UPLOAD_DONE = """text => {
  window.__uploadDoneSeen = false;
  new MutationObserver(() => {
    for (const note of document.querySelectorAll('.mantine-Notification-root'))
      if (note.textContent.includes(text) && getComputedStyle(note).display !== 'none') window.__uploadDoneSeen = true;
  }).observe(document.body, {childList: true, subtree: true, characterData: true});
}"""
SEEN = 8
"""Leader-orange pixels near a robot's place that count as the robot being drawn there."""
CORNER = (1.3, 0.95)
"""Where the sandbox's own scenario puts its only robot, far from the class's formation."""


@pytest.fixture(scope="module")
def classroom() -> Iterator[Lab]:
    with Lab("formation", port=free_port(), speed=2.0, classroom=True, teacher_token=TOKEN,
             sandboxes_per_address=5,  # every test browser is on 127.0.0.1
             render_hz=RENDER_HZ, sandbox_render_hz=RENDER_HZ) as running:
        running.class_world.view.surface = False  # software WebGL and the big surfaces: see conftest
        yield running


@pytest.fixture(scope="module")
def pages(browser: Browser, classroom: Lab) -> Iterator[tuple[LabPage, LabPage]]:
    teacher_context = new_context(browser, accept_downloads=True)
    student_context = new_context(browser, accept_downloads=True)
    teacher = LabPage(classroom, teacher_context.new_page(), query=f"?teacher={TOKEN}")
    teacher_session = lambda: classroom.sessions.get(teacher.client_id)  # noqa: E731
    wait_for(lambda: getattr(teacher_session(), "teacher", False), what="the teacher's token to count")
    student = LabPage(classroom, student_context.new_page())
    yield teacher, student
    teacher_context.close()
    student_context.close()


@pytest.fixture(scope="module")
def screenshots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = Path(os.environ.get("KHEPERA_SCREENSHOTS") or tmp_path_factory.mktemp("screens"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def open_folder(page, title: str) -> None:
    """Expand a collapsed panel folder (its controls are not in the page until then)."""
    page.get_by_text(title, exact=True).first.click()


def test_the_student_watches_and_the_teacher_drives(pages: tuple[LabPage, LabPage], classroom: Lab) -> None:
    teacher, student = pages
    student.page.get_by_role("button", name="My sandbox").wait_for()
    # A student is shown only what a student can use: none of the teacher's controls, greyed or not.
    for label in ("Cooperative", "Scenario", "Speed ×", "Leader", "Packet loss"):
        assert student.page.get_by_label(label, exact=True).count() == 0, label
    for button in ("Pause", "Play", "Reset", "Step", "Box", "Clear trails"):
        assert student.page.get_by_role("button", name=button, exact=True).count() == 0, button
    for folder in ("Formation control", "Target & obstacles", "View"):
        assert student.page.get_by_text(folder, exact=True).count() == 0, folder
    student.page.get_by_text("read-only", exact=False).first.wait_for()
    teacher.page.get_by_role("button", name="Push", exact=True).wait_for()
    assert teacher.page.get_by_label("Cooperative", exact=True).is_enabled()
    before = classroom.latest.cooperative
    mode = {True: "cooperative ·", False: "non-cooperative ·"}
    teacher.page.get_by_label("Cooperative", exact=True).click()
    wait_for(lambda: classroom.latest.cooperative is (not before), what="the teacher's click")
    # The student reads the class's mode off the status line.
    student.page.get_by_text(re.compile(rf"(?<![-\w]){mode[not before]}")).first.wait_for()
    teacher.page.get_by_label("Cooperative", exact=True).click()
    wait_for(lambda: classroom.latest.cooperative is before, what="back")
    student.page.get_by_text(re.compile(rf"(?<![-\w]){mode[before]}")).first.wait_for()
    teacher.page.get_by_role("button", name="Pause", exact=True).click()
    student.page.get_by_text("paused by the teacher", exact=False).first.wait_for()
    assert teacher.page.get_by_text("paused by the teacher", exact=False).count() == 0
    teacher.page.get_by_role("button", name="Play", exact=True).click()
    wait_for(lambda: not classroom.class_world.paused, what="the class to play again")
    assert teacher.errors == [] and student.errors == []


def test_a_sandbox_is_drawn_only_for_its_student(
    pages: tuple[LabPage, LabPage], classroom: Lab, tmp_path: Path, screenshots: Path
) -> None:
    teacher, student = pages
    teacher.page.get_by_role("button", name="Pause", exact=True).click()
    wait_for(lambda: classroom.class_world.settled, what="the class world to pause")
    class_leader = tuple(classroom.latest.poses[0, :2])
    student.page.get_by_role("button", name="My sandbox").click()
    sandbox = wait_for(lambda: classroom.sandboxes.get(student.client_id), what="the sandbox")
    sandbox.view.surface = False
    student.page.get_by_role("button", name="Back to the class").wait_for()
    # The student loads a one-robot scenario whose robot waits in a corner, far from the class's robots.
    source = tmp_path / "corner.yaml"
    source.write_text(
        f"name: corner\nrobots: [{{name: leader, role: leader, x: {CORNER[0]}, y: {CORNER[1]}, theta: 0.0}}]\n"
        f"target: {{x: {CORNER[0]}, y: {CORNER[1]}}}\n"
    )
    open_folder(student.page, "Save and load")
    with student.page.expect_file_chooser() as chooser:
        student.page.get_by_text("Load a scenario (YAML)").click()
    chooser.value.set_files(str(source))
    wait_for(lambda: sandbox.latest is not None and sandbox.latest.scenario.name == "corner", what="the upload")
    student.page.get_by_text("loaded").first.wait_for()
    corner = (*CORNER, 0.0)
    leader = (*class_leader, 0.0)

    # A robot is about 20 px across at this window size (the camera frames the whole arena beside the
    # panel): its orange shows as a few dozen pixels, fewer when the page renders at a lowered resolution.
    def student_sees_only_the_sandbox() -> bool:
        shot = student.screenshot(screenshots / "student_sandbox.png")
        return (
            orange_pixels_near(shot, student.project(corner)) > SEEN
            and orange_pixels_near(shot, student.project(leader)) == 0
        )

    def teacher_sees_only_the_class() -> bool:
        shot = teacher.screenshot(screenshots / "teacher.png")
        return (
            orange_pixels_near(shot, teacher.project(leader)) > SEEN
            and orange_pixels_near(shot, teacher.project(corner)) == 0
        )

    wait_for(student_sees_only_the_sandbox, timeout=90, what="the student's page to show the sandbox alone")
    wait_for(teacher_sees_only_the_class, timeout=90, what="the projector to show the class alone")
    assert student.errors == [] and teacher.errors == []


def test_a_bad_scenario_file_is_refused_in_one_line_naming_the_field(
    pages: tuple[LabPage, LabPage], classroom: Lab, tmp_path: Path
) -> None:
    _, student = pages
    sandbox = classroom.sandboxes[student.client_id]
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: broken\nrobots: [{name: leader, role: leader, x: 0, y: 0}]\nduration: -5\n")
    # Record whether viser's own "File uploaded successfully." is ever shown (it autocloses in 4 s, so a
    # look after the refusal could miss it); the page's hiding observer, installed first, runs first.
    student.page.evaluate(SEEN_UPLOAD_DONE, UPLOAD_DONE_TEXT)
    with student.page.expect_file_chooser() as chooser:
        student.page.get_by_text("Load a scenario (YAML)").click()
    chooser.value.set_files(str(bad))
    student.page.get_by_text("not loaded").first.wait_for()
    note = student.page.get_by_text("duration").first.inner_text()
    assert "duration" in note and "\n" not in note.strip()
    # viser's own "File uploaded successfully." never stood beside the refusal.
    assert student.page.evaluate("window.__uploadDoneSeen") is False
    assert sandbox.latest.scenario.name == "corner"


def test_the_run_downloads_as_csv_rows_of_the_run_and_its_metrics(
    pages: tuple[LabPage, LabPage], classroom: Lab
) -> None:
    _, student = pages
    sandbox = classroom.sandboxes[student.client_id]
    student.page.get_by_role("button", name="Pause", exact=True).click()
    wait_for(lambda: sandbox.settled, what="the sandbox to pause")
    with student.page.expect_download() as download:
        student.page.get_by_role("button", name="Run (CSV + metrics)").click()
    archive = zipfile.ZipFile(io.BytesIO(Path(download.value.path()).read_bytes()))
    rows = list(csv.reader(io.StringIO(archive.read("trajectory.csv").decode())))
    expected = io.StringIO()
    csv.writer(expected).writerows([COLUMNS, *sandbox.recorder.rows()])
    assert rows == list(csv.reader(io.StringIO(expected.getvalue())))
    assert len(rows) > 10 and rows[0] == COLUMNS
    metrics = json.loads(archive.read("metrics.json"))
    assert metrics["robots"][0]["name"] == "leader"
    assert metrics == json.loads(json.dumps(sandbox.metrics.result().to_dict()))


def test_the_teachers_buttons_reach_the_sandbox(pages: tuple[LabPage, LabPage], classroom: Lab) -> None:
    teacher, student = pages
    sandbox = classroom.sandboxes[student.client_id]
    student.page.get_by_role("button", name="Play", exact=True).click()
    wait_for(lambda: not sandbox.paused, what="the sandbox to play")
    teacher.page.get_by_role("button", name="Pause all").click()
    wait_for(lambda: sandbox.paused, what="pause all")
    student.page.get_by_text("The teacher paused every sandbox").first.wait_for()
    teacher.page.get_by_role("button", name="Push", exact=True).click()
    wait_for(lambda: sandbox.latest.scenario.name == classroom.class_world.scenario.name, what="the push")
    student.page.get_by_text("pushed").first.wait_for()
    assert teacher.errors == [] and student.errors == []


def test_back_in_the_class_the_student_is_drawn_the_class_world_again(
    pages: tuple[LabPage, LabPage], classroom: Lab, screenshots: Path
) -> None:
    """Inside the sandbox the student's page was sent nothing of the class world (its copy was removed);
    back in the class it is sent the class world as it is, and draws it again (issue 21). Last: it closes
    the sandbox the tests above share."""
    teacher, student = pages
    if not classroom.class_world.paused:
        teacher.page.get_by_role("button", name="Pause", exact=True).click()
    wait_for(lambda: classroom.class_world.settled, what="the class world to pause")
    leader = (*classroom.latest.poses[0, :2], 0.0)
    student.page.get_by_role("button", name="Back to the class").click()
    wait_for(lambda: student.client_id not in classroom.sandboxes, what="the sandbox to close")

    def student_sees_the_class() -> bool:
        shot = student.screenshot(screenshots / "student_back.png")
        return orange_pixels_near(shot, student.project(leader)) > SEEN

    wait_for(student_sees_the_class, timeout=90, what="the student's page to draw the class world again")
    assert student.errors == []
