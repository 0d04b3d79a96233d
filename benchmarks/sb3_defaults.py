"""Defaults that learn, over seeds: Stable-Baselines3 SAC and TD3, default hyperparameters, five seeds.

The yardstick of issue 18: ``gymnasium.make("KheperaGoToTarget-v4")`` exactly as a user makes it (its
registered time limit, no wrapper of ours), ``SAC("MlpPolicy", env, seed=s)`` / ``TD3(...)`` with nothing
tuned, ``--steps`` environment steps (default 20 000). Each (algorithm, seed) is then evaluated greedily
on ``--episodes`` seeded targets (default 50; the same targets for every run, drawn by a separate env
made the same way): an episode counts when it ends *terminated*, i.e. the robot came within the env's
5 cm ``arrival_tolerance`` before the time limit. Reported per seed, and over seeds as the mean with a
95 % percentile bootstrap interval (:func:`khepera_lab.experiments.seeds.bootstrap_mean`) and rliable's
interquartile mean when rliable is installed. A learning result is that distribution, not one run.

``--env KheperaGoToTarget-v3`` (or ``-v2``, ``-v1``, ``-v0``) measures a previous id the same way, for the before/after
(on v0 an episode counts when it *ends* within 5 cm, since v0 does not terminate on arrival).

Run: ``.venv/bin/pip install -e '.[bench]'`` then ``.venv/bin/python benchmarks/sb3_defaults.py``
(``--workers`` processes at a time, default 2). Writes ``benchmarks/results/sb3_defaults.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

EVAL_SEED = 70_000
ALGORITHMS = ("SAC", "TD3")


def success_rate(model, env_id: str, episodes: int) -> tuple[float, float]:
    """(share of the seeded targets reached, median final distance in m), greedy actions."""
    import gymnasium

    import khepera_lab.rl  # noqa: F401  (registers the ids)

    env = gymnasium.make(env_id)
    reached, finals = 0, []
    for k in range(episodes):
        observation, info = env.reset(seed=EVAL_SEED + k)
        terminated = truncated = False
        while not (terminated or truncated):
            action, _ = model.predict(observation, deterministic=True)
            observation, _, terminated, truncated, info = env.step(action)
        finals.append(float(info["d"]))
        reached += bool(terminated) or float(info["d"]) < 0.05
    env.close()
    return reached / episodes, float(np.median(finals))


def train_one(algorithm: str, seed: int, env_id: str, steps: int, episodes: int) -> dict:
    """Train one default-hyperparameter model and evaluate it; runs in its own process."""
    import gymnasium
    import stable_baselines3
    import torch

    import khepera_lab.rl  # noqa: F401

    torch.set_num_threads(1)
    env = gymnasium.make(env_id)
    started = time.perf_counter()
    model = getattr(stable_baselines3, algorithm)("MlpPolicy", env, seed=seed, verbose=0, device="cpu")
    model.learn(total_timesteps=steps)
    train_s = time.perf_counter() - started
    success, final_d = success_rate(model, env_id, episodes)
    print(f"  {algorithm} seed {seed}: {success:.0%} of {episodes} targets (median final d {final_d * 100:.1f} cm, "
          f"{train_s:.0f} s)", flush=True)
    return {"algorithm": algorithm, "seed": seed, "success": success, "median_final_d": final_d,
            "train_s": round(train_s, 1)}


def summarise(rows: list[dict]) -> dict:
    """Per algorithm: each seed's success, the mean with its 95 % bootstrap interval, the IQM."""
    from khepera_lab.experiments.seeds import bootstrap_mean, interquartile_mean

    summary = {}
    for algorithm in sorted({row["algorithm"] for row in rows}):
        mine = sorted((row for row in rows if row["algorithm"] == algorithm), key=lambda row: row["seed"])
        values = [row["success"] for row in mine]
        mean, low, high = bootstrap_mean(values)
        summary[algorithm] = {
            "per_seed": {str(row["seed"]): row["success"] for row in mine},
            "mean": mean, "ci95": [low, high], "iqm": interquartile_mean(values),
        }
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="KheperaGoToTarget-v4")
    parser.add_argument("--algorithms", default=",".join(ALGORITHMS))
    parser.add_argument("--seeds", type=int, default=5, help="how many seeds (default 5)")
    parser.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0)")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "sb3_defaults.json")
    args = parser.parse_args()
    algorithms = [name.strip().upper() for name in args.algorithms.split(",") if name.strip()]
    for name in algorithms:
        if name not in ALGORITHMS:
            parser.error(f"--algorithms: unknown algorithm {name!r} (known: {', '.join(ALGORITHMS)})")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    jobs = [(name, seed) for seed in seeds for name in algorithms]
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        futures = [pool.submit(train_one, name, seed, args.env, args.steps, args.episodes) for name, seed in jobs]
        rows = [future.result() for future in futures]
    summary = summarise(rows)
    for name, figures in summary.items():
        low, high = figures["ci95"]
        print(f"{name}: mean {figures['mean']:.0%} [{low:.0%}, {high:.0%}] over {args.seeds} seeds; "
              f"per seed {figures['per_seed']}")
    previous = json.loads(args.out.read_text()) if args.out.exists() else {}
    previous[args.env] = {"machine": platform.platform(), "steps": args.steps, "episodes": args.episodes,
                          "runs": rows, "summary": summary}
    args.out.write_text(json.dumps(previous, indent=2) + "\n")


if __name__ == "__main__":
    main()
