"""What the lab sends follows what a browser can see (issue 21): robots are sent when they moved visibly,
the exact pose follows a smaller motion within a deadline, a still formation sends nothing, the surface
path is sent chunk by chunk, a chart at most once a second. On a real viser server, with real frames."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np
import pytest
import viser

from app._viser import set_props_together
from app.plots import NO_CHART, PUSH_INTERVAL, PlotHistory, PlotView
from app.scene import MAX_STALE, MIN_VISIBLE_MOVE, LabScene
from app.server import Lab
from app.surface_view import SURFACE_PATH_CHUNK, SurfaceView
from khepera_lab.model.scenario import VillelaControllerConfig, load_scenario
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.simulation import Simulation

from .helpers import free_port, wait_for
from .wire import WireClient


@pytest.fixture(scope="module")
def server() -> Iterator[viser.ViserServer]:
    running = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield running
    running.stop()


@pytest.fixture
def wire(server: viser.ViserServer) -> Iterator[WireClient]:
    client = WireClient(server.get_port())
    wait_for(lambda: server.get_clients(), what="the wire client to connect")
    yield client
    client.close()


def named(wire: WireClient, name: str, since: int = 0) -> list[dict]:
    with wire._lock:
        return [m for m in wire.received[since:] if m.get("name") == name]


def mark(wire: WireClient) -> int:
    with wire._lock:
        return len(wire.received)


def flush(server: viser.ViserServer, wire: WireClient, root: str) -> None:
    """Wait until everything queued so far has reached ``wire`` (a probe node sent after it arrives)."""
    probe = server.scene.add_frame(f"{root}/probe_{mark(wire)}", show_axes=False)
    wait_for(lambda: named(wire, probe.name), what="the probe node")
    probe.remove()


def formation_scene(server: viser.ViserServer, root: str) -> tuple[Simulation, LabScene, Frame]:
    """A real formation run and its scene under ``root``, built from the run's first frame."""
    simulation = Simulation(load_scenario("formation"))
    scene = LabScene(server.scene, root=root)
    first = simulation.step()
    scene.rebuild(first)
    return simulation, scene, first


def test_robots_are_sent_when_they_moved_visibly_and_exactly_after_a_smaller_motion(
    server: viser.ViserServer, wire: WireClient
) -> None:
    simulation, scene, first = formation_scene(server, "/rates_a")
    drawn = scene.robot_positions_sent
    assert drawn is not None and np.allclose(drawn[:, :2], first.poses[:, :2], atol=1e-6)

    small = simulation.step()  # 5 cm/s for 50 ms: 2.5 mm, under the visible step
    moved = np.max(np.abs(small.poses[:, :2] - first.poses[:, :2]))
    assert 0 < moved < MIN_VISIBLE_MOVE
    before = mark(wire)
    scene.update(small)
    assert scene.behind
    assert np.allclose(scene.robot_positions_sent[:, :2], first.poses[:, :2], atol=1e-6)
    scene.update(small, exact=True)  # what the world does within MAX_STALE
    assert not scene.behind
    assert np.allclose(scene.robot_positions_sent[:, :2], small.poses[:, :2], atol=1e-6)

    farther = small
    while np.max(np.abs(farther.poses[:, :2] - small.poses[:, :2])) < MIN_VISIBLE_MOVE:
        farther = simulation.step()
    scene.update(farther)
    assert not scene.behind
    assert np.allclose(scene.robot_positions_sent[:, :2], farther.poses[:, :2], atol=1e-6)
    flush(server, wire, "/rates_a")
    # Bodies: positions only (round); marks: positions and headings in one message each time (viser
    # may have merged the two sends into the latest).
    marks = [m for m in named(wire, "/rates_a/robots/marks", before) if m["type"] == "SceneNodeUpdateMessage"]
    assert marks and all(set(m["updates"]) == {"batched_positions", "batched_wxyzs"} for m in marks)
    bodies = [m for m in named(wire, "/rates_a/robots/bodies", before) if m["type"] == "SceneNodeUpdateMessage"]
    assert bodies and all(set(m["updates"]) == {"batched_positions"} for m in bodies)
    scene.clear_all()


