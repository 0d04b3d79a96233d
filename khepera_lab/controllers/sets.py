"""Controller sets: which controller config drives which role, by the names users pick.

``villela`` and ``ddpg`` are the two sets of the paper. A named set keeps the scenario's own tuning where
it already names that kind (the built-in scenarios tune Villela's stop radius, for instance). A
:class:`ControllerSet` file (YAML: ``name``, ``leader``, ``follower``) brings a user's own controllers to
``compare`` and ``evaluate``. The CLI, the report, the evaluation suite and the lab's Leader/Followers
dropdowns all choose here.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from khepera_lab.model.scenario import (
    ControllerConfig,
    DDPGControllerConfig,
    Scenario,
    ScenarioError,
    VillelaControllerConfig,
    format_validation_error,
    parse_document,
)
from khepera_lab.model.validation import InputError, read_text_file

CONTROLLER_SETS = ("villela", "ddpg")
"""The named sets, the paper's classical law first (ratios are taken against the first)."""

LEADER_SETTLE_RADIUS = 0.04
"""A DDPG leader parks inside this distance of its goal (m; ``DDPGControllerConfig.settle_radius``).

Villela's leader stops inside its stop radius; a DDPG actor alone keeps correcting a few centimetres
from the goal, and beside an obstacle the avoidance layer and the actor then take turns, reversing the
wheels about once a second (seed 2's pair in the suite's layout 19). 4 cm is inside the 5 cm the suite
counts as arrived; the robot program on the Khepera applies the same rule (``--settle-radius``)."""
LEADER_SETTLE_RELEASE = 0.05
"""A parked DDPG leader pushed beyond this distance of its goal drives again (m): the arrival tolerance."""


def ddpg_leader(policy: str = "follower", cooperative_policy: str | None = "leader") -> DDPGControllerConfig:
    """The DDPG config a leader gets when the user has not configured one: the given policies, and it
    parks at its goal (:data:`LEADER_SETTLE_RADIUS`)."""
    return DDPGControllerConfig(
        policy=policy,
        cooperative_policy=cooperative_policy,
        settle_radius=LEADER_SETTLE_RADIUS,
        settle_release=LEADER_SETTLE_RELEASE,
    )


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
    if kind is DDPGControllerConfig:
        return DDPGControllerConfig(cooperative_policy=None) if role == "follower" else ddpg_leader()
    return kind()


def role_controllers(scenario: Scenario, controller_set: str) -> tuple[ControllerConfig, ControllerConfig]:
    """(leader, follower) configs for a named set."""
    return (
        role_controller(scenario, "leader", controller_set),
        role_controller(scenario, "follower", controller_set),
    )


class ControllerSet(BaseModel):
    """A leader's and the followers' controller configs under one name (for your own controllers)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1, max_length=40, pattern=r"^[A-Za-z0-9_.-]+$")
    leader: ControllerConfig
    follower: ControllerConfig


def policy_set(policy: str | Path, name: str = "ddpg") -> ControllerSet:
    """The DDPG set that runs one trained policy (a checkpoint, or the folder ``train`` wrote): a
    position policy (inputs e, d, ...) drives every robot, the leader too when not cooperative; a
    cooperative leader policy (it takes d_s) drives the cooperative leader, the shipped follower the
    rest. The checkpoint is read here, with the loader's checks, so a bad one is refused by name."""
    from khepera_lab.controllers.ddpg import load_policy
    from khepera_lab.model.assets import resolve_policy

    path = str(resolve_policy(policy))
    actor = load_policy(path)
    if "d_s" in actor.observation_names:
        return ControllerSet(
            name=name,
            leader=ddpg_leader(cooperative_policy=path),
            follower=DDPGControllerConfig(cooperative_policy=None),
        )
    return ControllerSet(
        name=name,
        leader=ddpg_leader(policy=path, cooperative_policy=None),
        follower=DDPGControllerConfig(policy=path, cooperative_policy=None),
    )


def load_controller_set(path: str | Path) -> ControllerSet:
    """A controller set from a YAML/JSON file; errors name the file and the field."""
    path = Path(path)
    try:
        text = read_text_file(path, "controller set")
    except InputError as error:
        raise ScenarioError(str(error)) from None
    data = parse_document(text, str(path), json_syntax=path.suffix.lower() == ".json")
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: a controller set is a mapping with name, leader and follower")
    try:
        return ControllerSet.model_validate(data)
    except ValidationError as error:
        raise ScenarioError(format_validation_error(f"{path}", error, "controller set")) from None


def resolve_set(scenario: Scenario, controller_set: str | ControllerSet) -> ControllerSet:
    """A named set applied to ``scenario`` (its own tuning kept), or a given set as it is."""
    if isinstance(controller_set, ControllerSet):
        return controller_set
    leader, follower = role_controllers(scenario, controller_set)
    return ControllerSet(name=controller_set, leader=leader, follower=follower)
