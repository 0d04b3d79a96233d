"""Small builders shared by the core tests (real scenarios, real worlds; nothing mocked)."""

from __future__ import annotations

from pathlib import Path

from khepera_lab.scenario import Scenario

DATA = Path(__file__).parent / "data"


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