def test_a_formation_standing_still_sends_no_robot_or_trail_updates(
    server: viser.ViserServer, wire: WireClient
) -> None:
    simulation, scene, frame = formation_scene(server, "/rates_b")
    for _ in range(10):
        scene.add_trail_point(simulation.step())
        frame = simulation.step()
        scene.update(frame, exact=True)
    # The trail reaches the robots where they stop.
    scene.add_trail_point(dataclasses.replace(frame, time=frame.time + 0.25, step=frame.step + 5))
    flush(server, wire, "/rates_b")
    before = mark(wire)
    for k in range(2, 40):  # the same poses, later: a stopped formation
        still = dataclasses.replace(frame, time=frame.time + 0.25 * k, step=frame.step + 5 * k)
        scene.add_trail_point(still)
        scene.update(still)
        assert not scene.behind
    flush(server, wire, "/rates_b")
    with wire._lock:
        sent = [m.get("name") for m in wire.received[before:] if str(m.get("name", "")).startswith("/rates_b/")]
    # Only the time marks (every 5 s of simulated time) and the flush probe.
    assert all("/marks/" in name or "/probe_" in name for name in sent), sent
    scene.clear_all()


def test_the_surface_path_is_sent_chunk_by_chunk(server: viser.ViserServer, wire: WireClient) -> None:
    scenario = load_scenario("single")
    view = SurfaceView(server.scene, root="/rates_c", resolution=(25, 11))
    view.show(VillelaControllerConfig(), scenario.robot, scenario.arena, "test")
    e, d = np.linspace(-1.0, 1.0, 200), np.linspace(0.9, 0.1, 200)
    size = SURFACE_PATH_CHUNK
    view.update_path(e[: 2 * size + 5], d[: 2 * size + 5])  # two full chunks and a started third
    flush(server, wire, "/rates_c")
    before = mark(wire)
    view.update_path(e[: 2 * size + 9], d[: 2 * size + 9])  # the third chunk grew
    flush(server, wire, "/rates_c")
    with wire._lock:
        sent = {m["name"] for m in wire.received[before:] if "_path_" in str(m.get("name", ""))}
    assert sent == {"/rates_c/v_L_path_2", "/rates_c/v_R_path_2"}
    # 150 points on: the first chunks left the path and their nodes are removed.
    first = 6 * size
    view.update_path(e[first : first + 150][:50], d[first : first + 150][:50], first=first)
    flush(server, wire, "/rates_c")
    with wire._lock:
        removed = {m["name"] for m in wire.received if m["type"] == "RemoveSceneNodeMessage"}
    assert {"/rates_c/v_L_path_0", "/rates_c/v_R_path_1"} <= removed
    view.clear()


def test_a_chart_is_sent_at_most_once_a_second(server: viser.ViserServer, wire: WireClient) -> None:
    simulation = Simulation(load_scenario("formation"))
    history = PlotHistory(sample_period=0.05)
    frame = simulation.step()
    history.restart(frame)
    view = PlotView(server.gui, server.gui.add_folder("rates_d"))
    view.restart(frame)
    pushed = []
    for _ in range(20):
        history.add(simulation.step())
        before = history.version
        view.push(history)
        pushed.append(view._sent_version == before)
    assert pushed.count(True) == 1  # the first; the rest come within PUSH_INTERVAL (20 steps take less)
    assert PUSH_INTERVAL >= 0.5
    view.show(NO_CHART)  # no chart: nothing is sent, however the history changes
    for _ in range(5):
        history.add(simulation.step())
        view.push(history)
        assert view._sent_version == -1


def test_set_props_together_sends_one_message_and_nothing_for_equal_values(
    server: viser.ViserServer, wire: WireClient
) -> None:
    handle = server.scene.add_line_segments("/rates_e/lines", np.zeros((2, 2, 3)), (10, 10, 10))
    points, colours = np.ones((2, 2, 3), dtype=np.float32), np.full((2, 2, 3), 200, dtype=np.uint8)
    assert set_props_together(handle, points=points, colors=colours)
    assert not set_props_together(handle, points=points, colors=colours)
    assert np.array_equal(handle.points, points) and np.array_equal(handle.colors, colours)
    flush(server, wire, "/rates_e")
    updates = [m for m in named(wire, "/rates_e/lines") if m["type"] == "SceneNodeUpdateMessage"]
    assert [set(m["updates"]) for m in updates] == [{"points", "colors"}]
    handle.remove()


def test_a_paused_world_stepped_once_shows_the_exact_pose() -> None:
    with Lab("formation", port=free_port(), speed=1.0, world_workers=0) as lab:
        world = lab.class_world
        wait_for(lambda: world.latest is not None and world.latest.time > 0.5, what="the class world to run")
        world.pause()
        wait_for(lambda: world.paused, what="the pause")
        stepped_from = world.latest.time
        world.request_step()
        wait_for(lambda: world.latest.time > stepped_from, what="one step")

        def shown_exactly() -> bool:
            sent = world.scene.robot_positions_sent
            return sent is not None and np.allclose(sent[:, :2], world.latest.poses[:, :2], atol=1e-6)

        wait_for(shown_exactly, timeout=10 * MAX_STALE + 5, what="the stepped pose on the page")
