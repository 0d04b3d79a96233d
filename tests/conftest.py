"""Fixtures shared by every test."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from khepera_lab.controllers import register_controller, unregister_controller
from khepera_lab.controllers.base import ControllerFactory


@pytest.fixture
def registered_controller() -> Iterator[Callable[[str, ControllerFactory], str]]:
    """Register test-only controller types for one test; they are unregistered afterwards."""
    names: list[str] = []

    def register(type_name: str, factory: ControllerFactory) -> str:
        register_controller(type_name)(factory)
        names.append(type_name)
        return type_name

    yield register
    for name in names:
        unregister_controller(name)
