"""03 · Train an off-the-shelf learner: Stable-Baselines3 SAC on ``KheperaGoToTarget-v4``.

``import khepera_lab.rl`` registers the lab's Gymnasium ids, so any Gymnasium-based library can make the
environment by name: one Khepera IV that must drive to a random target point by setting its forward
speed and turn as shares of the wheel limit (observation: heading error e and distance d; v4 rewards
the distance gained each step, charges a quarter of a full-speed step for every step and a control
cost on the wheels, and ends an episode when the robot is within 5 cm). This
trains SAC with its default settings for a number of environment steps, then drives a few fresh
episodes with the learnt policy and prints how close each got.
Expect nothing useful from a few hundred steps; what 20,000 steps give, over five seeds, is in
``benchmarks/results/sb3_defaults.json`` (``benchmarks/sb3_defaults.py``; about 15 minutes a seed on one
CPU core).

Needs Stable-Baselines3 (``pip install "stable-baselines3>=2.3"``, in the ``dev`` and ``bench`` extras).
Run it from the repository root::

    python examples/03_sb3_go_to_target.py          # 20,000 training steps (about 15 minutes)
    python examples/03_sb3_go_to_target.py 500      # a quick smoke run
"""

from __future__ import annotations

import sys

import gymnasium
import torch
from stable_baselines3 import SAC

import khepera_lab.rl  # noqa: F401  (registers the KheperaGoToTarget and KheperaCooperativeLeader ids)


def main(steps: int = 20_000, episodes: int = 3, seed: int = 0) -> None:
    """Train SAC for ``steps`` environment steps, then print the final distance of ``episodes`` runs."""
    torch.set_num_threads(1)  # networks this small train faster on one thread than on several
    env = gymnasium.make("KheperaGoToTarget-v4")
    model = SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    model.learn(total_timesteps=steps)
    print(f"trained SAC for {steps} steps")

    for episode in range(episodes):
        observation, info = env.reset(seed=10_000 + episode)  # targets the agent did not train on
        start, done = info["d"], False
        while not done:  # an episode ends on arrival, or is truncated after 400 steps (20 s)
            action, _ = model.predict(observation, deterministic=True)
            observation, _reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        verdict = "arrived" if info["arrived"] else "did not arrive"
        print(f"episode {episode}: target {start:.2f} m away, ended {info['d']:.3f} m from it ({verdict})")
    env.close()


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 20_000)
