"""The ``train`` subcommand. Nothing heavy is imported until it runs (no torch for ``--help``)."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path
from typing import Any

from khepera_lab.model.validation import cli_float, cli_int, cli_path


def add_rl_parsers(sub: argparse._SubParsersAction) -> None:
    """Add ``train`` to the ``khepera-lab`` command line."""
    _add_train(sub)


# ------------------------------------------------------------------------------------------ train
def _add_train(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "train",
        help="train the DDPG follower or cooperative leader policy on the CPU",
        description="Train a DDPG policy (paper §3) and write DIR/policy.safetensors, config.json, "
        "learning_curve.csv, learning_curve.png and command.txt. 'follower' learns (e, d) -> (v_L, v_R) "
        "with reward R_f; 'leader' learns (e_l, d_l, d_s) -> (v_L, v_R) with reward R_l, its followers "
        "driven by a trained follower policy. Needs torch (pip install 'khepera-lab[train]').",
    )
    parser.add_argument(
        "role",
        choices=["follower", "leader"],
        help="follower: (e, d) from scratch; leader: the cooperative leader (e_l, d_l, d_s), started "
        "from the follower",
    )
    parser.add_argument(
        "--seed", type=cli_int("--seed", 0, 2**31 - 1), default=0, help="random seed (default: 0)"
    )
    parser.add_argument(
        "--steps",
        type=cli_int("--steps", 1, 10_000_000),
        help="environment steps (default: the shipped policy's)",
    )
    parser.add_argument("--out", type=cli_path("--out"), help="output folder (default: runs/train/ROLE)")
    parser.add_argument(
        "--follower",
        default="follower",
        help="leader only: the follower policy that drives the followers, a shipped name or a checkpoint "
        "path (default: the shipped follower)",
    )
    parser.add_argument(
        "--init",
        metavar="POLICY",
        help="start the actor from this trained policy, a shipped name or a checkpoint path, or 'none' "
        "(default: the shipped policy's recipe)",
    )
    parser.add_argument(
        "--obstacle-probability",
        type=cli_float("--obstacle-probability", 0.0, 1.0),
        help="followers only: share of training episodes with an obstacle on the way, the avoidance "
        "layer on (default: the shipped policy's)",
    )
    parser.add_argument(
        "--distance-weight",
        type=cli_float("--distance-weight", 0.0, 1000.0),
        help="weight w_d of the added reward term -w_d·d (default: the shipped policy's; 0 is the paper's "
        "reward exactly)",
    )
    parser.add_argument(
        "--reward",
        choices=["shaped", "paper"],
        help="shaped: the paper's reward plus the added terms (the default); paper: R_f (R_l) exactly, "
        "every added term 0 (--task settings given as well still apply)",
    )
    parser.add_argument(
        "--reward-weight",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set one of the paper's reward weights (follower_e, follower_vd, leader_e, leader_vd, "
        "leader_ds; SPEC §5); may be repeated",
    )
    parser.add_argument(
        "--eval-episodes",
        type=cli_int("--eval-episodes", 0, 10_000),
        default=100,
        help="seeded evaluation episodes after training (default: 100)",
    )
    parser.add_argument(
        "--task",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="set a TaskConfig field (e.g. conflict_weight=20, features=[e, d]); VALUE is read as YAML; "
        "may be repeated",
    )
    parser.add_argument(
        "--ddpg",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="set a DDPGConfig field (e.g. total_steps=20000, noise=gaussian, actor_hidden=[32, 32]); "
        "may be repeated",
    )
    parser.add_argument(
        "--validation-workers",
        type=cli_int("--validation-workers", 0, 16),
        default=0,
        help="validate each snapshot in this many processes (below this one's priority) while training "
        "goes on, the snapshots written to OUT/snapshots/; the same validations and the same kept actor "
        "as 0 (default: 0, in line)",
    )
    parser.add_argument(
        "--stop-at-step",
        type=cli_int("--stop-at-step", 1, 10_000_000),
        metavar="N",
        help="end the run at the first episode end at or past step N, as the lab's Stop does (a stopped "
        "lesson's command.txt has it, so that it trains the same weights)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(handler=_train)


ADDED_REWARD_TERMS = ("distance_weight", "heading_fade", "arrival_bonus", "conflict_weight", "d_s_weight")
"""The task's terms added to the paper's reward: ``--reward paper`` sets each to 0."""


def training_plan(args: argparse.Namespace) -> dict[str, Any]:
    """What ``train`` runs for parsed arguments: :func:`~khepera_lab.rl.train.run_training`'s keyword
    arguments, the command line included (normalised, so that running it again gives the same run).
    The lab's training worker parses its command with this parser and runs this plan, the CLI's path."""
    from khepera_lab.model.overrides import model_settings, parse_assignments
    from khepera_lab.model.scenario import RewardWeights
    from khepera_lab.rl.config import apply_overrides, default_ddpg, default_task

    out = args.out or Path("runs/train") / args.role
    task = default_task(args.role)
    if args.role == "leader":
        task.follower_policy = args.follower
    if args.init is not None:  # a start given replaces the recipe's law prior
        task.init_policy = None if args.init == "none" else args.init
        task.init_law = "none"
    if args.obstacle_probability is not None:
        task.obstacle_probability = args.obstacle_probability
        task.avoidance = task.avoidance or args.obstacle_probability > 0
    if args.distance_weight is not None:
        task.distance_weight = args.distance_weight
    if args.reward == "paper":
        for name in ADDED_REWARD_TERMS:
            setattr(task, name, 0.0)
    weights = parse_assignments(
        args.reward_weight, model_settings(RewardWeights, RewardWeights.model_fields), "--reward-weight"
    )
    task.rewards = {**task.rewards, **weights}
    ddpg = default_ddpg(args.role)
    task_settings = apply_overrides(task, args.task, "task")
    ddpg_settings = apply_overrides(ddpg, args.ddpg, "ddpg")
    given = {assignment.partition("=")[0].strip() for assignment in args.task}
    if args.role == "leader" and task.init_law == "none":
        if args.init is None and "init_policy" not in given:
            task.init_policy = args.follower  # without the law prior a leader starts from its follower
        if "init_wait_floor" not in given:
            task.init_wait_floor = 0.0  # the floor is the law prior's
    words = ["khepera-lab", "train", args.role, "--seed", str(args.seed)]
    if args.steps is not None:
        words += ["--steps", str(args.steps)]
    words += ["--out", str(out)]
    if args.role == "leader" and args.follower != "follower":
        words += ["--follower", args.follower]
    if args.init is not None:
        words += ["--init", args.init]
    if args.obstacle_probability is not None:
        words += ["--obstacle-probability", f"{args.obstacle_probability:g}"]
    if args.distance_weight is not None:
        words += ["--distance-weight", f"{args.distance_weight:g}"]
    if args.reward is not None:
        words += ["--reward", args.reward]
    for name, value in weights.items():
        words += ["--reward-weight", f"{name}={value!r}"]
    if args.eval_episodes != 100:
        words += ["--eval-episodes", str(args.eval_episodes)]
    if args.validation_workers:
        words += ["--validation-workers", str(args.validation_workers)]
    for setting in task_settings:
        words += ["--task", setting]
    for setting in ddpg_settings:
        words += ["--ddpg", setting]
    if args.stop_at_step is not None:
        words += ["--stop-at-step", str(args.stop_at_step)]
    return {
        "role": args.role,
        "out": out,
        "seed": args.seed,
        "steps": args.steps,
        "task": task,
        "ddpg": ddpg,
        "command_line": shlex.join(words),
        "progress": not args.no_progress,
        "eval_episodes": args.eval_episodes,
        "validation_workers": args.validation_workers,
        "stop_at_step": args.stop_at_step,
    }


def _train(args: argparse.Namespace) -> int:
    try:
        import torch  # noqa: F401
    except ImportError:
        raise ValueError("training needs torch: pip install 'khepera-lab[train]'") from None
    from khepera_lab.rl.train import run_training

    plan = training_plan(args)
    out = plan["out"]
    summary = run_training(**plan)
    evaluation = summary.get("evaluation") or {}
    print(
        f"trained {args.role} in {summary['wall_time_s']:.0f} s ({summary['episodes']} episodes, "
        f"{summary['updates_per_s']:.0f} updates/s)"
        + (
            f"; evaluation: {evaluation['success_rate']:.0%} reach the target, mean return "
            f"{evaluation['mean_return']:.1f}"
            if evaluation
            else ""
        )
    )
    print(f"wrote {out}/policy.safetensors, config.json, learning_curve.csv, learning_curve.png")
    return 0
