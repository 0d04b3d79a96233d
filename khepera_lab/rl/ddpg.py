"""DDPG (Lillicrap et al. 2016) in torch, in one file that reads top to bottom.

The pieces, in order (the typed config is :class:`khepera_lab.rl.config.DDPGConfig`): the actor and
critic MLPs; a replay buffer; exploration noise (Gaussian or Ornstein-Uhlenbeck); one gradient update
(critic on the Bellman target, actor on -Q, soft updates of both target networks); the training loop.
Everything is seeded from ``config.seed``.

Inputs are normalised the same way the numpy actor of :mod:`khepera_lab.controllers.ddpg` does it (clip
to ``observation_low..high``, divide by ``observation_scale``), and actions live in [-1, 1] inside the
networks and become wheel speeds for the environment by ``ActorSpec.wheels`` (times the wheel limit, or
read as (forward, turn) shares). Rewards are multiplied by
``reward_scale`` before they enter the buffer: the optimum is unchanged, the critic's targets stay O(1).

Cost on this machine: a gradient update (batch 256) is hundreds of times an environment step, so the
network size, the batch and the update ratio set the training time, not the simulation.

torch is imported here and only here: the lab runs without it (``pip install khepera-lab[train]``).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from khepera_lab.controllers.ddpg import ActorSpec, NumpyActor
from khepera_lab.rl.config import DDPGConfig

__all__ = ["DDPG", "DDPGConfig", "Episode", "TrainResult", "train"]


# ---------------------------------------------------------------------------------------- networks
def mlp(sizes: tuple[int, ...]) -> nn.Sequential:
    """Linear layers with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[k], sizes[k + 1]))
        if k < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """mu(s) = tanh(MLP(normalised s)) in [-1, 1]^2; ``ActorSpec.wheels`` makes it (v_L, v_R)."""

    def __init__(self, spec: ActorSpec) -> None:
        super().__init__()
        self.net = mlp((len(spec.observation_names), *spec.hidden_sizes, 2))
        self.register_buffer("low", torch.tensor(spec.observation_low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(spec.observation_high, dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(spec.observation_scale, dtype=torch.float32))

    def normalise(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.clamp(observation, self.low, self.high) / self.scale

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(self.normalise(observation)))

    def layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The weights as numpy (weight, bias) pairs, for the numpy actor and the checkpoint."""
        linear = [m for m in self.net if isinstance(m, nn.Linear)]
        return [(m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy()) for m in linear]


def copy_matching(actor: Actor, spec: ActorSpec, initial: NumpyActor) -> None:
    """Copy ``initial``'s weights into ``actor`` (of ``spec``, the same hidden sizes), inputs matched by
    name: an input ``initial`` lacks gets zero weights, so ``actor`` computes exactly what it does."""
    linear = [m for m in actor.net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for k, (module, (weight, bias)) in enumerate(zip(linear, initial.layers, strict=True)):
            if k == 0:
                first = torch.zeros_like(module.weight)
                for column, name in enumerate(spec.observation_names):
                    if name in initial.observation_names:
                        source = initial.observation_names.index(name)
                        # The same physical input may be scaled differently: fold the ratio in.
                        ratio = spec.observation_scale[column] / initial.spec.observation_scale[source]
                        first[:, column] = torch.from_numpy(weight[:, source] * ratio).float()
                module.weight.copy_(first)
            else:
                module.weight.copy_(torch.from_numpy(weight).float())
            module.bias.copy_(torch.from_numpy(bias).float())


class Critic(nn.Module):
    """Q(s, a) from the normalised observation and the action in [-1, 1]."""

    def __init__(self, spec: ActorSpec, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp((len(spec.observation_names) + 2, *hidden, 1))
        self.register_buffer("low", torch.tensor(spec.observation_low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(spec.observation_high, dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(spec.observation_scale, dtype=torch.float32))

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        normalised = torch.clamp(observation, self.low, self.high) / self.scale
        return self.net(torch.cat([normalised, action], dim=1)).squeeze(1)


# ----------------------------------------------------------------------------------- replay buffer
class ReplayBuffer:
    """A ring buffer of transitions (s, a, r, s', terminated), sampled uniformly."""

    def __init__(self, capacity: int, observation_size: int, rng: np.random.Generator) -> None:
        self.observations = np.zeros((capacity, observation_size), dtype=np.float32)
        self.next_observations = np.zeros((capacity, observation_size), dtype=np.float32)
        self.actions = np.zeros((capacity, 2), dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.capacity = capacity
        self.size = 0
        self.position = 0
        self.rng = rng

    def add(
        self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, done: bool
    ) -> None:
        k = self.position
        self.observations[k], self.actions[k], self.rewards[k] = obs, action, reward
        self.next_observations[k], self.terminated[k] = next_obs, float(done)
        self.position = (k + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> tuple[torch.Tensor, ...]:
        index = self.rng.integers(0, self.size, size=batch_size)
        return tuple(
            torch.from_numpy(array[index])
            for array in (
                self.observations,
                self.actions,
                self.rewards,
                self.next_observations,
                self.terminated,
            )
        )


# ------------------------------------------------------------------------------------------- noise
class ExplorationNoise:
    """Gaussian noise, or Ornstein-Uhlenbeck (dx = -theta·x·dt + sigma·dW, dt = 1) reset each episode."""

    def __init__(self, kind: str, sigma: float, theta: float, rng: np.random.Generator) -> None:
        if kind not in ("gaussian", "ou"):
            raise ValueError(f"unknown exploration noise {kind!r} (gaussian or ou)")
        self.kind, self.sigma, self.theta, self.rng = kind, sigma, theta, rng
        self.state = np.zeros(2)

    def reset(self) -> None:
        self.state = np.zeros(2)

    def __call__(self) -> np.ndarray:
        if self.kind == "gaussian":
            return self.rng.normal(0.0, self.sigma, size=2)
        self.state = self.state - self.theta * self.state + self.sigma * self.rng.normal(size=2)
        return self.state


# ------------------------------------------------------------------------------------------ agent
class DDPG:
    """Actor, critic, their targets and optimisers, and the update step."""

    def __init__(self, spec: ActorSpec, config: DDPGConfig) -> None:
        self.spec = spec
        self.config = config
        self.actor = Actor(spec)
        self.critic = Critic(spec, config.critic_hidden)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic_target = copy.deepcopy(self.critic)
        fused = {"fused": True} if config.fast_updates else {}
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, **fused)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr, **fused)
        self._pairs = [
            (list(net.parameters()), list(target.parameters()))
            for net, target in ((self.actor, self.actor_target), (self.critic, self.critic_target))
        ]
        self.updates = 0
        self.anchor: Actor | None = None
        """The warm start's actor, frozen, when ``config.anchor_weight`` pulls the actor towards it."""

    def act(self, observation: np.ndarray) -> np.ndarray:
        """The deterministic action in [-1, 1]^2 for one observation."""
        with torch.no_grad():
            return self.actor(torch.from_numpy(np.asarray(observation, dtype=np.float32))[None])[0].numpy()

    def act_batch(self, observations: np.ndarray) -> np.ndarray:
        """The deterministic actions (n, 2) for n observations (a vector env's)."""
        with torch.no_grad():
            return self.actor(torch.from_numpy(np.asarray(observations, dtype=np.float32))).numpy()

    def update(self, batch: tuple[torch.Tensor, ...]) -> tuple[float, float | None]:
        """A critic step on the Bellman target; every ``policy_delay`` steps an actor step, soft updates."""
        obs, actions, rewards, next_obs, terminated = batch
        gamma, tau = self.config.gamma, self.config.tau
        with torch.no_grad():
            next_q = self.critic_target(next_obs, self.actor_target(next_obs))
            target = rewards + gamma * (1.0 - terminated) * next_q
        critic_loss = nn.functional.mse_loss(self.critic(obs, actions), target)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        self.updates += 1
        actor_loss_value = None
        actor_due = self.updates % self.config.policy_delay == 0
        if actor_due and self.updates > self.config.critic_warmup_updates:
            action = self.actor(obs)
            actor_loss = -self.critic(obs, action).mean() + self._smoothness(obs, next_obs, action)
            if self.anchor is not None:  # only then: another term in the graph changes the gradients' rounding
                actor_loss = actor_loss + self._anchoring(obs, action)
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            actor_loss_value = actor_loss.item()
            with torch.no_grad():
                for params, targets in self._pairs:
                    if self.config.fast_updates:
                        torch._foreach_lerp_(targets, params, tau)
                    else:
                        for p, p_target in zip(params, targets, strict=True):
                            p_target.mul_(1.0 - tau).add_(p, alpha=tau)
        return critic_loss.item(), actor_loss_value

    def _smoothness(self, obs: torch.Tensor, next_obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """CAPS regularisation (Mysore et al., "Regularizing Action Policies for Smooth Control with
        Reinforcement Learning", ICRA 2021): the temporal term keeps the actions at s and s' close,
        the spatial one the actions at s and at a nearby state; 0 when both weights are 0."""
        config = self.config
        penalty = torch.zeros(())
        if config.smooth_temporal > 0:
            penalty = penalty + config.smooth_temporal * torch.linalg.vector_norm(
                action - self.actor(next_obs), dim=1
            ).mean()
        if config.smooth_spatial > 0:
            nearby = obs + torch.randn_like(obs) * config.smooth_sigma * self.actor.scale
            penalty = penalty + config.smooth_spatial * torch.linalg.vector_norm(
                action - self.actor(nearby), dim=1
            ).mean()
        return penalty

    def _anchoring(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``anchor_weight`` times the mean squared distance between ``action`` and the warm start's
        action at ``obs``; 0 without a warm start or with the weight 0."""
        if self.anchor is None:
            return torch.zeros(())
        with torch.no_grad():
            anchored = self.anchor(obs)
        return self.config.anchor_weight * ((action - anchored) ** 2).sum(dim=1).mean()

    def numpy_actor(self) -> NumpyActor:
        return NumpyActor(self.spec, self.actor.layers(), "training actor")

    def warm_start(self, initial: NumpyActor) -> None:
        """Copy a trained actor of the same hidden sizes into the actor and its target.

        Inputs are matched by name; an input the initial actor lacks (d_s, for a leader started from
        the follower) gets zero weights, so the new actor starts out computing exactly the old one.
        """
        if initial.spec.output != self.spec.output:
            raise ValueError(f"cannot warm-start a {self.spec.output} actor from a {initial.spec.output} one")
        if initial.spec.hidden_sizes != self.spec.hidden_sizes:
            raise ValueError(
                f"cannot warm-start hidden sizes {list(self.spec.hidden_sizes)} from "
                f"{list(initial.spec.hidden_sizes)}"
            )
        copy_matching(self.actor, self.spec, initial)
        self.actor_target.load_state_dict(self.actor.state_dict())
        if self.config.anchor_weight > 0:
            self.anchor = copy.deepcopy(self.actor).requires_grad_(False)


# ------------------------------------------------------------------------------------ training loop
@dataclass
class Episode:
    """One row of the learning curve."""

    step: int
    episode: int
    episode_return: float
    length: int
    final_d: float
    arrived: bool
    wall_time: float


@dataclass
class TrainResult:
    agent: DDPG
    curve: list[Episode] = field(default_factory=list)
    wall_time: float = 0.0
    env_steps_per_second: float = 0.0
    updates_per_second: float = 0.0
    steps: int = 0
    """Environment steps taken (fewer than ``total_steps`` when a callback stopped the run)."""


EpisodeCallback = Callable[[Episode, DDPG], bool | None]
"""Called after each episode; return True to stop training early."""


def seed_everything(seed: int) -> np.random.Generator:
    """Seed torch and return the numpy generator the run draws from (buffer sampling, noise)."""
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def _start_run(
    spec: ActorSpec, config: DDPGConfig, rng: np.random.Generator, progress: bool, initial_actor: NumpyActor | None
) -> tuple[DDPG, ReplayBuffer, Any]:
    """A run's agent (warm-started if asked), its replay buffer and its progress bar (or None)."""
    agent = DDPG(spec, config)
    if initial_actor is not None:
        agent.warm_start(initial_actor)
    buffer = ReplayBuffer(config.buffer_size, len(spec.observation_names), rng)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.total_steps, unit="step", dynamic_ncols=True, mininterval=0.5)
    return agent, buffer, bar


def train(
    env: gym.Env,
    spec: ActorSpec,
    config: DDPGConfig,
    *,
    progress: bool = True,
    on_episode: EpisodeCallback | None = None,
    initial_actor: NumpyActor | None = None,
) -> TrainResult:
    """Train a DDPG agent on ``env`` (actions in m/s, bounded by ``spec.wheel_limit``), optionally
    starting from a trained actor (see :meth:`DDPG.warm_start`)."""
    torch.set_num_threads(config.threads)
    rng = seed_everything(config.seed)
    env.action_space.seed(config.seed)
    agent, buffer, bar = _start_run(spec, config, rng, progress, initial_actor)
    noise = ExplorationNoise(config.noise, config.noise_sigma, config.ou_theta, rng)
    result = TrainResult(agent)
    start = time.perf_counter()
    env_time = update_time = 0.0
    observation, _ = env.reset(seed=config.seed)
    noise.reset()
    episode_return, episode_length, episode_count = 0.0, 0, 0
    for step in range(config.total_steps):
        if step < config.learning_starts and initial_actor is None:
            action = rng.uniform(-1.0, 1.0, size=2)
        else:
            action = np.clip(agent.act(observation) + noise(), -1.0, 1.0)
        tick = time.perf_counter()
        next_observation, reward, terminated, truncated, info = env.step(spec.wheels(action).astype(np.float32))
        env_time += time.perf_counter() - tick
        buffer.add(observation, action, reward * config.reward_scale, next_observation, terminated)
        observation = next_observation
        episode_return += reward
        episode_length += 1

        if step >= config.learning_starts:
            tick = time.perf_counter()
            for _ in range(config.updates_per_step):
                agent.update(buffer.sample(config.batch_size))
            update_time += time.perf_counter() - tick

        if terminated or truncated:
            episode_count += 1
            row = Episode(
                step=step + 1,
                episode=episode_count,
                episode_return=float(episode_return),
                length=episode_length,
                final_d=float(info.get("d", math.nan)),
                arrived=bool(info.get("arrived", False)),
                wall_time=time.perf_counter() - start,
            )
            result.curve.append(row)
            stop = on_episode(row, agent) if on_episode is not None else None
            if bar is not None:
                recent = [r.episode_return for r in result.curve[-10:]]
                bar.set_postfix(ret=f"{np.mean(recent):.0f}", ep=episode_count, refresh=False)
            observation, _ = env.reset()
            noise.reset()
            episode_return, episode_length = 0.0, 0
            if stop:
                break
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    result.wall_time = time.perf_counter() - start
    steps_done = step + 1
    result.steps = steps_done
    result.env_steps_per_second = steps_done / env_time if env_time > 0 else 0.0
    result.updates_per_second = agent.updates / update_time if update_time > 0 else 0.0
    return result


def train_vector(
    envs: Any,
    spec: ActorSpec,
    config: DDPGConfig,
    *,
    progress: bool = True,
    on_episode: EpisodeCallback | None = None,
    initial_actor: NumpyActor | None = None,
) -> TrainResult:
    """:func:`train` on a Gymnasium vector env (``AutoresetMode.NEXT_STEP``, e.g. the batched
    :class:`~khepera_lab.rl.vector.GoToTargetVectorEnv`): each step of all its n sub-environments adds n
    transitions and is followed by ``updates_per_step`` gradient updates, so a run of ``total_steps``
    transitions makes n times fewer updates than :func:`train`'s. Each sub-environment has its own
    exploration noise; the step that starts a finished sub-environment's next episode adds nothing."""
    torch.set_num_threads(config.threads)
    rng = seed_everything(config.seed)
    count = int(envs.num_envs)
    agent, buffer, bar = _start_run(spec, config, rng, progress, initial_actor)
    noises = [ExplorationNoise(config.noise, config.noise_sigma, config.ou_theta, rng) for _ in range(count)]
    result = TrainResult(agent)
    start = time.perf_counter()
    env_time = update_time = 0.0
    observations, _ = envs.reset(seed=config.seed)
    returns, lengths = np.zeros(count), np.zeros(count, dtype=int)
    starting = np.zeros(count, dtype=bool)
    transitions = episode_count = 0
    stop = False
    while transitions < config.total_steps and not stop:
        if transitions < config.learning_starts and initial_actor is None:
            actions = rng.uniform(-1.0, 1.0, size=(count, 2))
        else:
            actions = np.clip(agent.act_batch(observations) + np.stack([n() for n in noises]), -1.0, 1.0)
        tick = time.perf_counter()
        following, rewards, terminated, truncated, info = envs.step(spec.wheels(actions).astype(np.float32))
        env_time += time.perf_counter() - tick
        for k in np.flatnonzero(~starting):
            buffer.add(observations[k], actions[k], float(rewards[k]) * config.reward_scale, following[k],
                       bool(terminated[k]))
        added = int((~starting).sum())
        transitions += added
        returns += np.where(starting, 0.0, rewards)
        lengths += ~starting
        if transitions >= config.learning_starts:
            tick = time.perf_counter()
            for _ in range(config.updates_per_step):
                agent.update(buffer.sample(config.batch_size))
            update_time += time.perf_counter() - tick
        finished = (terminated | truncated) & ~starting
        for k in np.flatnonzero(finished):
            episode_count += 1
            row = Episode(
                step=transitions,
                episode=episode_count,
                episode_return=float(returns[k]),
                length=int(lengths[k]),
                final_d=float(info["d"][k]) if "d" in info else math.nan,
                arrived=bool(info["arrived"][k]) if "arrived" in info else False,
                wall_time=time.perf_counter() - start,
            )
            result.curve.append(row)
            stop = bool(on_episode(row, agent)) if on_episode is not None else False
            noises[k].reset()
            returns[k], lengths[k] = 0.0, 0
            if stop:
                break
        starting = finished
        observations = following
        if bar is not None:
            bar.update(added)
    if bar is not None:
        bar.close()
    result.wall_time = time.perf_counter() - start
    result.steps = transitions
    result.env_steps_per_second = transitions / env_time if env_time > 0 else 0.0
    result.updates_per_second = agent.updates / update_time if update_time > 0 else 0.0
    return result
