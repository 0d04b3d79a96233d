"""Controller sets: which controller config drives which role, by the names users pick.

``villela`` and ``ddpg`` are the two sets of the paper. A set keeps the scenario's own tuning where it
already names that kind (the built-in scenarios tune Villela's stop radius, for instance). The CLI's
``--controllers``, ``compare``, ``report`` and the lab's Leader/Followers dropdowns all choose here.
"""

from __future__ import annotations

from khepera_lab.scenario import (
    ControllerConfig,
    DDPGControllerConfig,
    Scenario,
    VillelaControllerConfig,
)

CONTROLLER_SETS = ("villela", "ddpg")
"""The named sets, the paper's classical law first (ratios are taken against the first)."""


def role_controller(scenario: Scenario, role: str, controller_set: str) -> ControllerConfig:
    """The config that drives ``role`` (``leader`` or ``follower``) under ``controller_set``.

    The scenario's own config for that role is kept when it is of the set's kind; otherwise the kind's
    defaults. A DDPG follower never uses the cooperative policy (only a leader is given d_s).
    """
    if controller_set not in CONTROLLER_SETS:
        raise ValueError(f"unknown controller set {controller_set!r} (known: {', '.join(CONTROLLER_SETS)})")
    if role not in ("leader", "follower"):
        raise ValueError(f"unknown role {role!r} (leader or follower)")
    configured = scenario.controllers.leader if role == "leader" else scenario.controllers.follower
    kind = VillelaControllerConfig if controller_set == "villela" else DDPGControllerConfig
    if isinstance(configured, kind):
        return configured
    if kind is DDPGControllerConfig and role == "follower":
        return DDPGControllerConfig(cooperative_policy=None)
    return kind()


def role_controllers(scenario: Scenario, controller_set: str) -> tuple[ControllerConfig, ControllerConfig]:
    """(leader, follower) configs for a named set."""
    return (
        role_controller(scenario, "leader", controller_set),
        role_controller(scenario, "follower", controller_set),
    )
