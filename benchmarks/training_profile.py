"""Where a training step's time goes: the shipped follower's recipe against the lab's lesson recipe.

One process, one core (torch with 1 thread), in turn for each recipe: an environment step (random
actions), a greedy action (the actor's forward pass), a replay-buffer sample of one batch, a gradient
update (critic, and the actor every second update, with the target networks' soft update), and one
validation (the 4 formation layouts a snapshot is judged on). The lesson differs by its inputs (no IR),
no CAPS terms and ``fast_updates``; its validations run in another process while it trains
(``--validation-workers 1``), so they leave its critical path.

Run: ``.venv/bin/python benchmarks/training_profile.py``; writes ``benchmarks/results/training_profile.json``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from khepera_lab.cli.command import build_parser
from khepera_lab.cli.train import training_plan
from khepera_lab.rl.ddpg import DDPG, ReplayBuffer
from khepera_lab.rl.live import LessonSettings, lesson_command
from khepera_lab.rl.train import actor_spec, make_env, validate_in_formations


def per_call_ms(call, repeats: int) -> float:
    for _ in range(min(50, repeats)):
        call()
    start = time.perf_counter()
    for _ in range(repeats):
        call()
    return 1e3 * (time.perf_counter() - start) / repeats


def profile(task, config, repeats: int = 400) -> dict:
    torch.set_num_threads(1)
    spec = actor_spec(task, config.actor_hidden)
    env = make_env(task)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    state = {"observation": env.reset(seed=0)[0]}

    def env_step() -> None:
        observation, _, terminated, truncated, _ = env.step(rng.uniform(-0.1, 0.1, 2).astype(np.float32))
        state["observation"] = env.reset()[0] if terminated or truncated else observation

    agent = DDPG(spec, config)
    buffer = ReplayBuffer(20_000, len(spec.observation_names), rng)
    for _ in range(5_000):
        env_step()
        observation = np.asarray(state["observation"], dtype=np.float32)
        buffer.add(observation, rng.uniform(-1, 1, 2), -1.0, observation, False)
    figures = {
        "env_step_ms": per_call_ms(env_step, repeats * 5),
        "act_ms": per_call_ms(lambda: agent.act(state["observation"]), repeats * 5),
        "sample_ms": per_call_ms(lambda: buffer.sample(config.batch_size), repeats * 5),
        "update_ms": per_call_ms(lambda: agent.update(buffer.sample(config.batch_size)), repeats),
    }
    start = time.perf_counter()
    validate_in_formations(agent.numpy_actor(), task, task.validation_layouts)
    figures["validation_s"] = time.perf_counter() - start
    figures["step_ms"] = figures["env_step_ms"] + figures["act_ms"] + config.updates_per_step * figures["update_ms"]
    return {key: round(value, 4) for key, value in figures.items()}


def main() -> None:
    parser = build_parser()
    shipped = training_plan(parser.parse_args(["train", "follower", "--eval-episodes", "0"]))
    lesson = training_plan(parser.parse_args(lesson_command(LessonSettings(), Path("/tmp/unused"))[1:]))
    results = {}
    for name, plan in (("shipped", shipped), ("lesson", lesson)):
        results[name] = profile(plan["task"], plan["ddpg"])
    results["update_ratio"] = round(results["lesson"]["update_ms"] / results["shipped"]["update_ms"], 3)
    results["machine"] = f"{os.cpu_count()} cores"
    out = Path(__file__).parent / "results" / "training_profile.json"
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
