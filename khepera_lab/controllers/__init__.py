"""Controllers: a registry from scenario config ``type`` to a controller object.

Importing this package registers the built-in controllers (``constant``, ``villela``, ``ddpg``).
"""

from khepera_lab.controllers import constant, ddpg, villela  # noqa: F401  (registration)
from khepera_lab.controllers.base import (
    Controller,
    Observation,
    controller_names,
    make_controller,
    register_controller,
    unregister_controller,
)
from khepera_lab.controllers.braitenberg import BraitenbergLayer

__all__ = [
    "BraitenbergLayer",
    "Controller",
    "Observation",
    "controller_names",
    "make_controller",
    "register_controller",
    "unregister_controller",
]
