"""Training the two policies of paper §3 and writing what a run produced.

* ``follower``: :class:`~khepera_lab.rl.envs.GoToTargetEnv` (inputs e, d; reward R_f), with targets that
  sometimes move, since a follower's slot moves with its leader. This policy also drives a
  non-cooperative leader.
* ``leader``: :class:`~khepera_lab.rl.envs.CooperativeLeaderEnv` (inputs e_l, d_l, d_s; reward R_l with
  the d_s term), the followers driven by a trained follower policy.

A run writes to its folder: ``policy.safetensors`` (the actor, loadable by the lab's ``ddpg``
controller), ``config.json`` (task, DDPG config, reward weights, environment settings, command line,
timings), ``learning_curve.csv`` and ``learning_curve.png``, and ``command.txt``.
"""

from __future__ import annotations

import csv
import json
import math
import platform
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from khepera_lab.controllers.ddpg import (
    COOPERATIVE_INPUTS,
    POSITION_INPUTS,
    ActorSpec,
    NumpyActor,
    load_policy,
    save_actor_checkpoint,
)
from khepera_lab.rl.config import DDPGConfig, Role, TaskConfig, default_ddpg, default_task
from khepera_lab.rl.envs import CooperativeLeaderEnv, GoToTargetEnv
from khepera_lab.robot import KheperaIV
from khepera_lab.scenario import Arena, RewardWeights

__all__ = ["TaskConfig", "actor_spec", "default_ddpg", "default_task", "evaluate", "make_env", "run_training"]

def actor_spec(task: TaskConfig, hidden: tuple[int, ...]) -> ActorSpec:
    """Input names, clipping and scaling, layer sizes and wheel limit of the policy a task trains."""
    if task.role != "leader":
        names, high = POSITION_INPUTS, (math.pi, task.d_clip)
    else:
        names, high = COOPERATIVE_INPUTS, (math.pi, task.d_clip, task.d_clip)
    return ActorSpec(
        observation_names=names,
        observation_low=(-math.pi,) + (0.0,) * (len(names) - 1),
        observation_high=high,
        observation_scale=high,
        hidden_sizes=tuple(hidden),
        wheel_limit=task.wheel_limit,
        extra={"role": task.role},
    )


def make_env(task: TaskConfig) -> GoToTargetEnv | CooperativeLeaderEnv:
    """The Gymnasium environment a task trains on."""
    robot = KheperaIV(max_wheel_speed=task.wheel_limit)
    weights = RewardWeights(**task.rewards)
    if task.role != "leader":
        return GoToTargetEnv(
            arena=Arena(width=task.arena[0], height=task.arena[1]),
            margin=task.margin,
            target_speed=task.target_speed,
            moving_probability=task.moving_target_fraction,
            robot=robot,
            rewards=weights,
            max_episode_steps=task.episode_steps,
            target_distance=task.target_distance,
            distance_weight=task.distance_weight,
            obstacle_probability=task.obstacle_probability,
            avoidance=task.avoidance,
        )
    follower = load_policy(task.follower_policy, POSITION_INPUTS)
    return CooperativeLeaderEnv(
        lambda observation: follower(observation).astype(np.float32),
        robot=robot,
        rewards=weights,
        max_episode_steps=task.episode_steps,
        target_distance=task.target_distance,
        distance_weight=task.distance_weight,
        follower_offset=task.follower_offset,
        avoidance=task.avoidance,
    )


def evaluate(
    env: GoToTargetEnv | CooperativeLeaderEnv, actor: NumpyActor, episodes: int, seed: int
) -> dict[str, float]:
    """Run the deterministic actor for ``episodes`` seeded episodes: success rate, mean return, mean IAE."""
    arrived, returns, iae = [], [], []
    for k in range(episodes):
        observation, info = env.reset(seed=seed + k)
        total, errors, reached, done = 0.0, 0.0, False, False
        while not done:
            observation, reward, terminated, truncated, info = env.step(actor(observation).astype(np.float32))
            total += reward
            errors += info["d"] * env.control_period
            reached = reached or info["arrived"]
            done = terminated or truncated
        arrived.append(reached)
        returns.append(total)
        iae.append(errors)
    return {
        "success_rate": float(np.mean(arrived)),
        "mean_return": float(np.mean(returns)),
        "mean_iae": float(np.mean(iae)),
    }


def write_curve_csv(curve: list, path: Path) -> Path:
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["step", "episode", "return", "length", "final_d", "arrived", "wall_time_s"])
        for row in curve:
            writer.writerow(
                [
                    row.step,
                    row.episode,
                    f"{row.episode_return:.4f}",
                    row.length,
                    f"{row.final_d:.5f}",
                    int(row.arrived),
                    f"{row.wall_time:.2f}",
                ]
            )
    return path


def write_curve_png(curve: list, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r.step for r in curve])
    returns = np.array([r.episode_return for r in curve])
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    ax.plot(steps, returns, ".", alpha=0.35, label="episode return")
    if len(returns) >= 5:
        window = max(5, len(returns) // 20)
        smooth = np.convolve(returns, np.ones(window) / window, mode="valid")
        ax.plot(steps[window - 1 :], smooth, "-", lw=2, label=f"mean of {window}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return (training reward, undiscounted)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def run_training(
    role: Role,
    out: Path,
    *,
    seed: int = 0,
    steps: int | None = None,
    task: TaskConfig | None = None,
    ddpg: DDPGConfig | None = None,
    command_line: str = "",
    progress: bool = True,
    eval_episodes: int = 100,
) -> dict[str, Any]:
    """Train one policy and write its folder; returns the summary saved in ``config.json``."""
    from khepera_lab.rl.ddpg import train

    task = task or default_task(role)
    config = ddpg or default_ddpg(role)
    config.seed = seed
    if steps is not None:
        config.total_steps = steps
        config.learning_starts = min(config.learning_starts, max(steps // 4, 1))
    env = make_env(task)
    spec = actor_spec(task, config.actor_hidden)
    initial = load_policy(task.init_policy, POSITION_INPUTS) if task.init_policy else None
    result = train(env, spec, config, progress=progress, initial_actor=initial)
    out.mkdir(parents=True, exist_ok=True)
    actor = result.agent.numpy_actor()
    evaluation = evaluate(make_env(task), actor, eval_episodes, seed=10_000) if eval_episodes > 0 else {}
    summary = {
        "role": role,
        "command_line": command_line,
        "task": asdict(task),
        "ddpg": config.to_dict(),
        "observation_names": list(spec.observation_names),
        "wall_time_s": round(result.wall_time, 2),
        "episodes": len(result.curve),
        "env_steps_per_s_env_only": round(result.env_steps_per_second, 1),
        "updates_per_s": round(result.updates_per_second, 1),
        "evaluation": evaluation,
        "machine": f"{platform.machine()} {platform.processor() or platform.system()}",
    }
    metadata = {"config": json.dumps(summary, sort_keys=True)}
    save_actor_checkpoint(out / "policy.safetensors", spec, actor.layers, metadata)
    (out / "config.json").write_text(json.dumps(summary, indent=2) + "\n")
    if command_line:
        (out / "command.txt").write_text(command_line + "\n")
    write_curve_csv(result.curve, out / "learning_curve.csv")
    write_curve_png(result.curve, out / "learning_curve.png", f"DDPG {role}, seed {seed}")
    return summary
