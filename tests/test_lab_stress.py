"""A storm on one lab: many clients, a tiny thread switch interval, valid and invalid frames at once.

The race this hunts ended the lab in viser's message buffer ("deque mutated during iteration") when the
simulation thread drew into viser while its event loop flushed. After the storm the server must be
alive, the world still stepping, and every client consistent: each one's controls show the world's
state, as the server's copy of them does. ``KHEPERA_STRESS_SECONDS`` sets the length (default 40 s),
``KHEPERA_STRESS_RATE`` each client's frames per second (default 50).
"""

from __future__ import annotations

import os
import random
import sys
import threading
from collections.abc import Iterator

import msgspec
import pytest

from app.server import Lab

from .helpers import free_port, wait_for
from .wire import WireClient, connect, drag, gui_set

pytestmark = pytest.mark.slow

CLIENTS = 20
SECONDS = float(os.environ.get("KHEPERA_STRESS_SECONDS", "40"))
RATE = float(os.environ.get("KHEPERA_STRESS_RATE", "50"))
"""Frames per second each client sends, on average (20 clients: 1,000 frames/s in all). Under a 1 µs
switch interval the lab takes about that many for minutes on end; at 200 a client (4,000/s) its inbound
backlog outgrows the clients' 20 s keepalive after about two minutes."""


@pytest.fixture
def tiny_switch_interval() -> Iterator[None]:
    previous = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    yield
    sys.setswitchinterval(previous)


def _storm(
    lab: Lab, client: WireClient, seed: int, stop: threading.Event, counts: dict[str, int], reasons: list[str]
) -> None:
    rng = random.Random(seed)
    panels = client.session.panels
    speed, follower_controller = client.uuid_of(panels.speed.label), client.uuid_of(panels.follower_controller.label)
    while not stop.wait(rng.uniform(0.0, 2.0 / RATE)):
        choice = rng.random()
        try:
            if choice < 0.3:
                gui_set(client, panels.cooperative, rng.random() < 0.5)
            elif choice < 0.45:
                gui_set(client, panels.avoidance, rng.random() < 0.5)
            elif choice < 0.6:
                drag(client, "/class/target", [(rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0))])
            elif choice < 0.7:
                gui_set(client, panels.speed, rng.choice([1.0, 2.0, 5.0]))
            elif choice < 0.85:  # forged: out of range, wrong type, a malformed drag, garbage
                client.socket.send(
                    msgspec.msgpack.encode(
                        rng.choice(
                            [
                                {
                                    "type": "GuiUpdateMessage",
                                    "uuid": speed,
                                    "updates": {"value": 1e308},
                                },
                                {
                                    "type": "GuiUpdateMessage",
                                    "uuid": follower_controller,
                                    "updates": {"value": "/etc/passwd"},
                                },
                                {
                                    "type": "TransformControlsUpdateMessage",
                                    "name": "/class/target",
                                    "wxyz": [1, 0, 0, 0],
                                    "position": [0.5],
                                    "owner": "",
                                },
                                {"type": "ShareUrlRequest"},
                            ]
                        )
                    )
                )
                counts["invalid"] += 1
                continue
            else:
                client.socket.send(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))))
                counts["invalid"] += 1
                continue
            counts["valid"] += 1
        except Exception as error:  # the socket closed under us: the assertions below say whether that was the server
            counts["errors"] += 1
            reasons.append(f"{type(error).__name__}: {error}"[:200])
            return


def test_twenty_clients_in_a_storm_leave_the_lab_alive_and_consistent(tiny_switch_interval: None) -> None:
    stop = threading.Event()
    threads: list[threading.Thread] = []
    clients: list[WireClient] = []
    with Lab("obstacles", port=free_port(), speed=5.0) as lab:
        try:
            _storm_and_check(lab, clients, threads, stop)
        finally:
            # Whatever failed, no client may go on sending once the lab stops: a storm left running sent
            # into a stopped server, whose tracebacks broke the next module's tests.
            stop.set()
            for thread in threads:
                thread.join(timeout=30)
            for client in clients:
                client.close()


def _storm_and_check(
    lab: Lab, clients: list[WireClient], threads: list[threading.Thread], stop: threading.Event
) -> None:
    clients.extend(connect(lab, timeout=60) for _ in range(CLIENTS))
    for client in clients:
        wait_for(lambda c=client: c.session.drawn, timeout=60, what="every panel")
    counts = {"valid": 0, "invalid": 0, "errors": 0}
    reasons: list[str] = []
    threads.extend(
        threading.Thread(target=_storm, args=(lab, client, seed, stop, counts, reasons), daemon=True)
        for seed, client in enumerate(clients)
    )
    for thread in threads:
        thread.start()
    stop.wait(SECONDS)
    stop.set()
    for thread in threads:
        thread.join(timeout=30)
    assert not any(thread.is_alive() for thread in threads), "a storm thread did not stop within 30 s"
    sys.setswitchinterval(0.005)
    print(f"storm: {counts['valid']} valid and {counts['invalid']} invalid frames from {CLIENTS} clients")
    assert counts["errors"] == 0, reasons[:3]
    assert counts["valid"] > 100 and counts["invalid"] > 100
    assert lab.error is None and lab.class_world.listener_errors == 0 and lab.loop.failures == 0
    lab.class_world.play()
    t = lab.latest.time
    wait_for(lambda: lab.latest.time > t + 0.2, what="the world to step after the storm")
    state = lab.latest

    def consistent() -> bool:
        latest = lab.latest
        for client in clients:
            panels = client.session.panels
            for handle, value in (
                (panels.cooperative, latest.cooperative),
                (panels.avoidance, latest.avoidance_enabled),
            ):
                if handle.value != value or client.shown.get(client.uuid_of(handle.label)) != value:
                    return False
        return True

    try:
        wait_for(consistent, timeout=60, what="every client to show the world's state")
    except AssertionError:
        latest = lab.latest
        for index, client in enumerate(clients):
            panels = client.session.panels
            print(
                index,
                latest.cooperative,
                panels.cooperative.value,
                client.shown.get(client.uuid_of(panels.cooperative.label)),
                latest.avoidance_enabled,
                panels.avoidance.value,
                client.shown.get(client.uuid_of(panels.avoidance.label)),
            )
        raise
    assert lab.class_world.speed in (1.0, 2.0, 5.0) and state.goal is not None
