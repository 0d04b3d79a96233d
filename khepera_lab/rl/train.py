"""Training the two policies of paper §3 and writing what a run produced.

* ``follower``: the position policy, on :class:`~khepera_lab.rl.envs.GoToTargetEnv` with IR inputs, the
  Braitenberg layer in the loop, obstacles and robot-sized bystanders, targets that sometimes move (a
  follower's slot moves with its leader). It also drives a non-cooperative leader.
* ``leader``: the cooperative leader, on :class:`~khepera_lab.rl.envs.CooperativeLeaderEnv` (inputs
  the follower's plus d_s; reward R_l with its d_s term), the followers driven by a trained follower.

The greedy policy is validated every ``validate_every`` steps on fixed seeded episodes and the best one
is kept (DDPG's last iterate is not always its best). A run writes to its folder: ``policy.safetensors``
(the actor, loadable by the lab's ``ddpg`` controller), ``config.json`` (task, DDPG config, command
line, timings, validations, a final evaluation), ``learning_curve.csv`` and ``learning_curve.png``, and
``command.txt``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import platform
from dataclasses import asdict
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from khepera_lab.controllers.ddpg import ActorSpec, NumpyActor, check_role, load_policy, save_actor_checkpoint
from khepera_lab.controllers.features import CLIP_SETTINGS, policy_bounds, with_d_s
from khepera_lab.model.assets import resolve_policy
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import Scenario
from khepera_lab.rl.config import DDPGConfig, Role, TaskConfig, default_ddpg, default_task
from khepera_lab.rl.envs import CooperativeLeaderEnv, GoToTargetEnv

__all__ = ["TaskConfig", "actor_spec", "default_ddpg", "default_task", "evaluate", "make_env", "run_training"]

TrainingEnv = GoToTargetEnv | CooperativeLeaderEnv


class TrainingObserver(Protocol):
    """Who watches a run from outside (the lab's training worker): told of each episode and validation."""

    def episode(self, row: Any) -> bool:
        """An episode ended (a learning-curve row); True ends the run now (it still writes its folder)."""
        ...

    def validated(self, step: int, actor: NumpyActor, result: dict[str, Any], kept: bool) -> None:
        """The greedy actor at ``step`` was validated (``result``: a validation row); ``kept``: it is
        the best so far, the one the folder will hold if nothing better comes."""
        ...


def policy_inputs(task: TaskConfig) -> tuple[str, ...]:
    """The names of the inputs of the policy a task trains (a leader's have d_s after e, d)."""
    names = tuple(task.features)
    return with_d_s(names) if task.role == "leader" else names


def actor_spec(task: TaskConfig, hidden: tuple[int, ...]) -> ActorSpec:
    """Input names, clipping and scaling (the features' clip settings of the task: ``d_clip``, ...),
    layer sizes and wheel limit of the policy a task trains."""
    names = policy_inputs(task)
    low, high = policy_bounds(names, {setting: getattr(task, setting) for setting in CLIP_SETTINGS})
    return ActorSpec(
        observation_names=names,
        observation_low=low,
        observation_high=high,
        observation_scale=high,
        hidden_sizes=tuple(hidden),
        wheel_limit=task.wheel_limit,
        extra={"role": task.role},
        output=task.action,
    )


def make_env(task: TaskConfig) -> TrainingEnv:
    """The Gymnasium environment a task trains on (its settings cut from the task by
    :func:`khepera_lab.rl.config.env_config`); a leader's followers are driven by ``task.follower_policy``."""
    return CooperativeLeaderEnv(config=task) if task.role == "leader" else GoToTargetEnv(task)


def evaluate(env: TrainingEnv, actor: NumpyActor, episodes: int, seed: int) -> dict[str, float]:
    """Run the deterministic actor for ``episodes`` seeded episodes: the share that arrives, the share
    within 2 cm at the end, mean return, mean IAE and mean avoidance conflict."""
    arrived, precise, returns, iae, conflict = [], [], [], [], []
    for k in range(episodes):
        observation, info = env.reset(seed=seed + k)
        total, errors, fought, reached, done = 0.0, 0.0, 0.0, False, False
        while not done:
            observation, reward, terminated, truncated, info = env.step(actor(observation).astype(np.float32))
            total += reward
            errors += info["d"] * env.control_period
            fought += info.get("conflict", 0.0)
            reached = reached or info["arrived"]
            done = terminated or truncated
        arrived.append(reached)
        precise.append(info["d"] < 0.02)
        returns.append(total)
        iae.append(errors)
        conflict.append(fought)
    return {
        "success_rate": float(np.mean(arrived)),
        "final_within_2cm": float(np.mean(precise)),
        "mean_return": float(np.mean(returns)),
        "mean_iae": float(np.mean(iae)),
        "mean_conflict": float(np.mean(conflict)),
    }


VALIDATION_SEED = 50_000
"""Seeds of the validation episodes (the final evaluation uses 10_000 and up: other episodes)."""
VALIDATION_LAYOUT_SEED = 777
"""Seed of the formation layouts a policy is validated on (the evaluation suite's is 2025)."""
VALIDATION_SECONDS = 90.0


class _Drive:
    """A controller object that runs a numpy actor on its named inputs (for validation runs)."""

    name = "candidate"

    def __init__(self, actor: NumpyActor, cooperative: NumpyActor | None = None) -> None:
        self.actor, self.cooperative_actor = actor, cooperative

    def wheel_speeds(self, observation: Any) -> tuple[float, float]:
        from khepera_lab.controllers.ddpg import input_values

        actor = self.actor
        if observation.cooperative and self.cooperative_actor is not None:
            actor = self.cooperative_actor
        action = actor(input_values(actor.observation_names, observation))
        return float(action[0]), float(action[1])

    def reset(self) -> None:
        pass


def validation_layout(index: int) -> Scenario:
    """Formation layout ``index`` of the validation seed, without the liveness fallback, the reversal
    hysteresis, the suite's slot tolerance and its giving way, and in the leader's frame: a policy is chosen on its own
    behaviour (and the recipe's validations are the ones its weights were kept by)."""
    from khepera_lab.experiments.layouts import SuiteConfig, generate_layout

    own = SuiteConfig(
        seed=VALIDATION_LAYOUT_SEED,
        fallback=False,
        reversal_hold=0.0,
        slot_tolerance=0.0,
        formation_frame="leader",
        pass_clearance=0.0,
    )
    return generate_layout(VALIDATION_LAYOUT_SEED, index, own)


def validate_in_formations(
    actor: NumpyActor, task: TaskConfig, layouts: int, follower: NumpyActor | None = None
) -> dict[str, float]:
    """The greedy policy on ``layouts`` formation layouts of the validation seed, as it is used: every
    robot driven by it (a follower policy, non-cooperative), or the leader by it and the followers by
    ``follower`` (a cooperative policy). Reports the mean total IAE (the leader's share weighted by
    ``task.validation_leader_weight``), arrivals, stalls and a score."""
    from khepera_lab.experiments.evaluation import count_stalls
    from khepera_lab.experiments.metrics import compute_metrics
    from khepera_lab.experiments.runs import with_overrides
    from khepera_lab.sim.simulation import Simulation

    cooperative = task.role == "leader"
    iae, arrived, stalls, d_s, collisions, flips, totals = [], [], [], [], [], [], []
    for index in range(layouts):
        layout = validation_layout(index)
        scenario = with_overrides(
            layout, cooperative=cooperative, duration=min(layout.duration, VALIDATION_SECONDS)
        )
        simulation = Simulation(scenario)
        for robot in range(len(scenario.robots)):
            driver = _Drive(actor) if not cooperative or robot == 0 else _Drive(follower or actor)
            if cooperative and robot == 0:
                driver = _Drive(follower or actor, actor)
            simulation.install_controller(robot, driver)
        frames = simulation.run()
        metrics = compute_metrics(frames)
        leader_iae = metrics.robots[0].iae
        iae.append(metrics.iae_total - (1.0 - task.validation_leader_weight) * leader_iae)
        totals.append(metrics.iae_total)
        arrived.append(metrics.leader_arrival_time is not None)
        stalls.append(len(count_stalls(frames)[0]))
        d_s.append(metrics.d_s_max)
        collisions.append(metrics.collisions)
        flips.append(max(r.wheel_flips_per_s for r in metrics.robots))
    mean_iae, arrivals, stalled = float(np.mean(iae)), float(np.mean(arrived)), float(np.mean(stalls))
    collided, chatter = float(np.mean(collisions)), float(np.mean(flips))
    return {
        "formation_total_iae": round(mean_iae, 3),
        "formation_arrivals": round(arrivals, 3),
        "formation_stalls": round(stalled, 3),
        "formation_d_s_max": round(float(np.mean(d_s)), 3),
        "formation_collisions": round(collided, 3),
        "formation_flips_per_s": round(chatter, 3),
        "score": round(validation_score(mean_iae, arrivals, stalled, collided, chatter), 3),
        "layout_total_iae": [round(float(v), 3) for v in totals],
    }


def villela_reference(task: TaskConfig, layouts: int) -> list[float]:
    """Villela's total IAE on each of the ``layouts`` validation layouts of a task, run as a validation
    runs them (same layouts, cooperation and duration): what a validation's ``layout_total_iae`` is
    compared with, so that "it beats Villela now" is a number (the lab's live training line)."""
    from khepera_lab.experiments.runs import run_scenario, with_overrides

    totals = []
    for index in range(layouts):
        layout = validation_layout(index)
        scenario = with_overrides(
            layout,
            cooperative=task.role == "leader",
            controller_set="villela",
            duration=min(layout.duration, VALIDATION_SECONDS),
        )
        totals.append(round(float(run_scenario(scenario).metrics.iae_total), 3))
    return totals


VALIDATION_NICE = 10
"""By default validation processes run this much below their parent's priority (``train`` on the
command line: the training's critical path first). The lab's lessons pass 0: their trainer already
runs below the lab, and its validations are what the class waits for."""


def _validate_checkpoint(path: str, task: TaskConfig) -> dict[str, float]:
    """A validation in a worker process: the actor read back from its snapshot (exactly the weights and
    input scaling it was saved with), validated as :func:`validate_in_formations` does."""
    actor = load_policy(path)
    follower = check_role(load_policy(task.follower_policy), cooperative=False) if task.role == "leader" else None
    return validate_in_formations(actor, task, task.validation_layouts, follower)


def _lower_priority(increment: int) -> None:
    import contextlib
    import os

    if increment > 0:
        with contextlib.suppress(OSError, AttributeError):
            os.nice(increment)


class Validations:
    """A run's validations in step order, and the best actor so far (a later one wins a tie).

    With ``workers`` = 0 each snapshot is validated when it is taken; with more, it is written to
    ``out/snapshots/step_N.safetensors`` and validated in a spawned process while training goes on, and
    the results are taken in the order they were asked for. A validation never feeds back into the
    training, so both ways give the same validations and keep the same actor."""

    def __init__(
        self,
        task: TaskConfig,
        out: Path,
        *,
        workers: int = 0,
        observer: TrainingObserver | None = None,
        nice: int = VALIDATION_NICE,
    ):
        self.task, self.out, self.workers, self.observer, self.nice = task, out, workers, observer, nice
        self.rows: list[dict[str, Any]] = []
        self.best: dict[str, Any] = {}
        self.submitted = 0
        self.last_step: int | None = None
        self._waiting: list[tuple[int, NumpyActor, Any]] = []
        self._pool: Any = None
        self._follower: NumpyActor | None = None

    def submit(self, step: int, actor: NumpyActor) -> None:
        self.submitted += 1
        self.last_step = step
        if self.workers <= 0:
            if self._follower is None and self.task.role == "leader":
                self._follower = check_role(load_policy(self.task.follower_policy), cooperative=False)
            result = validate_in_formations(actor, self.task, self.task.validation_layouts, self._follower)
            self._record(step, actor, result)
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        from khepera_lab.controllers.ddpg import save_actor_checkpoint

        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_lower_priority,
                initargs=(self.nice,),
            )
        folder = self.out / "snapshots"
        folder.mkdir(parents=True, exist_ok=True)
        path = save_actor_checkpoint(folder / f"step_{step:07d}.safetensors", actor.spec, actor.layers)
        self._waiting.append((step, actor, self._pool.submit(_validate_checkpoint, str(path), self.task)))

    def collect(self, wait: bool = False) -> None:
        """Record the validations that have finished, in order (all of them with ``wait``)."""
        while self._waiting and (wait or self._waiting[0][2].done()):
            step, actor, future = self._waiting.pop(0)
            self._record(step, actor, future.result())

    def _record(self, step: int, actor: NumpyActor, result: dict[str, Any]) -> None:
        self.rows.append({"step": step, **result})
        kept = not self.best or result["score"] >= self.best["score"]
        if kept:
            self.best.update(score=result["score"], step=step, layers=actor.layers)
        if self.observer is not None:
            self.observer.validated(step, actor, self.rows[-1], kept)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def validation_score(iae: float, arrivals: float, stalls: float, collisions: float, flips: float) -> float:
    """How a validation ranks a snapshot (higher is better): the mean total IAE, with a non-arrival
    costing 50, a stalled robot 20, a collision 20 and each wheel-sign flip per second beyond one
    (the busiest robot's, :data:`~khepera_lab.experiments.metrics.FLIP_SPEED`) 5: a snapshot that
    chatters or bumps is not kept for a lower IAE."""
    return -iae - 50.0 * (1.0 - arrivals) - 20.0 * stalls - 20.0 * collisions - 5.0 * max(0.0, flips - 1.0)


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


