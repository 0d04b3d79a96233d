"""Small helpers shared by the tests (real scenarios, real worlds, real servers; nothing mocked)."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest

from khepera_lab.model.scenario import Scenario, ScenarioError, scenario_from_text

DATA = Path(__file__).parent / "data"
ROOT = Path(__file__).resolve().parents[1]
T = TypeVar("T")


def scenario(**fields) -> Scenario:
    """A validated scenario with one robot at the origin unless fields say otherwise."""
    data: dict = {
        "name": "test",
        "arena": {"width": 4.0, "height": 3.0},
        "robots": [{"name": "robot", "role": "leader", "x": 0.0, "y": 0.0, "theta": 0.0}],
        "target": {"x": 1.0, "y": 0.0},
    }
    data.update(fields)
    return Scenario.model_validate(data)


def refusal_of(section: str) -> str:
    """The error a one-robot scenario file with the YAML line ``section`` gets (it must be refused)."""
    text = f"name: x\nrobots: [{{name: r, role: leader, x: 0, y: 0}}]\ntarget: {{x: 1, y: 0}}\n{section}\n"
    with pytest.raises(ScenarioError) as refused:
        scenario_from_text(text, "hostile.yaml")
    return str(refused.value)


def free_port() -> int:
    """A TCP port of 127.0.0.1 that was free a moment ago."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def wait_for(condition: Callable[[], T], timeout: float = 30.0, what: str = "condition") -> T:
    """Poll ``condition`` until it returns something truthy (returned), or fail after ``timeout`` s.

    The deadline is a bound on "never", not an expected time: a loaded 2-core CI machine runs the
    lab at half the speed this one does, so it is generous."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


EARLIER_PAIR = DATA / "policies" / "earlier_pair"
"""The DDPG pair shipped until commit d0edb5e (``tests/data/README.md``): regression tests of the liveness
fallback replay the situations in which its follower got stuck."""


def earlier_pair():
    """The ``ddpg`` controller set with the earlier pair's policies (its leader parks, as every DDPG
    leader the lab builds): the folder is laid out as a trained seed's."""
    from khepera_lab.experiments.seeds import seed_set

    return seed_set(EARLIER_PAIR, name="ddpg")


def parked_from(frames) -> int | None:
    """The first step from which the leader's wheels stay at 0 to the end of ``frames`` (None: it never
    parks)."""
    moving = [k for k, f in enumerate(frames) if any(abs(v) > 0 for v in f.wheel_speeds[0])]
    return moving[-1] + 1 if moving and moving[-1] + 1 < len(frames) else None
