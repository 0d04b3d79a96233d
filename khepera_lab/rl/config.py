"""The settings of a training run and of the environments, as plain dataclasses that import without torch.

* :class:`DDPGConfig`: the algorithm's hyperparameters (:mod:`khepera_lab.rl.ddpg` reads them).
* :class:`TaskConfig`: the environment side: which policy is trained, on what episodes, with what reward.
* :class:`GoToTargetConfig` and :class:`FormationEnvConfig` (both :class:`EnvConfig`): what an
  environment is built from; :func:`env_config` cuts one from a task, the one place where a task's
  names become an environment's.

The first two are saved in a run's ``config.json`` and in the checkpoint's metadata, so that a policy
says how it was made; :func:`apply_overrides` sets their fields from ``FIELD=VALUE`` text.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Annotated, Any, Literal, Self

from pydantic import AfterValidator, Field

from khepera_lab.controllers.features import IR_FEATURES, check_feature_names, with_d_s
from khepera_lab.model.overrides import check_values, dataclass_settings, parse_assignments
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import Arena, FormationConfig, RewardWeights
from khepera_lab.sim.rewards import RewardShaping

Role = Literal["follower", "leader"]


def _policy_reference(text: str) -> str:
    """A shipped policy's name, or a path to a checkpoint (``.safetensors``) or to a folder holding
    ``policy.safetensors``; anything else (``/etc/passwd``) is refused when it is set, before training.
    Whether it exists and loads is checked when it is loaded (with the file's own guards)."""
    from pathlib import Path

    if "/" not in text and "\\" not in text:
        return text  # a name (or a checkpoint file name in the current folder)
    path = Path(text)
    if path.suffix == ".safetensors" or (path.is_dir() and (path / "policy.safetensors").is_file()):
        return text
    raise ValueError("neither a policy name nor a .safetensors checkpoint (or a folder holding policy.safetensors)")


PolicyName = Annotated[
    str, Field(min_length=1, max_length=300, pattern=r"^[^\x00-\x1f]+$"), AfterValidator(_policy_reference)
]
"""What a task's policy settings take: a shipped name or a checkpoint path (bounded, no control characters)."""
Layers = Annotated[tuple[Annotated[int, Field(ge=1, le=2048)], ...], Field(min_length=1, max_length=8)]
"""Hidden layer sizes: 1 to 8 layers of 1 to 2048 units."""
Features = Annotated[tuple[Annotated[str, Field(max_length=40)], ...], Field(min_length=2, max_length=64)]
Distance = Annotated[float, Field(ge=0.0, le=100.0)]
Side = Annotated[float, Field(ge=0.5, le=50.0)]


@dataclass
class DDPGConfig:
    """Hyperparameters of one DDPG run (Lillicrap et al. 2016, with TD3's delayed actor updates)."""

    seed: int = 0
    """Seeds torch, the replay sampling, the exploration noise and the environment's first reset."""
    total_steps: Annotated[int, Field(ge=1, le=10_000_000)] = 40_000
    """Environment steps (one transition each)."""
    learning_starts: Annotated[int, Field(ge=0, le=10_000_000)] = 2_000
    """Steps before the first update: uniformly random actions, or the warm-start actor plus noise."""
    critic_warmup_updates: Annotated[int, Field(ge=0, le=10_000_000)] = 0
    """With a warm-started actor: critic-only updates first, so an untrained critic cannot undo it."""
    batch_size: Annotated[int, Field(ge=1, le=65_536)] = 256
    """Transitions per gradient update, sampled uniformly from the replay buffer."""
    buffer_size: Annotated[int, Field(ge=1, le=5_000_000)] = 200_000
    """Replay buffer capacity (transitions); the oldest are overwritten."""
    gamma: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.99
    """Discount factor of the Bellman target."""
    tau: Annotated[float, Field(ge=1e-6, le=1.0)] = 0.005
    """Soft update rate of the target networks."""
    actor_lr: Annotated[float, Field(ge=1e-8, le=1.0)] = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: Annotated[float, Field(ge=1e-8, le=1.0)] = 1e-3
    """Adam learning rate of the critic."""
    actor_hidden: Layers = (64, 64)
    """Hidden layer sizes of the actor (ReLU); its output is tanh times the wheel limit."""
    critic_hidden: Layers = (64, 64)
    """Hidden layer sizes of the critic Q(s, a) (ReLU)."""
    updates_per_step: Annotated[int, Field(ge=1, le=64)] = 1
    """Gradient updates of the critic per environment step."""
    policy_delay: Annotated[int, Field(ge=1, le=1000)] = 2
    """The actor and the targets are updated every ``policy_delay`` critic updates (CleanRL's default)."""
    noise: Literal["gaussian", "ou"] = "gaussian"
    """Exploration noise: independent Gaussian, or Ornstein-Uhlenbeck (the authors' keras-rl setting)."""
    noise_sigma: Annotated[float, Field(ge=0.0, le=10.0)] = 0.2
    """Exploration noise scale, as a fraction of the wheel limit."""
    ou_theta: Annotated[float, Field(ge=0.0, le=1.0)] = 0.15
    """Mean reversion of the Ornstein-Uhlenbeck noise (per step)."""
    smooth_temporal: Annotated[float, Field(ge=0.0, le=100.0)] = 0.0
    """CAPS temporal smoothness (Mysore et al., ICRA 2021): the actor's loss adds this times the mean
    distance between its actions at s and at the next state s' (actions in [-1, 1]²), so that a policy
    does not flip its wheels step to step."""
    smooth_spatial: Annotated[float, Field(ge=0.0, le=100.0)] = 0.0
    """CAPS spatial smoothness: this times the mean distance between the actions at s and at s plus
    Gaussian noise of ``smooth_sigma`` (in the actor's normalised inputs)."""
    smooth_sigma: Annotated[float, Field(ge=0.0, le=10.0)] = 0.05
    """The spatial term's noise, as a share of each input's scale."""
    anchor_weight: Annotated[float, Field(ge=0.0, le=1000.0)] = 0.0
    """With a warm start (``init_policy``): the actor's loss adds this times the mean squared distance
    between its actions and the warm start's (in [-1, 1]²), so that fine-tuning learns a change of the
    initial behaviour instead of losing it (policy regularisation towards a reference, as TD3+BC,
    Fujimoto & Gu, NeurIPS 2021, pulls towards the data's actions); 0: off."""
    reward_scale: Annotated[float, Field(gt=0.0, le=1000.0)] = 0.01
    """Rewards are multiplied by this before they enter the buffer: same optimum, O(1) critic targets."""
    envs: Annotated[int, Field(ge=1, le=65_536)] = 1
    """Sub-environments stepped together in the batched world (``khepera_lab.rl.vector``: a follower's
    go-to-target task, or a leader's formations, their failing followers included). Each step of them
    adds ``envs`` transitions and is followed by
    ``updates_per_step`` updates: ``envs`` times fewer updates per transition than with 1, which runs
    the single pymunk env."""
    threads: Annotated[int, Field(ge=1, le=64)] = 1
    """torch intra-op threads; 1 is fastest for these small networks and leaves a core free."""
    fast_updates: bool = False
    """Fused Adam steps and one ``foreach`` soft update of each target network: the same algorithm in
    fewer torch calls (a gradient update is call overhead at these sizes), rounded differently, so
    off by default: the shipped recipe's commands keep giving its weights. The lab's lessons use it."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


POSITION_FEATURES = ("e", "d", "d_fine", *IR_FEATURES)
"""What the shipped position policy sees: its errors, the distance once more on a fine scale, the IR."""


@dataclass
class TaskConfig:
    """The environment side of a run: what the policy sees, how episodes start, what is rewarded."""

    role: Role = "follower"
    """``follower``: the position policy on the go-to-target env (it also drives a non-cooperative
    leader); ``leader``: the cooperative leader in formation episodes, its followers driven by a
    trained follower."""
    wheel_limit: Annotated[float, Field(gt=0.0, le=1.0)] = 0.1
    """Wheel speed saturation (m/s); the policy's output scale."""
    action: Literal["wheels", "unicycle"] = "wheels"
    """The actor's two outputs: the wheels (the paper's), or (forward, turn) shares of the limit
    (``ActorSpec.output``), where full speed ahead leaves the turn's gradient alive."""
    features: Features = POSITION_FEATURES
    """The policy's inputs by name (a leader's get ``d_s`` added after e, d)."""
    arena: tuple[Side, Side] = (4.0, 3.0)
    """Follower: arena width and height (m)."""
    margin: Annotated[float, Field(ge=0.0, le=10.0)] = 0.3
    """Starts and targets keep this far from the walls (m)."""
    d_clip: Annotated[float, Field(gt=0.0, le=100.0)] = 1.0
    """Distances beyond this are fed to the policy as this value (it saturates there anyway)."""
    d_fine_clip: Annotated[float, Field(gt=0.0, le=10.0)] = 0.1
    """``d_fine`` is d clipped to this, so the policy resolves the last centimetres."""
    d_s_clip: Annotated[float, Field(gt=0.0, le=100.0)] = 2.0
    """Leader: d_s beyond this is fed as this."""
    ir_clip: Annotated[float, Field(gt=0.0, le=2.0)] = 0.2
    """IR distances beyond this (the avoidance layer's sensing range) are fed as this."""
    episode_steps: Annotated[int, Field(ge=1, le=100_000)] = 300
    """Control steps per episode (Ts = 0.05 s)."""
    target_distance: tuple[Distance, Distance] = (0.1, 1.5)
    """Range of the start-to-target distance (m), drawn uniformly."""
    moving_target_fraction: Annotated[float, Field(ge=0.0, le=1.0)] = 0.5
    """Follower: the share of episodes whose target moves (slot-like), at up to ``target_speed``."""
    target_speed: Annotated[float, Field(ge=0.0, le=1.0)] = 0.05
    """Follower: the fastest a moving target goes (m/s)."""
    follower_policy: PolicyName = "follower"
    """Leader: the follower policy (shipped name or checkpoint path) that drives the followers."""
    obstacle_probability: Annotated[float, Field(ge=0.0, le=1.0)] = 0.7
    """The share of episodes with obstacles: near the path (follower), across the followers' lanes
    (leader); some of the follower's are robot-sized and stand beside its start or target."""
    max_obstacles: Annotated[int, Field(ge=0, le=50)] = 3
    """The most obstacles in one episode."""
    avoidance: bool = True
    """Run the simulation's Braitenberg layer (the authors' additive law) after the policy, as the lab."""
    follower_offset: Annotated[float, Field(ge=0.0, le=10.0)] = 0.8
    """Leader: followers start up to this far from their slots (large values teach waiting)."""
    init_policy: PolicyName | None = None
    """Start the actor from this trained policy (shipped name or path); inputs it lacks (d_s) start
    with zero weights."""
    init_wait_gain: Annotated[float, Field(ge=0.0, le=100.0)] = 0.0
    """Leader: how much the warm start waits. With ``init_law``, K_f of eq. 6 (1/s); with
    ``init_policy``, its wheel speeds divided by ``1 + init_wait_gain·d_s`` (1/m, or eq. 6's form, see
    ``init_wait_form``), fitted into the network before training (:mod:`khepera_lab.rl.prior`); 0 with
    ``init_policy`` starts from it as it is, ignoring d_s."""
    init_wait_form: Literal["divide", "subtract"] = "divide"
    """Leader, with ``init_policy`` and ``init_wait_gain``: ``divide`` as above; ``subtract``, paper eq. 6,
    the wheels scaled by min(v_max, K_p·d − init_wait_gain·d_s) / min(v_max, K_p·d) with K_p =
    wheel_limit / 0.05 m: the leader drives on far from its goal and waits near it."""
    init_wait_floor: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0
    """Leader, with ``init_law``: the slowest eq. 6 lets the leader go while the formation is apart
    (m/s; never above its free speed, so it still stops at its goal). 0 is eq. 6 as the paper writes
    it, which stands a leader still wherever K_f·d_s ≥ K_p·d (see :func:`khepera_lab.rl.prior.
    villela_actions`)."""
    init_law: Literal["none", "villela"] = "none"
    """``villela`` starts the actor fitted to Villela's law at the wheel limit (v_max = ``wheel_limit``,
    K_r 0.05 m, ω_max π/2; a leader's is eq. 6 with K_f = ``init_wait_gain``, its turn kept at the wheel
    limit, on every heading too) on the task's own states
    (:func:`khepera_lab.rl.prior.fit_law_prior`); ``anchor_weight`` then keeps fine-tuning near it.
    ``none``: from scratch, or from ``init_policy`` (the two are exclusive). The recipe's default."""
    rewards: dict[str, float] = field(default_factory=lambda: RewardWeights().model_dump())
    """The paper's reward weights (SPEC §5)."""
    distance_weight: Annotated[float, Field(ge=0.0, le=1e4)] = 10.0
    """Added term -distance_weight·d (the IAE integrand); 0, with the other added terms, is the paper's."""
    heading_fade: Annotated[float, Field(ge=0.0, le=10.0)] = 0.05
    """Follower: the heading term fades within this distance of the target (m); 0 keeps it whole."""
    arrival_bonus: Annotated[float, Field(ge=0.0, le=1e4)] = 2.0
    """Added reward per step within ``arrival_radius`` of the target."""
    arrival_radius: Annotated[float, Field(ge=0.0, le=10.0)] = 0.02
    conflict_weight: Annotated[float, Field(ge=0.0, le=1e4)] = 50.0
    """Added term -conflict_weight·(the wheel-speed change the avoidance layer made, m/s)."""
    d_s_weight: Annotated[float, Field(ge=0.0, le=1e4)] = 0.0
    """Leader: added term -d_s_weight·d_s, beside the paper's -w_ds·d_s²."""
    wait_weight: Annotated[float, Field(ge=0.0, le=1e4)] = 0.0
    """Leader: added term -wait_weight·d_s·max(0, v/v_max) (v its commanded forward speed), the cost of
    driving on while the formation is apart, charged in the step it happens."""
    follower_fault_probability: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0
    """Leader: the share of episodes in which one follower fails (stops, wears a wheel, or is
    kidnapped) at a random time, so the leader learns to go on without it."""
    validate_every: Annotated[int, Field(ge=0, le=10_000_000)] = 5_000
    """Steps between two validations of the greedy policy; the best one is kept (0: keep the last)."""
    validation_layouts: Annotated[int, Field(ge=0, le=100)] = 4
    """Formation layouts per validation (of their own seed, not the evaluation suite's): the policy is
    judged as it is used, every robot of a formation driven by it (the leader's followers by the
    follower policy)."""
    validation_leader_weight: Annotated[float, Field(ge=0.0, le=1.0)] = 1.0
    """Leader: the weight of the leader's own IAE in a validation's score (1: the total IAE, leader and
    followers alike). Below 1 the followers' errors count more, so a snapshot whose leader waits for
    them (more leader IAE, less follower IAE) can be kept: with 1 no snapshot of the recipe ever beat
    the warm start, which ignores d_s."""


LEADER_WAIT_GAIN = 2.4
"""K_f (1/s) of the recipe leader's law prior (paper eq. 6 at the wheel limit): chosen on the `obstacles`
and `formation` bars together (``benchmarks/obstacles_bar.py``, ``README.md``)."""
LEADER_WAIT_FLOOR = 0.01
"""The recipe leader's law prior never slows below this (m/s, a tenth of the wheel limit) while its
formation is apart, so a formation that cannot close where it stands does not hold it there for good
(``README.md``: the stalls of eq. 6 without it)."""


def default_ddpg(role: Role) -> DDPGConfig:
    """The recipe's DDPG settings. Both roles fine-tune a law prior (``TaskConfig.init_law``):
    critic-only updates first, a smaller actor rate, the actor anchored to its start (so that
    fine-tuning improves on the law rather than forgetting it); the follower on 4 batched worlds
    (80,000 transitions, 20,000 updates: ``envs``), the leader on the single pymunk env. Both explore
    with Ornstein-Uhlenbeck noise (the authors' keras-rl choice; θ 0.15, σ 0.3 follower, 0.2 leader),
    and both carry CAPS smoothness terms (0.2, 0.2), so that the policies do not flip their wheels step
    to step."""
    # Shared: fine-tuning a law prior (critic-only updates first, a slower actor, the anchor), OU
    # exploration and the CAPS terms.
    shared = {
        "critic_warmup_updates": 4_000, "actor_lr": 1e-4, "anchor_weight": 5.0, "noise": "ou",
        "smooth_temporal": 0.2, "smooth_spatial": 0.2,
    }  # fmt: skip
    if role == "follower":
        return DDPGConfig(total_steps=80_000, learning_starts=3_000, noise_sigma=0.3, envs=4, **shared)
    return DDPGConfig(total_steps=30_000, learning_starts=2_000, noise_sigma=0.2, **shared)


def default_task(role: Role) -> TaskConfig:
    """The task settings the shipped policies were trained with (see ``assets/policies/README.md``).

    * ``follower``: started from Villela's law at the wheel limit (:mod:`khepera_lab.rl.prior`); the
      go-to-target env with IR inputs and the avoidance layer on, obstacles and robot-sized bystanders
      in 70 % of the episodes, half of the targets moving like slots;
    * ``leader``: started from eq. 6 at the wheel limit with K_f :data:`LEADER_WAIT_GAIN` and a floor of
      :data:`LEADER_WAIT_FLOOR`; formation episodes with followers (driven by the follower policy) up
      to 0.8 m off their slots, one failing in 30 % of them, and obstacles across their lanes.
    """
    if role == "follower":
        return TaskConfig(role="follower", init_law="villela")
    return TaskConfig(
        role="leader",
        episode_steps=600,
        target_distance=(0.5, 2.5),
        moving_target_fraction=0.0,
        obstacle_probability=0.6,
        max_obstacles=2,
        distance_weight=10.0,
        d_s_weight=0.0,
        init_law="villela",
        init_wait_gain=LEADER_WAIT_GAIN,
        init_wait_floor=LEADER_WAIT_FLOOR,
        follower_fault_probability=0.3,
    )


UNSETTABLE = ("role", "seed", "rewards")
"""Fields that ``--task``/``--ddpg`` and sweeps do not set: the role and the seed have their own options,
the reward weights are the paper's."""


def settings_of(target: DDPGConfig | TaskConfig) -> dict[str, Any]:
    """The fields of a config that ``FIELD=VALUE`` may set, and their types."""
    return dataclass_settings(type(target), UNSETTABLE)


def apply_overrides(target: DDPGConfig | TaskConfig, assignments: Sequence[str], what: str) -> list[str]:
    """Set ``FIELD=VALUE`` assignments on a config (``what``: ``task`` or ``ddpg``, the option they came
    with), each VALUE read by :mod:`khepera_lab.model.overrides` as its field's type; returns them
    normalised (for the command line a run records). Unknown fields and bad values are refused by name."""
    values = parse_assignments(assignments, settings_of(target), f"--{what}")
    for name, value in values.items():
        setattr(target, name, value)
    return [f"{name.strip()}={text}" for name, _, text in (a.partition("=") for a in assignments)]


def set_values(target: DDPGConfig | TaskConfig, values: Mapping[str, object], section: str) -> None:
    """Set settings read from a file (a sweep spec's ``task.X``/``ddpg.X``), each checked as an
    assignment's VALUE is; ``section`` names them in errors."""
    for name, value in check_values(values, settings_of(target), f"{section}.").items():
        setattr(target, name, value)


# -------------------------------------------------------------------------------- environments
@dataclass(frozen=True, kw_only=True)
class EnvConfig:
    """What both environments are built from: the robot, the arena, the episodes, the observation and
    the reward. Each environment has its own defaults (:class:`GoToTargetConfig`,
    :class:`FormationEnvConfig`); an environment's keyword arguments are these fields."""

    robot: KheperaIV = field(default_factory=KheperaIV)
    """The robot model; its ``max_wheel_speed`` is the action bound."""
    arena: Arena = field(default_factory=Arena)
    rewards: RewardWeights = field(default_factory=RewardWeights)
    """The paper's reward weights (SPEC §5)."""
    control_period: float = 0.05
    """Ts (s): one environment step."""
    substeps: int = 5
    """Physics substeps per control period."""
    max_episode_steps: int | None = 300
    """The environment truncates an episode after this many steps; None: never (``gymnasium.make``
    leaves truncation to its ``TimeLimit`` wrapper)."""
    target_distance: tuple[float, float] = (0.1, 1.2)
    """Range of the start-to-target distance (m), drawn uniformly."""
    margin: float = 0.3
    """Starts and targets keep this far from the walls (m)."""
    features: tuple[str, ...] = ("e", "d")
    """The observation's features by name (:mod:`khepera_lab.controllers.features`), starting with e, d."""
    extras: tuple[str, ...] = ()
    """``("ir",)`` adds the eight IR features."""
    avoidance: bool = False
    """Run the simulation's Braitenberg layer after the agent's action, as the lab does."""
    obstacle_probability: float = 0.0
    """The share of episodes with obstacles."""
    max_obstacles: int = 1
    """The most obstacles in one episode."""
    distance_weight: float = 0.0
    heading_fade: float = 0.0
    arrival_bonus: float = 0.0
    arrival_radius: float = 0.02
    conflict_weight: float = 0.0
    """The added reward terms: see :class:`khepera_lab.sim.rewards.RewardShaping`."""
    arrival_tolerance: float = 0.05
    """``info["arrived"]`` when the (leader's) distance is below this (m)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "target_distance", tuple(self.target_distance))
        object.__setattr__(self, "features", tuple(self.features))
        object.__setattr__(self, "extras", tuple(self.extras))
        low_high = self.target_distance
        if len(low_high) != 2 or not 0.0 <= low_high[0] < low_high[1]:
            raise ValueError(f"target_distance must be (min, max) with 0 <= min < max, got {self.target_distance}")
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be at least 1 or None, got {self.max_episode_steps}")
        check_feature_names(self.features, self.extras, cooperative=False)

    @property
    def observation_names(self) -> tuple[str, ...]:
        """The features observed (a follower's, in a formation): ``features`` plus the extras'."""
        return check_feature_names(self.features, self.extras, cooperative=False)

    @property
    def shaping(self) -> RewardShaping:
        """The reward terms added to the paper's."""
        return RewardShaping(
            distance_weight=self.distance_weight,
            heading_fade=self.heading_fade,
            arrival_bonus=self.arrival_bonus,
            arrival_radius=self.arrival_radius,
            conflict_weight=self.conflict_weight,
        )

    @classmethod
    def of(cls, config: EnvConfig | TaskConfig | None = None, **settings: Any) -> Self:
        """An environment's settings: ``config`` (given a :class:`TaskConfig`, the settings
        :func:`env_config` cuts from it; given nothing, the defaults) with ``settings`` changed. The one
        place where an environment's keyword arguments are read."""
        if isinstance(config, TaskConfig):
            config = env_config(config)
        base = cls() if config is None else config
        if not isinstance(base, cls):
            raise TypeError(f"expected a {cls.__name__}, got a {type(base).__name__}")
        return base.replace(**settings) if settings else base

    def replace(self, **settings: Any) -> Self:
        """A copy with ``settings`` changed; an unknown name is a TypeError naming it."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(settings) - known)
        if unknown:
            raise TypeError(f"{type(self).__name__} has no setting {unknown[0]!r} (known: {', '.join(sorted(known))})")
        return dataclasses.replace(self, **settings)


RewardKind = Literal["shaped", "paper", "progress"]
ActionKind = Literal["wheels", "unicycle"]


@dataclass(frozen=True, kw_only=True)
class GoToTargetConfig(EnvConfig):
    """:class:`~khepera_lab.rl.go_to_target.GoToTargetEnv`'s settings; the defaults are the env's."""

    target_speed: float = 0.0
    """The fastest a moving target goes (m/s); 0: targets stand still."""
    moving_probability: float = 1.0
    """The share of episodes whose target moves (when ``target_speed`` > 0)."""
    terminate_on_arrival: bool = False
    """End an episode (terminated) once d < ``arrival_tolerance``."""
    reward: RewardKind = "shaped"
    """``shaped``: the paper's follower reward plus the added terms; ``paper``: R_f exactly;
    ``progress``: the distance gained per step at full speed's scale, plus ``goal_bonus`` on arrival
    (the ``-v1`` id's reward, for off-the-shelf learners)."""
    distance_weight: float = 10.0
    heading_fade: float = 0.05
    arrival_bonus: float = 2.0
    goal_bonus: float = 10.0
    """``progress``: the reward of the step that arrives (and, with ``terminate_on_arrival``, ends)."""
    step_cost: float = 0.0
    """``progress``: subtracted from every step's reward, so that a robot which circles or waits near
    the target pays for the time (the task becomes minimum-time; the ``-v2`` id's 0.25)."""
    effort_cost: float = 0.0
    """``progress``: subtracted times the mean of the squared wheel commands as shares of the limit
    (0 to 1 a step): a control cost, so that the best action of a step is inside the action box rather
    than at a corner (the ``-v3`` id's 0.25)."""
    action: ActionKind = "wheels"
    """``wheels``: the action is (v_L, v_R) in m/s; ``unicycle``: (forward, turn) as shares of the wheel
    limit in [-1, 1] (:func:`khepera_lab.rl.common.unicycle_action`; the ``-v4`` id's)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.reward not in ("shaped", "paper", "progress"):
            raise ValueError(f"reward must be 'shaped', 'paper' or 'progress', got {self.reward!r}")
        if self.action not in ("wheels", "unicycle"):
            raise ValueError(f"action must be 'wheels' or 'unicycle', got {self.action!r}")
        if not (math.isfinite(self.step_cost) and self.step_cost >= 0.0):
            raise ValueError(f"step_cost must be a finite number >= 0, got {self.step_cost}")
        if not (math.isfinite(self.effort_cost) and self.effort_cost >= 0.0):
            raise ValueError(f"effort_cost must be a finite number >= 0, got {self.effort_cost}")

    @property
    def shaping(self) -> RewardShaping:
        """The added terms (all zero for ``reward="paper"``)."""
        if self.reward == "paper":
            return RewardShaping(arrival_radius=self.arrival_radius)
        return super().shaping


@dataclass(frozen=True, kw_only=True)
class FormationEnvConfig(EnvConfig):
    """:class:`~khepera_lab.rl.formation_env.FormationEnv`'s settings (and the cooperative leader's
    env's); the defaults are the env's: the paper's rewards, no added term."""

    followers: int = 2
    cooperative: bool = True
    """The leader observes d_s and its reward has the d_s term (paper §3.2)."""
    formation: FormationConfig = field(default_factory=lambda: FormationConfig(shape="wedge", spacing=0.5))
    """The followers' slots (a shape and spacing, or explicit slots)."""
    follower_offset: float = 0.6
    """Followers start up to this far from their slots (m)."""
    min_separation: float = 0.2
    """No two robots start closer than this (m)."""
    d_s_weight: float = 0.0
    """A cooperative leader's added term -d_s_weight·d_s."""
    wait_weight: float = 0.0
    """A cooperative leader's added term -wait_weight·d_s·max(0, v/v_max), v its commanded forward speed."""
    follower_fault_probability: float = 0.0
    """The share of episodes in which one follower fails at a random time in the first half of the
    episode: its motors stop, a wheel wears to 0-40 % of its speed, or it is kidnapped to a random place
    (one of the three, uniformly; :meth:`khepera_lab.rl.episodes.EpisodeSampler.follower_fault`)."""
    arena: Arena = field(default_factory=lambda: Arena(width=5.0, height=4.0))
    max_episode_steps: int | None = 600
    target_distance: tuple[float, float] = (0.3, 2.5)
    max_obstacles: int = 2

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.followers < 1:
            raise ValueError("a formation needs at least one follower")
        if not 0.0 <= self.follower_fault_probability <= 1.0:
            raise ValueError(f"follower_fault_probability must be in [0, 1], got {self.follower_fault_probability}")
        if not (math.isfinite(self.wait_weight) and self.wait_weight >= 0.0):
            raise ValueError(f"wait_weight must be a finite number >= 0, got {self.wait_weight}")

    @property
    def leader_names(self) -> tuple[str, ...]:
        """The leader's features: the followers', with d_s after e, d when cooperative."""
        return with_d_s(self.observation_names) if self.cooperative else self.observation_names

    @property
    def shaping(self) -> RewardShaping:
        return dataclasses.replace(super().shaping, d_s_weight=self.d_s_weight, wait_weight=self.wait_weight)


def env_config(task: TaskConfig) -> GoToTargetConfig | FormationEnvConfig:
    """The environment a task trains on, as settings: the go-to-target env for a follower, the
    cooperative formation for a leader (whose followers' features are set by the follower policy
    that drives them). The one place where a task's names become an environment's."""
    shared: dict[str, Any] = {
        "robot": KheperaIV(max_wheel_speed=task.wheel_limit),
        "rewards": RewardWeights(**task.rewards),
        "max_episode_steps": task.episode_steps,
        "target_distance": task.target_distance,
        "margin": task.margin,
        "avoidance": task.avoidance,
        "obstacle_probability": task.obstacle_probability,
        "max_obstacles": task.max_obstacles,
        "distance_weight": task.distance_weight,
        "heading_fade": task.heading_fade,
        "arrival_bonus": task.arrival_bonus,
        "arrival_radius": task.arrival_radius,
        "conflict_weight": task.conflict_weight,
    }
    if task.role != "leader":
        return GoToTargetConfig(
            arena=Arena(width=task.arena[0], height=task.arena[1]),
            features=task.features,
            target_speed=task.target_speed,
            moving_probability=task.moving_target_fraction,
            **shared,
        )
    return FormationEnvConfig(
        cooperative=True,
        follower_offset=task.follower_offset,
        d_s_weight=task.d_s_weight,
        wait_weight=task.wait_weight,
        follower_fault_probability=task.follower_fault_probability,
        **shared,
    )