MACHINE_FIELDS = ("command_line", "wall_time_s", "env_steps_per_s_env_only", "updates_per_s", "machine")
"""Summary fields that depend on the machine or the folder a run wrote to: kept in ``config.json``, left
out of the weights' file, so that the same training gives the same ``policy.safetensors`` anywhere."""


def portable_summary(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary without :data:`MACHINE_FIELDS`, policy paths in the task replaced by the hash of
    the file they name (a shipped name stays a name)."""
    portable = {k: v for k, v in summary.items() if k not in MACHINE_FIELDS}
    task = dict(portable.get("task", {}))
    for key in ("follower_policy", "init_policy"):
        value = task.get(key)
        if isinstance(value, str) and ("/" in value or "\\" in value):
            try:
                digest = hashlib.sha256(resolve_policy(value).read_bytes()).hexdigest()[:16]
            except OSError:
                digest = "unreadable"
            task[key] = f"sha256:{digest}"
    portable["task"] = task
    return portable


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
    observer: TrainingObserver | None = None,
    validation_workers: int = 0,
    validation_nice: int = VALIDATION_NICE,
    stop_at_step: int | None = None,
) -> dict[str, Any]:
    """Train one policy and write its folder; returns the summary saved in ``config.json``.

    An ``observer`` (the lab's live training) is told of every episode and every validation, and may
    end the run early: what it is told, and when, depends only on the run, so it changes nothing of it.
    ``validation_workers`` > 0 validates in that many processes while training goes on (see
    :class:`Validations`, ``validation_nice`` below this process): the same validations and the
    same kept actor, sooner. ``stop_at_step`` ends the run at the first episode end at or past it, the
    point where an observer's stop at that episode would have ended it."""
    from khepera_lab.rl.ddpg import train

    task = task or default_task(role)
    config = ddpg or default_ddpg(role)
    config.seed = seed
    if steps is not None:
        config.total_steps = steps
        config.learning_starts = min(config.learning_starts, max(steps // 4, 1))
        config.critic_warmup_updates = min(config.critic_warmup_updates, steps // 4)
    # The warm starts' settings are checked before any work (a prior's fit takes seconds).
    if task.init_wait_gain > 0 and (role != "leader" or not (task.init_policy or task.init_law != "none")):
        raise ValueError(
            f"task.init_wait_gain {task.init_wait_gain}: only a leader started from init_policy or init_law waits"
        )
    if task.init_law != "none" and task.init_policy:
        raise ValueError(
            f"task.init_law {task.init_law!r}: a run starts from a law or from init_policy "
            f"{task.init_policy!r}, not both (set init_law=none)"
        )
    if task.init_wait_floor > 0 and (role != "leader" or task.init_law == "none"):
        raise ValueError(f"task.init_wait_floor {task.init_wait_floor}: only a leader started from init_law has it")
    if task.init_law != "none" and task.init_wait_form != "divide":
        raise ValueError(
            f"task.init_wait_form {task.init_wait_form!r}: shapes init_policy's prior; a leader started from "
            "init_law waits by eq. 6 itself"
        )
    env = make_env(task)
    spec = actor_spec(task, config.actor_hidden)
    initial = check_role(load_policy(task.init_policy), cooperative=False) if task.init_policy else None
    prior: dict[str, Any] = {}
    if (initial is not None and task.init_wait_gain > 0) or task.init_law != "none":
        import torch

        torch.set_num_threads(config.threads)  # the prior's fit as training: two runs at once share the cores
    if initial is not None and task.init_wait_gain > 0:
        from khepera_lab.rl.prior import fit_waiting_prior

        initial, prior = fit_waiting_prior(
            initial, spec, make_env(task), task.init_wait_gain, seed, form=task.init_wait_form
        )
    if task.init_law != "none":
        from khepera_lab.rl.prior import fit_law_prior

        initial, prior = fit_law_prior(
            spec, make_env(task), seed, KheperaIV().axle_length, task.init_wait_gain, task.init_wait_floor
        )
    validating = task.validate_every > 0 and task.validation_layouts > 0
    runs = Validations(task, out, workers=validation_workers, observer=observer, nice=validation_nice)

    def validate(row: Any, agent: Any) -> bool:
        if validating and row.step >= (runs.submitted + 1) * task.validate_every:
            runs.submit(row.step, agent.numpy_actor())
        runs.collect()
        stop = observer is not None and observer.episode(row)
        return stop or (stop_at_step is not None and row.step >= stop_at_step)

    try:
        if config.envs > 1:
            from khepera_lab.rl.ddpg import train_vector
            from khepera_lab.rl.vector import CooperativeLeaderVectorEnv, GoToTargetVectorEnv

            try:
                batched = (
                    GoToTargetVectorEnv(config.envs, task)
                    if role == "follower"
                    else CooperativeLeaderVectorEnv(config.envs, task)
                )
            except ValueError as error:
                raise ValueError(f"ddpg.envs {config.envs}: {error}") from None
            result = train_vector(batched, spec, config, progress=progress, initial_actor=initial, on_episode=validate)
        else:
            result = train(env, spec, config, progress=progress, initial_actor=initial, on_episode=validate)
        out.mkdir(parents=True, exist_ok=True)
        actor = result.agent.numpy_actor()
        if validating:
            if runs.last_step != result.steps:  # the last episode may have ended on the last step
                runs.submit(result.steps, actor)
            runs.collect(wait=True)
            actor = NumpyActor(spec, runs.best["layers"], "best validated actor")
    finally:
        runs.close()
    validations, best = runs.rows, runs.best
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
        "steps_done": result.steps,
        "kept_step": best.get("step", result.steps),
        "prior": prior,
        "validations": validations,
        "evaluation": evaluation,
        "machine": f"{platform.machine()} {platform.processor() or platform.system()}",
    }
    metadata = {"config": json.dumps(portable_summary(summary), sort_keys=True)}
    save_actor_checkpoint(out / "policy.safetensors", spec, actor.layers, metadata)
    (out / "config.json").write_text(json.dumps(summary, indent=2) + "\n")
    if command_line:
        (out / "command.txt").write_text(command_line + "\n")
    write_curve_csv(result.curve, out / "learning_curve.csv")
    write_curve_png(result.curve, out / "learning_curve.png", f"DDPG {role}, seed {seed}")
    return summary
