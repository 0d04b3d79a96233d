"""The lab's parts on a real viser server: bounded trails and histories, the control-surface view, the
robot meshes, the CLI."""

from __future__ import annotations

import math
import os
import platform
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import viser

from app.classroom import RELAUNCHED, lean_allocator_environment
from app.cli import lan_addresses, serve_host, usable_addresses
from app.look import khepera_meshes, yaw_from_quaternion, yaw_quaternions
from app.plots import RingHistory
from app.surface_view import SurfaceView, bilinear
from app.trails import TimeMarks, TrailChunks
from khepera_lab.cli import build_parser
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import VillelaControllerConfig, load_scenario
from khepera_lab.sim.simulation import Simulation

from .helpers import ROOT as REPO
from .helpers import free_port


@pytest.fixture(scope="module")
def server():
    running = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield running
    running.stop()


def test_trails_stay_bounded_over_a_long_run(server: viser.ViserServer) -> None:
    colours = np.array([[255, 0, 0], [0, 0, 255]])
    trails = TrailChunks(server.scene, colours, prefix="/test_trails", chunk_points=16, max_chunks=5)
    angle = np.linspace(0, 40 * math.pi, 5000)
    for a in angle:
        trails.add(np.array([[math.cos(a), math.sin(a)], [0.5 * math.cos(a), 0.5 * math.sin(a)]]))
    assert len(trails.chunks) == 5
    # Five full chunks of 16 segments per robot, plus a tail shorter than a chunk.
    assert 5 * 16 * 2 <= trails.segment_count < 6 * 16 * 2
    # The newest chunk ends where the robots were a few points ago (oldest were dropped).
    newest = trails.chunks[-1].points
    assert newest.shape == (2 * 16, 2, 3)
    trails.clear()
    assert trails.segment_count == 0 and not trails.chunks


def test_merged_trail_chunks_keep_every_segment_in_fewer_nodes(server: viser.ViserServer) -> None:
    colours = np.array([[255, 0, 0], [0, 0, 255]])
    plain = TrailChunks(server.scene, colours, prefix="/test_plain", chunk_points=4, max_chunks=40)
    merged = TrailChunks(server.scene, colours, prefix="/test_merged", chunk_points=4, max_chunks=40, merge_every=8)
    angle = np.linspace(0, 4 * math.pi, 400)
    for a in angle:
        points = np.array([[math.cos(a), math.sin(a)], [0.5 * math.cos(a), 0.5 * math.sin(a)]])
        plain.add(points)
        merged.add(points)
    # The same segments, each robot's in time order, in far fewer nodes: at most 5 merged ones and the
    # 7 newest chunks not merged yet (the length bound drops a merged chunk whole: up to 7 chunks fewer).
    assert len(plain.chunks) == 40 and len(merged.chunks) <= 40 // 8 + 7

    def per_robot(trail: TrailChunks) -> np.ndarray:
        return np.concatenate([np.asarray(h.points).reshape(2, -1, 2, 3) for h in trail.chunks], axis=1)
    mine, theirs = per_robot(merged), per_robot(plain)
    assert 33 * 4 <= mine.shape[1] <= 40 * 4
    assert np.array_equal(mine, theirs[:, -mine.shape[1]:])
    assert np.array_equal(mine[:, 1:, 0], mine[:, :-1, 1])  # each segment starts where the last ended
    for trail in (plain, merged):
        trail.clear()
        assert trail.segment_count == 0


def test_time_marks_share_a_few_clouds_and_keep_the_newest(server: viser.ViserServer) -> None:
    simulation = Simulation(load_scenario("formation"))
    marks = TimeMarks(server.scene, max_marks=12, prefix="/test_marks", group=8)
    marks.colours = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], dtype=np.uint8)
    frames = []
    for _ in range(20):
        for _ in range(10):
            frame = simulation.step()
        frames.append(frame)
        marks.add(frame)
    assert len(marks) == 12
    clouds = [g.cloud for g in marks._groups]
    assert len(clouds) == 2  # 20 marks in groups of 8, the oldest 8 gone: two clouds, not twelve nodes
    shown = np.concatenate([np.asarray(c.points) for c in clouds])
    expected = np.concatenate([f.poses[:, :2] for f in frames[-12:]])
    # Exactly the 12 newest marks, in order (viser sends point clouds as float16: millimetres).
    assert np.allclose(shown[:, :2], expected, atol=2e-3)
    marks.clear()
    assert len(marks) == 0 and not marks._groups


def test_ring_history_keeps_the_last_samples_in_order() -> None:
    history = RingHistory(4, {"d": 2})
    for k in range(10):
        history.append(float(k), d=np.array([k, -k]))
    assert history.count == 4
    assert history.time().tolist() == [6.0, 7.0, 8.0, 9.0]
    assert history.series("d")[:, 1].tolist() == [-6.0, -7.0, -8.0, -9.0]


def test_quaternions_round_trip_the_heading() -> None:
    theta = np.array([-3.0, -1.0, 0.0, 0.5, 3.1])
    assert [yaw_from_quaternion(q) for q in yaw_quaternions(theta)] == pytest.approx(theta.tolist())


def test_robot_meshes_have_the_khepera_geometry() -> None:
    robot = KheperaIV()
    meshes = khepera_meshes(robot)
    _, body_max = meshes.body.bounds
    assert body_max[0] == pytest.approx(robot.body_radius, rel=1e-3)
    assert body_max[2] == pytest.approx(robot.body_height)
    wheel_min, wheel_max = meshes.wheels.bounds
    assert wheel_min[2] == pytest.approx(0.0, abs=1e-9) and wheel_max[2] == pytest.approx(
        2 * robot.wheel_radius
    )
    # The heading mark points along +x: its tip is far forward, its back near the centre.
    heading_min, heading_max = meshes.heading.bounds
    assert heading_max[0] > 0.5 * robot.body_radius > -heading_min[0]


