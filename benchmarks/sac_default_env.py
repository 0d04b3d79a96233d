"""Does the Gymnasium env train as constructed by default? Stable-Baselines3 SAC, default hyperparameters.

Issue 10's yardstick for "defaults that learn": ``SAC("MlpPolicy", GoToTargetEnv())`` with nothing
tuned, for ``--steps`` environment steps (default 20 000), evaluated every ``--eval-every`` steps on
100 seeded episodes (greedy actions, the env's own default settings, an episode counts when the robot
gets within the env's ``arrival_tolerance`` of the target). For comparison, in the same process, the
same run on the paper's exact reward (``GoToTargetEnv(reward="paper")``), which is what the default was
before: a learner stops short of the target on it.

Run: ``.venv/bin/pip install -e '.[bench]'`` then ``.venv/bin/python benchmarks/sac_default_env.py``.
Writes ``benchmarks/results/sac_default_env.json`` and prints the success rate at each evaluation.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from khepera_lab.rl.envs import GoToTargetEnv

EVAL_SEED = 70_000


def success_rate(model, reward: str, episodes: int) -> float:
    """Share of seeded episodes in which the greedy policy reaches the target."""
    env = GoToTargetEnv(reward=reward, terminate_on_arrival=True)
    reached = 0
    for k in range(episodes):
        observation, _ = env.reset(seed=EVAL_SEED + k)
        done = False
        while not done:
            action, _ = model.predict(observation, deterministic=True)
            observation, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        reached += bool(terminated)
    return reached / episodes


def run(reward: str, steps: int, eval_every: int, episodes: int, seed: int) -> dict:
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    curve: list[dict] = []
    clock = {"training": 0.0, "started": time.perf_counter()}

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every == 0:
                clock["training"] += time.perf_counter() - clock["started"]
                rate = success_rate(self.model, reward, episodes)
                curve.append({"steps": self.num_timesteps, "success": rate, "train_s": round(clock["training"], 1)})
                print(f"  reward={reward:6s} steps={self.num_timesteps:6d} success={rate:.0%}", flush=True)
                clock["started"] = time.perf_counter()
            return True

    env = GoToTargetEnv() if reward == "shaped" else GoToTargetEnv(reward="paper")
    model = SAC("MlpPolicy", env, seed=seed, verbose=0, device="cpu")
    model.learn(total_timesteps=steps, callback=Evaluate())
    best = max(curve, key=lambda row: row["success"]) if curve else None
    return {"reward": reward, "curve": curve, "final": curve[-1]["success"] if curve else None, "best": best}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-every", type=int, default=5_000)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-paper", action="store_true", help="only the default env")
    args = parser.parse_args()
    results = {
        "machine": platform.platform(),
        "steps": args.steps,
        "episodes": args.episodes,
        "default_env": run("shaped", args.steps, args.eval_every, args.episodes, args.seed),
    }
    if not args.skip_paper:
        results["paper_reward"] = run("paper", args.steps, args.eval_every, args.episodes, args.seed)
    out = Path(__file__).parent / "results" / "sac_default_env.json"
    out.write_text(json.dumps(results, indent=2) + "\n")
    default = results["default_env"]
    print(f"SAC (SB3 defaults) on GoToTargetEnv(): {default['final']:.0%} of targets after {args.steps} steps")
    if "paper_reward" in results:
        paper = results["paper_reward"]
        ratio = default["final"] / paper["final"] if paper["final"] else np.inf
        print(f"on the paper's exact reward: {paper['final']:.0%} (default / paper = {ratio:.1f}x)")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
