"""The settings of a training run, as plain dataclasses that import without torch.

* :class:`DDPGConfig`: the algorithm's hyperparameters (:mod:`khepera_lab.rl.ddpg` reads them).
* :class:`TaskConfig`: the environment side: which policy is trained, on what episodes, with what reward.

Both are saved in a run's ``config.json`` and in the checkpoint's metadata, so that a policy says how it
was made.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from khepera_lab.scenario import RewardWeights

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


@dataclass
class TaskConfig:
    """The environment side of a run: what the policy sees and how episodes start."""

    role: Role = "follower"
    """``follower``: (e, d) on the go-to-target env; ``leader``: (e_l, d_l, d_s) in formation episodes."""
    wheel_limit: float = 0.1
    """Wheel speed saturation (m/s); the policy's output scale."""
    arena: tuple[float, float] = (4.0, 3.0)
    """Follower: arena width and height (m)."""
    margin: float = 0.3
    """Follower: starts and targets keep this far from the walls (m)."""
    d_clip: float = 1.0
    """Distances (d, d_s) beyond this are fed to the policy as this value (it saturates there anyway)."""
    episode_steps: int = 300
    """Control steps per episode (Ts = 0.05 s)."""
    target_distance: tuple[float, float] = (0.1, 1.2)
    """Range of the start-to-target distance (m), drawn uniformly."""
    moving_target_fraction: float = 0.5
    """Follower: the share of episodes whose target moves (slot-like), at up to ``target_speed``."""
    target_speed: float = 0.05
    """Follower: the fastest a moving target goes (m/s)."""
    follower_policy: str = "follower"
    """Leader: the follower policy (shipped name or checkpoint path) that drives the followers."""
    obstacle_probability: float = 0.0
    """Follower: the share of episodes with an obstacle on the way (the Braitenberg layer on then)."""
    avoidance: bool = False
    """Run the simulation's Braitenberg layer after the policy, as the lab does."""
    follower_offset: float = 0.6
    """Leader: followers start up to this far from their slots (large values teach waiting)."""
    init_policy: str | None = None
    """Start the actor from this trained policy (shipped name or path). The leader starts from the
    follower (its d_s weights zero): the non-cooperative leader, which then learns to wait; the
    follower is fine-tuned with obstacles and the avoidance layer from the free-space follower."""
    rewards: dict[str, float] = field(default_factory=lambda: RewardWeights().model_dump())
    """The paper's reward weights (SPEC §5)."""
    distance_weight: float = 0.0
    """Added term -distance_weight·d (the IAE integrand); 0 is the paper's reward."""


def default_ddpg(role: Role) -> DDPGConfig:
    """The DDPG settings the shipped policies were trained with: from scratch for the follower;
    for the leader, fine-tuning from the follower (critic-only updates first, a smaller actor rate)."""
    if role == "follower":
        return DDPGConfig(total_steps=40_000)
    return DDPGConfig(total_steps=40_000, critic_warmup_updates=10_000, actor_lr=3e-4)


def default_task(role: Role) -> TaskConfig:
    """The task settings the shipped policies were trained with (see ``assets/policies/README.md``).

    * ``follower``: free space, half of the targets moving like slots, reward R_f - 10·d;
    * ``leader``: started from the follower, followers (driven by the follower) up to 0.6 m off
      their slots, reward R_l - 5·d_l (with the d_s term).
    """
    if role == "follower":
        return TaskConfig(role="follower", distance_weight=10.0)
    return TaskConfig(
        role="leader",
        episode_steps=600,
        target_distance=(0.3, 2.5),
        moving_target_fraction=0.0,
        distance_weight=5.0,
        init_policy="follower",
    )
