"""Fixtures shared by every test."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator

import pytest

from khepera_lab.controllers import register_controller, unregister_controller
from khepera_lab.controllers.base import ControllerFactory


@pytest.fixture(autouse=True, scope="session")
def _ctrl_c_reaches_the_labs_the_tests_start() -> Iterator[None]:
    """A suite started in the background by a non-interactive shell (``cmd &``) inherits SIGINT ignored,
    and every ``serve`` it starts would inherit that too: the tests that stop a lab with Ctrl-C would
    wait for a stop that never comes. Children of a process with a Python SIGINT handler start with the
    default one."""
    previous = signal.getsignal(signal.SIGINT)
    if previous == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    if previous == signal.SIG_IGN:
        signal.signal(signal.SIGINT, previous)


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