def test_control_surface_view_samples_the_controller(server: viser.ViserServer) -> None:
    scenario = load_scenario("single")
    view = SurfaceView(server.scene, resolution=(25, 11))
    view.show(VillelaControllerConfig(), scenario.robot, scenario.arena, "test")
    surface = view.surface
    assert surface is not None and surface.v_left.shape == (11, 25)
    # Far from the target and facing it, both wheels run at V_max; turned right (e < 0) the left
    # wheel is faster.
    assert bilinear(surface, surface.v_left, np.array([0.0]), np.array([1.0]))[0] == pytest.approx(0.05)
    e, d = np.array([-1.0]), np.array([0.8])
    assert bilinear(surface, surface.v_left, e, d)[0] > bilinear(surface, surface.v_right, e, d)[0]
    # Grid nodes are reproduced exactly.
    assert bilinear(surface, surface.v_right, surface.e[[3]], surface.d[[4]])[0] == pytest.approx(
        surface.v_right[4, 3]
    )
    view.update_path(np.array([-2.0, -1.0, 0.0]), np.array([1.0, 0.8, 0.5]))
    view.set_visible(False)
    assert not view.visible


def test_serve_defaults_to_this_machine_only() -> None:
    args = build_parser().parse_args(["serve"])
    assert (serve_host(args), args.port, args.speed, args.classroom, args.scenario) == (
        "127.0.0.1",
        8080,
        1.0,
        False,
        "formation",
    )
    classroom = build_parser().parse_args(["serve", "obstacles", "--classroom"])
    assert classroom.classroom is True and serve_host(classroom) == "0.0.0.0"
    pinned = build_parser().parse_args(["serve", "--classroom", "--host", "127.0.0.1"])
    assert serve_host(pinned) == "127.0.0.1"


def test_students_are_shown_only_addresses_they_can_open() -> None:
    candidates = ["127.0.0.1", "10.1.2.3", "10.1.2.3", "169.254.9.9", "::1", "0.0.0.0", "junk", "192.168.0.7"]
    assert usable_addresses(candidates) == ["10.1.2.3", "192.168.0.7"]
    assert usable_addresses(lan_addresses()) == lan_addresses()


def lines_of(process: subprocess.Popen) -> queue.Queue[str | None]:
    """The lines ``process`` prints, read on a thread (None once its output ends), so that a test can
    wait for one with a deadline instead of blocking in ``readline``."""
    lines: queue.Queue[str | None] = queue.Queue()

    def read() -> None:
        assert process.stdout is not None
        for line in process.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    return lines


def line_with(lines: queue.Queue[str | None], text: str, timeout: float) -> tuple[str | None, list[str]]:
    """The first line containing ``text`` within ``timeout`` seconds (None if none came), and every
    line read before it."""
    deadline = time.monotonic() + timeout
    seen: list[str] = []
    while (left := deadline - time.monotonic()) > 0:
        try:
            line = lines.get(timeout=left)
        except queue.Empty:
            break
        if line is None:  # the process closed its output
            break
        if text in line:
            return line, seen
        seen.append(line)
    return None, seen


def test_serve_prints_the_port_it_really_bound_and_stops_on_ctrl_c() -> None:
    """With the requested port taken, viser moves on; the printed URL must say where."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        process = subprocess.Popen(
            [sys.executable, "-m", "khepera_lab.cli", "serve", "single", "--port", str(port), "--speed", "2"],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            lines = lines_of(process)
            url_line, before = line_with(lines, "the lab is running at", timeout=60)
            assert url_line, f"serve printed no URL in 60 s; it printed: {''.join(before)[-2000:]!r}"
            bound = int(url_line.rsplit(":", 1)[1].strip().strip("/"))
            assert bound != port
            assert sum("is busy" in line for line in before) == 1  # the restart below printed nothing twice
            # Under glibc serve restarted itself (same PID) on the lean allocator before it started the lab.
            if platform.libc_ver()[0] == "glibc" and "PYTHONMALLOC" not in os.environ:
                environment = Path(f"/proc/{process.pid}/environ").read_bytes().split(b"\0")
                assert b"PYTHONMALLOC=malloc" in environment and b"MALLOC_ARENA_MAX=1" in environment
            with socket.create_connection(("127.0.0.1", bound), timeout=5):
                pass
            process.send_signal(2)  # SIGINT, as Ctrl-C
            process.wait(timeout=20)
            stopped, after = line_with(lines, "stopped", timeout=5)
        finally:
            if process.poll() is None:
                process.kill()
    assert process.returncode == 0
    assert stopped, f"serve did not say it stopped; it printed: {''.join(after)[-2000:]!r}"


@pytest.mark.parametrize(
    ("environ", "libc", "expected"),
    [
        ({"HOME": "/h"}, "glibc", {"HOME": "/h", "PYTHONMALLOC": "malloc", "MALLOC_ARENA_MAX": "1"}),
        ({"MALLOC_ARENA_MAX": "4"}, "glibc", {"PYTHONMALLOC": "malloc", "MALLOC_ARENA_MAX": "4"}),
        ({"PYTHONMALLOC": "pymalloc"}, "glibc", None),
        ({RELAUNCHED: "1"}, "glibc", None),
        ({}, "", None),
    ],
)
def test_serve_restarts_on_the_lean_allocator_only_under_glibc_and_once(environ, libc, expected) -> None:
    """The user's own allocator choice and arena count are kept; a restarted lab never restarts again."""
    environment = lean_allocator_environment(environ, libc)
    if expected is None:
        assert environment is None
    else:
        assert environment == {**expected, RELAUNCHED: "1"}
