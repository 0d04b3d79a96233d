"""The settings of a training run, as plain dataclasses that import without torch.

* :class:`DDPGConfig`: the algorithm's hyperparameters (:mod:`khepera_lab.rl.ddpg` reads them).
* :class:`TaskConfig`: the environment side: which policy is trained, on what episodes, with what reward.

Both are saved in a run's ``config.json`` and in the checkpoint's metadata, so that a policy says how it
was made.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from khepera_lab.model.scenario import RewardWeights

Role = Literal["follower", "leader"]


@dataclass
class DDPGConfig:
    """Hyperparameters of one DDPG run (Lillicrap et al. 2016, with TD3's delayed actor updates)."""

    seed: int = 0
    """Seeds torch, the replay sampling, the exploration noise and the environment's first reset."""
    total_steps: int = 40_000
    """Environment steps (one transition each)."""
    learning_starts: int = 2_000
    """Steps before the first update: uniformly random actions, or the warm-start actor plus noise."""
    critic_warmup_updates: int = 0
    """With a warm-started actor: critic-only updates first, so an untrained critic cannot undo it."""
    batch_size: int = 256
    """Transitions per gradient update, sampled uniformly from the replay buffer."""
    buffer_size: int = 200_000
    """Replay buffer capacity (transitions); the oldest are overwritten."""
    gamma: float = 0.99
    """Discount factor of the Bellman target."""
    tau: float = 0.005
    """Soft update rate of the target networks."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    actor_hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the actor (ReLU); its output is tanh times the wheel limit."""
    critic_hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the critic Q(s, a) (ReLU)."""
    updates_per_step: int = 1
    """Gradient updates of the critic per environment step."""
    policy_delay: int = 2
    """The actor and the targets are updated every ``policy_delay`` critic updates (CleanRL's default)."""
    noise: Literal["gaussian", "ou"] = "gaussian"
    """Exploration noise: independent Gaussian, or Ornstein-Uhlenbeck (the authors' keras-rl setting)."""
    noise_sigma: float = 0.2
    """Exploration noise scale, as a fraction of the wheel limit."""
    ou_theta: float = 0.15
    """Mean reversion of the Ornstein-Uhlenbeck noise (per step)."""
    reward_scale: float = 0.01
    """Rewards are multiplied by this before they enter the buffer: same optimum, O(1) critic targets."""
    threads: int = 1
    """torch intra-op threads; 1 is fastest for these small networks and leaves a core free."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


POSITION_FEATURES = ("e", "d", "d_fine", *(f"ir_{k}" for k in range(8)))
"""What the shipped position policy sees: its errors, the distance once more on a fine scale, the IR."""


@dataclass
class TaskConfig:
    """The environment side of a run: what the policy sees, how episodes start, what is rewarded."""

    role: Role = "follower"
    """``follower``: the position policy on the go-to-target env (it also drives a non-cooperative
    leader); ``leader``: the cooperative leader in formation episodes, its followers driven by a
    trained follower."""
    wheel_limit: float = 0.1
    """Wheel speed saturation (m/s); the policy's output scale."""
    features: tuple[str, ...] = POSITION_FEATURES
    """The policy's inputs by name (a leader's get ``d_s`` added after e, d)."""
    arena: tuple[float, float] = (4.0, 3.0)
    """Follower: arena width and height (m)."""
    margin: float = 0.3
    """Starts and targets keep this far from the walls (m)."""
    d_clip: float = 1.0
    """Distances beyond this are fed to the policy as this value (it saturates there anyway)."""
    d_fine_clip: float = 0.1
    """``d_fine`` is d clipped to this, so the policy resolves the last centimetres."""
    d_s_clip: float = 2.0
    """Leader: d_s beyond this is fed as this."""
    ir_clip: float = 0.2
    """IR distances beyond this (the avoidance layer's sensing range) are fed as this."""
    episode_steps: int = 300
    """Control steps per episode (Ts = 0.05 s)."""
    target_distance: tuple[float, float] = (0.1, 1.5)
    """Range of the start-to-target distance (m), drawn uniformly."""
    moving_target_fraction: float = 0.5
    """Follower: the share of episodes whose target moves (slot-like), at up to ``target_speed``."""
    target_speed: float = 0.05
    """Follower: the fastest a moving target goes (m/s)."""
    follower_policy: str = "follower"
    """Leader: the follower policy (shipped name or checkpoint path) that drives the followers."""
    obstacle_probability: float = 0.7
    """The share of episodes with obstacles: near the path (follower), across the followers' lanes
    (leader); some of the follower's are robot-sized and stand beside its start or target."""
    max_obstacles: int = 3
    """The most obstacles in one episode."""
    avoidance: bool = True
    """Run the simulation's Braitenberg layer (the authors' additive law) after the policy, as the lab."""
    follower_offset: float = 0.8
    """Leader: followers start up to this far from their slots (large values teach waiting)."""
    init_policy: str | None = None
    """Start the actor from this trained policy (shipped name or path); inputs it lacks (d_s) start
    with zero weights."""
    rewards: dict[str, float] = field(default_factory=lambda: RewardWeights().model_dump())
    """The paper's reward weights (SPEC §5)."""
    distance_weight: float = 10.0
    """Added term -distance_weight·d (the IAE integrand); 0, with the other added terms, is the paper's."""
    heading_fade: float = 0.05
    """Follower: the heading term fades within this distance of the target (m); 0 keeps it whole."""
    arrival_bonus: float = 2.0
    """Added reward per step within ``arrival_radius`` of the target."""
    arrival_radius: float = 0.02
    conflict_weight: float = 50.0
    """Added term -conflict_weight·(the wheel-speed change the avoidance layer made, m/s)."""
    d_s_weight: float = 0.0
    """Leader: added term -d_s_weight·d_s, beside the paper's -w_ds·d_s²."""
    validate_every: int = 5_000
    """Steps between two validations of the greedy policy; the best one is kept (0: keep the last)."""
    validation_layouts: int = 4
    """Formation layouts per validation (of their own seed, not the evaluation suite's): the policy is
    judged as it is used, every robot of a formation driven by it (the leader's followers by the
    follower policy)."""


def default_ddpg(role: Role) -> DDPGConfig:
    """The DDPG settings the shipped policies were trained with: from scratch for the follower;
    for the leader, fine-tuning from the follower (critic-only updates first, a smaller actor rate).
    Both explore with Ornstein-Uhlenbeck noise (the authors' keras-rl choice; θ 0.15, σ 0.3)."""
    if role == "follower":
        return DDPGConfig(total_steps=40_000, learning_starts=3_000, noise="ou", noise_sigma=0.3)
    return DDPGConfig(
        total_steps=30_000,
        learning_starts=2_000,
        critic_warmup_updates=4_000,
        actor_lr=1e-4,
        noise="ou",
        noise_sigma=0.2,
    )


def default_task(role: Role) -> TaskConfig:
    """The task settings the shipped policies were trained with (see ``assets/policies/README.md``).

    * ``follower``: the go-to-target env with IR inputs and the avoidance layer on, obstacles and
      robot-sized bystanders in 70 % of the episodes, half of the targets moving like slots;
    * ``leader``: started from the follower; formation episodes with followers (driven by the
      follower) up to 0.8 m off their slots and obstacles across their lanes.
    """
    if role == "follower":
        return TaskConfig(role="follower")
    return TaskConfig(
        role="leader",
        episode_steps=600,
        target_distance=(0.5, 2.5),
        moving_target_fraction=0.0,
        obstacle_probability=0.6,
        max_obstacles=2,
        distance_weight=10.0,
        d_s_weight=0.0,
        init_policy="follower",
    )


def apply_overrides(target: DDPGConfig | TaskConfig, assignments: list[str], what: str) -> list[str]:
    """Set ``field=value`` pairs on a config, each value parsed as its field's type; returns them
    normalised (for the command line a run records). Unknown fields and bad values are refused by name."""
    import dataclasses
    import json
    import math

    fields = {f.name: f for f in dataclasses.fields(target)}
    applied = []
    for assignment in assignments:
        name, sep, text = assignment.partition("=")
        name = name.strip()
        if not sep or name not in fields or name in ("role", "seed", "rewards"):
            known = ", ".join(sorted(set(fields) - {"role", "seed", "rewards"}))
            raise ValueError(f"--{what} {assignment!r}: expected FIELD=VALUE with FIELD one of {known}")
        current = getattr(target, name)
        try:
            if isinstance(current, bool):
                if text.lower() not in ("true", "false"):
                    raise ValueError("true or false")
                value: object = text.lower() == "true"
            elif isinstance(current, int) and not isinstance(current, bool):
                value = int(text)
            elif isinstance(current, float):
                value = float(text)
                if not math.isfinite(value):
                    raise ValueError("a finite number")
            elif isinstance(current, tuple):
                parsed = json.loads(text)
                if not isinstance(parsed, list):
                    raise ValueError("a JSON list")
                value = tuple(parsed)
            elif current is None or isinstance(current, str):
                value = None if text.lower() == "none" else text
            else:
                raise ValueError("a value of a settable type")
        except (ValueError, json.JSONDecodeError) as error:
            raise ValueError(f"--{what} {name}: {text!r} is not {error}") from None
        setattr(target, name, value)
        applied.append(f"{name}={text}")
    return applied
