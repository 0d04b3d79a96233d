"""Training benchmark: our DDPG against Stable-Baselines3's DDPG (default settings) on the same env.

Measures, in one run on this machine:

* environment steps/s of :class:`~khepera_lab.rl.envs.GoToTargetEnv` (random actions);
* gradient updates/s of our DDPG (batch and network sizes of the shipped follower);
* wall time until the greedy policy reaches the target (d < 5 cm) in >= 95 % of 100 seeded random
  go-to-target episodes (static targets, 300 steps = 15 s each), for our DDPG with the shipped follower's
  settings (from scratch, without its law prior) and for SB3 ``DDPG("MlpPolicy", env)`` with its
  defaults, on the same environment and reward.
  The policy is evaluated every ``--eval-every`` steps; evaluation time is not counted.

Run: ``.venv/bin/pip install -e '.[bench]'`` then ``.venv/bin/python benchmarks/training.py``.
Writes ``benchmarks/results/training.json`` and prints a summary.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from khepera_lab.rl.ddpg import DDPG, DDPGConfig, ReplayBuffer, train
from khepera_lab.rl.envs import GoToTargetEnv
from khepera_lab.rl.train import actor_spec, default_ddpg, default_task

EVAL_SEED = 50_000


def benchmark_env(task) -> GoToTargetEnv:
    """The evaluation/training env: the shipped follower's reward, static targets."""
    return GoToTargetEnv(
        max_episode_steps=task.episode_steps,
        target_distance=task.target_distance,
        rewards=None,
        distance_weight=task.distance_weight,
    )


def success_rate(policy, episodes: int = 100) -> float:
    """Share of seeded episodes in which the greedy policy gets within 5 cm of the target."""
    env = GoToTargetEnv(terminate_on_arrival=True)
    reached = 0
    for k in range(episodes):
        observation, _ = env.reset(seed=EVAL_SEED + k)
        done = False
        while not done:
            observation, _, terminated, truncated, _ = env.step(policy(observation))
            done = terminated or truncated
        reached += bool(terminated)
    return reached / episodes


def env_steps_per_second(steps: int = 5_000) -> float:
    env = GoToTargetEnv()
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def updates_per_second(config: DDPGConfig, spec, updates: int = 1_000) -> float:
    torch.set_num_threads(1)
    agent = DDPG(spec, config)
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(10_000, len(spec.observation_names), rng)
    for _ in range(5_000):
        buffer.add(rng.normal(size=2), rng.uniform(-1, 1, 2), rng.normal(), rng.normal(size=2), False)
    start = time.perf_counter()
    for _ in range(updates):
        agent.update(buffer.sample(config.batch_size))
    return updates / (time.perf_counter() - start)


class _Clock:
    """Training wall time with the evaluations taken out."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.paused = 0.0

    def elapsed(self) -> float:
        return time.perf_counter() - self.start - self.paused


def ours_time_to_target(max_steps: int, eval_every: int, seed: int) -> dict:
    task = default_task("follower")
    config = default_ddpg("follower")
    config.seed, config.total_steps = seed, max_steps
    # From scratch, as SB3 starts: the recipe's slower start and anchor serve its law prior, not used here.
    config.critic_warmup_updates, config.actor_lr, config.anchor_weight = 0, 1e-3, 0.0
    spec = actor_spec(task, config.actor_hidden)
    clock = _Clock()
    history: list[tuple[int, float, float]] = []
    state = {"next": eval_every, "steps": 0}

    def on_episode(row, agent) -> bool:
        if row.step < state["next"]:
            return False
        state["next"] += eval_every
        tick = time.perf_counter()
        actor = agent.numpy_actor()
        rate = success_rate(lambda o: actor(o).astype(np.float32))
        clock.paused += time.perf_counter() - tick
        history.append((row.step, round(clock.elapsed(), 1), rate))
        print(f"  ours  step {row.step:6d}  {clock.elapsed():6.1f} s  success {rate:.0%}", flush=True)
        return rate >= 0.95

    clock.start = time.perf_counter()
    train(benchmark_env(task), spec, config, progress=False, on_episode=on_episode)
    reached = next(((s, t) for s, t, r in history if r >= 0.95), None)
    return {
        "history": history,
        "steps_to_95": reached and reached[0],
        "seconds_to_95": reached and reached[1],
    }


def sb3_time_to_target(max_steps: int, eval_every: int, seed: int) -> dict:
    from stable_baselines3 import DDPG as SB3DDPG
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    task = default_task("follower")
    clock = _Clock()
    history: list[tuple[int, float, float]] = []

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every:
                return True
            tick = time.perf_counter()
            policy = self.model

            def act(observation):
                return policy.predict(observation, deterministic=True)[0]

            rate = success_rate(act)
            clock.paused += time.perf_counter() - tick
            history.append((self.num_timesteps, round(clock.elapsed(), 1), rate))
            print(
                f"  SB3   step {self.num_timesteps:6d}  {clock.elapsed():6.1f} s  success {rate:.0%}",
                flush=True,
            )
            return rate < 0.95

    model = SB3DDPG("MlpPolicy", benchmark_env(task), seed=seed, verbose=0, device="cpu")
    clock.start = time.perf_counter()
    model.learn(total_timesteps=max_steps, callback=Evaluate())
    reached = next(((s, t) for s, t, r in history if r >= 0.95), None)
    updates_per_s = history[-1][0] / history[-1][1] if history else None
    return {
        "history": history,
        "steps_to_95": reached and reached[0],
        "seconds_to_95": reached and reached[1],
        "train_steps_per_s": updates_per_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--max-steps", type=int, default=60_000, help="step budget of each learner")
    parser.add_argument("--sb3-max-steps", type=int, default=60_000)
    parser.add_argument("--eval-every", type=int, default=5_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-sb3", action="store_true")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "training.json")
    args = parser.parse_args()
    torch.set_num_threads(1)

    task = default_task("follower")
    config = default_ddpg("follower")
    spec = actor_spec(task, config.actor_hidden)
    results: dict = {"machine": f"{platform.machine()} {platform.processor()}", "torch": torch.__version__}
    results["env_steps_per_s"] = round(env_steps_per_second(), 1)
    results["updates_per_s"] = round(updates_per_second(config, spec), 1)
    results["ddpg_config"] = config.to_dict()
    print(f"env steps/s {results['env_steps_per_s']}, our updates/s {results['updates_per_s']}", flush=True)
    results["ours"] = ours_time_to_target(args.max_steps, args.eval_every, args.seed)
    if not args.skip_sb3:
        results["sb3"] = sb3_time_to_target(args.sb3_max_steps, args.eval_every, args.seed)
        ours, sb3 = results["ours"]["seconds_to_95"], results["sb3"]["seconds_to_95"]
        results["speedup"] = round(sb3 / ours, 2) if ours and sb3 else None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps({k: v for k, v in results.items() if k not in ("ddpg_config",)}, indent=2))


if __name__ == "__main__":
    main()
