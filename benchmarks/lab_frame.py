"""Server-side cost of the browser lab, and the simulation's real-time factor with browsers connected.

Part 1: for 3, 30 and 100 robots, the time the lab spends drawing one frame on viser's event loop
(histories, metrics, trails, the scene, the panels and their 2 Hz refresh, averaged), with one websocket
client connected, and ``Simulation.step()`` apart. Serialising and sending also run on that loop;
part 2 shows whether they hurt.

Part 2: the lab runs the formation scenario at real time × 1 (and × 4) with 1 and 10 websocket clients
(in a child process, receiving everything the server pushes) and prints the achieved real-time factor.

Run: .venv/bin/python benchmarks/lab_frame.py   (about a minute; use a quiet machine for the figures)
"""

from __future__ import annotations

import socket
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.server import Lab
from khepera_lab.model.scenario import Scenario, load_scenario
from khepera_lab.sim.simulation import Simulation

CLIENTS_SCRIPT = textwrap.dedent(
    """
    import asyncio, sys
    import websockets
    async def one(url, version):
        async with websockets.connect(url, subprotocols=[f"viser-v{version}"], max_size=None) as ws:
            import msgspec
            camera = {"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0], "position": [0, -3, 3], "fov": 1.0,
                      "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280,
                      "look_at": [0, 0, 0], "up_direction": [0, 0, 1]}
            await ws.send(msgspec.msgpack.encode(camera))
            async for _ in ws:
                pass
    async def main():
        url, version, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
        await asyncio.gather(*(one(url, version) for _ in range(count)))
    asyncio.run(main())
    """
)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def crowd(robots: int) -> Scenario:
    """The formation scenario with ``robots`` robots on a grid, in an arena large enough for them."""
    base = load_scenario("formation")
    side = 1
    while side * side < robots:
        side += 1
    entries = []
    for k in range(robots):
        row, column = divmod(k, side)
        entries.append(
            {
                "name": f"r{k}",
                "role": "leader" if k == 0 else "follower",
                "x": -3.0 + 0.3 * column,
                "y": -1.5 + 0.3 * row,
                "theta": 0.0,
            }
        )
    data = base.model_dump()
    data.update(
        robots=entries,
        arena={"width": 10.0, "height": 8.0, "wall_thickness": 0.02},
        formation={"shape": "column", "spacing": 0.3, "cooperative": False},
        target={"x": 3.0, "y": 1.0},
        name=f"crowd_{robots}",
    )
    return Scenario.model_validate(data)


def start_clients(lab: Lab, count: int) -> subprocess.Popen:
    import viser

    process = subprocess.Popen(
        [sys.executable, "-c", CLIENTS_SCRIPT, f"ws://127.0.0.1:{lab.port}", viser.__version__, str(count)]
    )
    deadline = time.monotonic() + 30
    while len(lab.server.get_clients()) < count and time.monotonic() < deadline:
        time.sleep(0.05)
    return process


def frame_cost(robots: int, seconds: float = 8.0) -> None:
    """The class world running at real time with one client: Simulation.step, and the lab's drawing
    on viser's loop (everything a frame costs the lab: histories, metrics, trails, scene, panels)."""
    lab = Lab(crowd(robots), port=free_port(), speed=1.0).start()
    clients = start_clients(lab, 1)
    try:
        world = lab.class_world
        simulation = world.runner.simulation
        simulation.profile = None
        time.sleep(2.0)
        draws, spent = world.draws, world.draw_seconds
        step_ms = []
        probe = Simulation(crowd(robots))
        for _ in range(200):
            t0 = time.perf_counter()
            probe.step()
            step_ms.append((time.perf_counter() - t0) * 1e3)
        time.sleep(seconds)
        count = world.draws - draws
        draw_ms = 1e3 * (world.draw_seconds - spent) / max(count, 1)
        segments = world.scene.trails.segment_count if world.scene.trails else 0
        print(
            f"{robots:4d} robots: lab drawing per frame {draw_ms:.2f} ms on viser's loop ({count / seconds:.0f}/s); "
            f"Simulation.step {statistics.median(step_ms):.2f} ms; achieved RTF {world.runner.achieved_rtf:.3f}; "
            f"trail segments {segments}"
        )
    finally:
        clients.terminate()
        lab.stop()


def real_time_factor(clients: int, speed: float, seconds: float = 8.0) -> None:
    lab = Lab("formation", port=free_port(), speed=speed).start()
    process = start_clients(lab, clients)
    try:
        time.sleep(1.0)
        t0, s0 = time.perf_counter(), lab.latest.time
        time.sleep(seconds)
        t1, s1 = time.perf_counter(), lab.latest.time
        rtf = (s1 - s0) / (t1 - t0)
        print(
            f"{clients:3d} clients, asked × {speed:.0f}: achieved real-time factor {rtf:.3f} "
            f"({rtf / speed:.1%} of the asked rate), {len(lab.server.get_clients())} connected"
        )
    finally:
        process.terminate()
        lab.stop()


def main() -> None:
    print("Part 1: server-side cost per frame (1 client connected)")
    for robots in (3, 30, 100):
        frame_cost(robots)
    print("Part 2: real-time factor, formation scenario")
    for clients in (1, 10):
        for speed in (1.0, 4.0):
            real_time_factor(clients, speed)


if __name__ == "__main__":
    main()
