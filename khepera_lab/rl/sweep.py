"""Sweeps of training settings on Ray Tune: each trial trains a DDPG policy and evaluates it on the suite.

A sweep is a YAML file (:class:`SweepSpec`): which ``train`` fields to vary (``task.*`` and ``ddpg.*``
of :mod:`khepera_lab.rl.config`), over a grid or drawn at random (Ray Tune's grid search and random
search), for which seeds, with what step budget per trial, evaluated on which suite, ranked by which
figure. ``khepera-lab sweep SPEC --out DIR`` runs it on a local Ray or an existing cluster and writes

* ``DIR/trials/<key>/``: each trial's policy folder (the layout of ``assets/policies/``: checkpoint,
  ``config.json``, ``command.txt``, learning curve) and its ``result.json``;
* ``DIR/trials.jsonl``: one row per finished trial, appended as trials finish;
* ``DIR/results.csv``, ``DIR/ranked.md`` and ``DIR/sweep.png`` (the rank figure against each swept
  parameter), rewritten as trials finish;
* ``DIR/tune/``: Ray Tune's working state for the current run (never read back: Tune pickles it).

Trials are keyed by their settings and seed, and a trial whose ``result.json`` exists returns it at once,
so the same command resumes an interrupted sweep (Tune started afresh on the same seeded search) and
never trains a finished trial twice. An ``--out`` that is not empty and holds no ``sweep.yaml`` is refused.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from khepera_lab.controllers.sets import ControllerSet, ddpg_leader
from khepera_lab.model.scenario import DDPGControllerConfig, ScenarioError, format_validation_error, parse_document
from khepera_lab.model.validation import read_text_file

RANK_FIGURES = {
    "median_total_iae_ratio": "min",
    "median_total_iae": "min",
    "median_leader_iae": "min",
    "median_d_s_max": "min",
    "beats_baseline": "max",
    "success_rate": "max",
}
"""What a sweep can rank by (from the suite's summary of the candidate set), and which way is better."""
BASELINE = "villela"
CANDIDATE = "candidate"
POLICY_FILES = ("policy.safetensors", "config.json", "command.txt", "learning_curve.csv", "learning_curve.png")
SweepValue = float | int | bool | str | list[int]


class SweepInterrupted(KeyboardInterrupt):
    """The sweep was stopped (Ctrl+C) before every trial finished; what finished is saved."""


class RangeSpace(BaseModel):
    """A parameter drawn uniformly from [low, high] (on a log scale with ``log``), random search only."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    low: float
    high: float
    log: bool = False

    @model_validator(mode="after")
    def _ordered(self) -> RangeSpace:
        if not self.low < self.high:
            raise ValueError(f"low must be below high, got {self.low} and {self.high}")
        if self.log and self.low <= 0:
            raise ValueError(f"a log range must be positive, got low = {self.low}")
        return self


class SuiteSpec(BaseModel):
    """The evaluation every trial gets: the suite's layouts and seed, and the cooperation modes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    layouts: int = Field(10, ge=1, le=1000)
    seed: int = Field(2025, ge=0, le=2**63 - 1)
    modes: tuple[Literal["on", "off"], ...] = Field(("on",), min_length=1, max_length=2)

    @field_validator("modes", mode="before")
    @classmethod
    def _yaml_booleans(cls, modes: object) -> object:
        # YAML 1.1 reads a bare on/off as true/false.
        if isinstance(modes, list | tuple):
            return tuple({True: "on", False: "off"}.get(m, m) if isinstance(m, bool) else m for m in modes)
        return modes


MAX_TRIALS = 10_000
"""The most trials a sweep may have (configurations times seeds)."""


class SweepSpec(BaseModel):
    """One sweep, validated: every field named in errors."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    name: str = Field(min_length=1, max_length=60, pattern=r"^[A-Za-z0-9_.-]+$")
    role: Literal["follower", "leader"] = "follower"
    steps: int = Field(ge=10, le=10_000_000, description="training steps per trial")
    seeds: tuple[int, ...] = Field((0,), min_length=1, max_length=100)
    search: Literal["grid", "random"] = "grid"
    samples: int = Field(1, ge=1, le=10_000, description="random search: configurations drawn")
    search_seed: int = Field(0, ge=0, le=2**32 - 1, description="random search: the draws' seed")
    parameters: dict[str, list[SweepValue] | RangeSpace] = Field(min_length=1, max_length=20)
    fixed: dict[str, SweepValue] = Field(default_factory=dict, max_length=50)
    """Train fields set for every trial (e.g. a smaller ``task.validation_layouts``)."""
    evaluation: SuiteSpec = Field(default_factory=SuiteSpec)
    rank_by: Literal[tuple(RANK_FIGURES)] = "median_total_iae_ratio"  # type: ignore[valid-type]
    rank_mode: Literal["on", "off"] = "on"
    """The cooperation mode whose figure ranks the trials."""
    eval_episodes: int = Field(20, ge=0, le=10_000, description="go-to-target episodes of train's own check")
    cpus_per_trial: float = Field(1.0, ge=0.01, le=64)

    @field_validator("rank_mode", mode="before")
    @classmethod
    def _yaml_boolean(cls, mode: object) -> object:
        return {True: "on", False: "off"}.get(mode, mode) if isinstance(mode, bool) else mode

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, seeds: tuple[int, ...]) -> tuple[int, ...]:
        if any(not 0 <= s <= 2**63 - 1 for s in seeds) or len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds must be distinct and between 0 and 2**63-1, got {list(seeds)}")
        return seeds

    @model_validator(mode="after")
    def _parameters(self) -> SweepSpec:
        for name, space in self.parameters.items():
            if isinstance(space, list) and not 1 <= len(space) <= 100:
                raise ValueError(f"parameters.{name}: give 1 to 100 values, got {len(space)}")
            if isinstance(space, RangeSpace) and self.search == "grid":
                raise ValueError(f"parameters.{name}: a range needs search: random (a grid needs a list)")
        if self.rank_mode not in self.evaluation.modes:
            raise ValueError(f"rank_mode {self.rank_mode!r} is not among evaluation.modes {self.evaluation.modes}")
        overlap = set(self.parameters) & set(self.fixed)
        if overlap:
            raise ValueError(f"{sorted(overlap)} are both swept and fixed")
        # Every name and every listed value must be a settable train field of the right type.
        for name, space in self.parameters.items():
            for value in space if isinstance(space, list) else [space.low, space.high]:
                train_configs(self.role, {name: value})
        train_configs(self.role, dict(self.fixed))
        if self.trials > MAX_TRIALS:
            raise ValueError(f"the sweep has {self.trials} trials, more than the {MAX_TRIALS} a sweep may have")
        return self

    @property
    def trials(self) -> int:
        """How many trials the sweep has (every configuration with every seed)."""
        if self.search == "random":
            return self.samples * len(self.seeds)
        count = len(self.seeds)
        for space in self.parameters.values():
            count *= len(space)  # type: ignore[arg-type]
        return count


def load_sweep_spec(path: str | Path) -> SweepSpec:
    """A sweep spec from a YAML/JSON file; errors are one line, naming the file and the field."""
    path = Path(path)
    text = read_text_file(path, "sweep spec")
    data = parse_document(text, str(path), json_syntax=path.suffix.lower() == ".json")  # aliases, depth, digits
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: a sweep spec is a mapping (name, steps, parameters, ...)")
    try:
        return SweepSpec.model_validate(data)
    except ValidationError as error:
        raise ScenarioError(format_validation_error(str(path), error, "sweep spec")) from None


def _as_text(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return json.dumps(list(value))
    return str(value)


def train_configs(role: str, values: dict[str, object]) -> tuple[Any, Any, list[str]]:
    """The (task, ddpg) configs of ``role`` with ``values`` set (``task.X`` / ``ddpg.X``, each checked
    by the reader of ``train --task/--ddpg``, :mod:`khepera_lab.model.overrides`), and the assignments
    as ``train`` would print them. Unknown names and bad values raise ValueError naming them."""
    from khepera_lab.rl.config import default_ddpg, default_task, set_values

    task, ddpg = default_task(role), default_ddpg(role)  # type: ignore[arg-type]
    applied = []
    for name, value in values.items():
        section, _, field = name.partition(".")
        if section not in ("task", "ddpg") or not field:
            raise ValueError(f"parameter {name!r}: name it task.FIELD or ddpg.FIELD (a train setting)")
        set_values(task if section == "task" else ddpg, {field: value}, section)
        applied.append(f"{section}.{field}={_as_text(value)}")
    return task, ddpg, applied


def trial_key(params: dict[str, object], seed: int) -> str:
    """A short, stable name for a trial's settings and seed (its folder under ``DIR/trials``)."""
    text = json.dumps({"params": params, "seed": seed}, sort_keys=True, default=str)
    return f"seed{seed}-{hashlib.sha256(text.encode()).hexdigest()[:10]}"


def candidate_set(spec: SweepSpec, policy: Path) -> ControllerSet:
    """The controller set a trial's policy is evaluated in: a trained follower drives the followers (and
    the non-cooperative leader), beside the shipped cooperative leader; a trained leader is the
    cooperative leader, beside the shipped follower."""
    if spec.role == "follower":
        leader = ddpg_leader(policy=str(policy), cooperative_policy="leader")
        follower = DDPGControllerConfig(policy=str(policy), cooperative_policy=None)
    else:
        leader = ddpg_leader(cooperative_policy=str(policy))
        follower = DDPGControllerConfig(policy="follower", cooperative_policy=None)
    return ControllerSet(name=CANDIDATE, leader=leader, follower=follower)


# ------------------------------------------------------------------------------------------ a trial
def run_trial(spec: SweepSpec, params: dict[str, object], seed: int, out: Path) -> dict[str, Any]:
    """Train one policy with ``params`` and ``seed`` into ``out/trials/<key>``, evaluate it on the
    spec's suite against Villela, and return (and save as ``result.json``) its row. A trial already
    finished returns its saved row without training."""
    from khepera_lab.experiments.evaluation import run_suite, summarise
    from khepera_lab.experiments.layouts import SuiteConfig
    from khepera_lab.rl.train import run_training

    key = trial_key(params, seed)
    folder = out / "trials" / key
    saved = folder / "result.json"
    if saved.is_file():
        return json.loads(saved.read_text())
    start = time.perf_counter()
    task, ddpg, applied = train_configs(spec.role, {**spec.fixed, **params})
    command = f"khepera-lab sweep (trial {key}): train {spec.role} --seed {seed} --steps {spec.steps} " + " ".join(
        f"--set {a}" for a in applied
    )
    summary = run_training(
        spec.role,  # type: ignore[arg-type]
        folder,
        seed=seed,
        steps=spec.steps,
        task=task,
        ddpg=ddpg,
        command_line=command,
        progress=False,
        eval_episodes=spec.eval_episodes,
    )
    trained = time.perf_counter()
    suite = SuiteConfig(seed=spec.evaluation.seed, layouts=spec.evaluation.layouts)
    modes = [mode == "on" for mode in spec.evaluation.modes]
    runs = run_suite(suite, [BASELINE, candidate_set(spec, folder / "policy.safetensors")], modes)
    figures: dict[str, Any] = {}
    for s in summarise(runs, baseline=BASELINE):
        if s.controllers != CANDIDATE:
            continue
        mode = "on" if s.cooperative else "off"
        row = asdict(s)
        row["success_rate"] = s.arrivals / s.layouts
        figures[mode] = {k: row[k] for k in (*RANK_FIGURES, "arrivals", "collisions", "stalls")}
    result = {
        "key": key,
        "seed": seed,
        "params": params,
        "rank_by": spec.rank_by,
        "score": figures[spec.rank_mode][spec.rank_by],
        "evaluation": figures,
        "train_evaluation": summary.get("evaluation", {}),
        "kept_step": summary.get("kept_step"),
        "train_s": round(trained - start, 2),
        "evaluate_s": round(time.perf_counter() - trained, 2),
        "wall_time_s": round(time.perf_counter() - start, 2),
        "policy": str(folder / "policy.safetensors"),
        "learning_curve": str(folder / "learning_curve.csv"),
    }
    saved.write_text(json.dumps(result, indent=2, default=float) + "\n")
    return result


def _trial_trainable() -> type:
    """The Ray Tune trainable: one trial, reported once when it ends. A class trainable, so the trial runs
    in its actor's main thread (a function trainable runs it in a second thread beside Tune's)."""
    from ray import tune

    class SweepTrial(tune.Trainable):
        def setup(self, config: dict[str, Any]) -> None:
            self.spec = SweepSpec.model_validate(config["spec"])
            self.params, self.seed, self.out = dict(config["params"]), int(config["seed"]), Path(config["out"])

        def step(self) -> dict[str, Any]:
            result = run_trial(self.spec, self.params, self.seed, self.out)
            flat = {k: v for k, v in result.items() if k not in ("params", "evaluation", "train_evaluation")}
            return {**flat, "row": json.dumps(result, default=float), "done": True}

        # Tune saves a finished class trainable; the trial's state is its folder under DIR/trials.
        def save_checkpoint(self, checkpoint_dir: str) -> None:
            (Path(checkpoint_dir) / "trial.json").write_text(json.dumps({"key": trial_key(self.params, self.seed)}))

        def load_checkpoint(self, checkpoint: str | dict | None) -> None:
            return None

    return SweepTrial


# ----------------------------------------------------------------------------------------- the sweep
def param_space(spec: SweepSpec, out: Path) -> dict[str, Any]:
    """Ray Tune's search space for ``spec``: grid search, or random draws (choices and ranges)."""
    from ray import tune

    params: dict[str, Any] = {}
    for name, space in spec.parameters.items():
        if isinstance(space, RangeSpace):
            params[name] = tune.loguniform(space.low, space.high) if space.log else tune.uniform(space.low, space.high)
        elif spec.search == "grid":
            params[name] = tune.grid_search(list(space))
        else:
            params[name] = tune.choice(list(space))
    return {
        "spec": spec.model_dump(mode="json"),
        "out": str(out.resolve()),
        "seed": tune.grid_search(list(spec.seeds)),
        "params": params,
    }


def _streamed_keys(out: Path) -> set[str]:
    """The keys of the trials already in ``out/trials.jsonl`` (a resumed sweep does not list them twice)."""
    try:
        lines = (out / "trials.jsonl").read_text().splitlines()
    except OSError:
        return set()
    keys = set()
    for line in lines:
        try:
            keys.add(json.loads(line).get("key"))
        except (json.JSONDecodeError, AttributeError):
            continue
    return keys


def collect(out: Path) -> list[dict[str, Any]]:
    """Every finished trial's row under ``out/trials``, in key order."""
    rows = []
    for path in sorted((out / "trials").glob("*/result.json")):
        try:
            rows.append(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError):  # a trial interrupted while writing: it runs again
            continue
    return rows


def rank(spec: SweepSpec, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows best first by the spec's figure (trials without a figure last)."""
    sign = 1.0 if RANK_FIGURES[spec.rank_by] == "min" else -1.0

    def key(row: dict[str, Any]) -> tuple[bool, float]:
        score = row.get("score")
        missing = score is None or not math.isfinite(float(score))
        return missing, 0.0 if missing else sign * float(score)

    return sorted(rows, key=key)


def write_results(spec: SweepSpec, out: Path) -> dict[str, Path]:
    """``results.csv``, ``ranked.md`` and ``sweep.png`` from the trials finished so far."""
    from khepera_lab.experiments.tables import markdown_table

    rows = rank(spec, collect(out))
    names = list(spec.parameters)
    paths = {"csv": out / "results.csv", "table": out / "ranked.md"}
    header = ["rank", "key", "seed", *names, spec.rank_by, "arrivals", "collisions", "train_s", "evaluate_s",
              "wall_time_s", "learning_curve"]
    table_rows = []
    for place, row in enumerate(rows, start=1):
        figures = row["evaluation"].get(spec.rank_mode, {})
        table_rows.append([place, row["key"], row["seed"], *(row["params"].get(n) for n in names), row.get("score"),
                           figures.get("arrivals"), figures.get("collisions"), row["train_s"], row["evaluate_s"],
                           row["wall_time_s"], row["learning_curve"]])
    with paths["csv"].open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(table_rows)
    shown = [r[:-1] for r in table_rows]
    mode = "cooperative" if spec.rank_mode == "on" else "non-cooperative"
    paths["table"].write_text(
        f"# Sweep {spec.name}: {len(rows)} of {spec.trials} trials, ranked by {spec.rank_by} ({mode}, "
        f"{RANK_FIGURES[spec.rank_by]} is best; {spec.evaluation.layouts} layouts, seed {spec.evaluation.seed})\n\n"
        + markdown_table(header[:-1], shown)
        + "\n"
    )
    if rows:
        from khepera_lab.experiments.plotting import plot_sweep, save_figure

        paths["figure"] = save_figure(plot_sweep(rows, names, spec.rank_by), out / "sweep.png")
    return paths


def check_export_destination(destination: Path) -> None:
    """Refuse, before any trial runs, an ``--export-best`` that is a file or a folder with anything in it
    (its config.json, command.txt and curves would be overwritten when the sweep ends)."""
    if destination.exists() and (not destination.is_dir() or any(destination.iterdir())):
        kind = "folder that is not empty" if destination.is_dir() else "file"
        raise ValueError(f"--export-best: {destination} is a {kind}; give a new or empty folder")


def export_policy(spec: SweepSpec, out: Path, destination: Path) -> Path:
    """Copy the best trial's policy folder to ``destination`` (the layout of ``assets/policies/NAME``),
    with its sweep row as ``sweep_result.json``; refuses a destination that already holds a policy."""
    rows = rank(spec, collect(out))
    if not rows:
        raise ValueError(f"--export-best: no finished trial in {out}")
    best = rows[0]
    source = out / "trials" / best["key"]
    check_export_destination(destination)
    destination.mkdir(parents=True, exist_ok=True)
    for name in POLICY_FILES:
        if (source / name).is_file():
            shutil.copy2(source / name, destination / name)
    (destination / "sweep_result.json").write_text(json.dumps(best, indent=2, default=float) + "\n")
    return destination


def run_sweep(
    spec: SweepSpec,
    out: Path,
    *,
    address: str | None = None,
    workers: int | None = None,
    verbose: bool = False,
) -> list[dict[str, Any]]:
    """Run (or resume) ``spec`` into ``out`` on Ray Tune; returns the ranked rows."""
    from khepera_lab.experiments.distributed import start_ray

    saved_spec = out / "sweep.yaml"
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not saved_spec.is_file())):
        raise ValueError(f"{out} is not a sweep's folder (no sweep.yaml in it); use a new or empty --out")
    out.mkdir(parents=True, exist_ok=True)
    current = spec.model_dump(mode="json")
    if saved_spec.is_file():
        before = yaml.safe_load(saved_spec.read_text())
        if before != current:
            raise ValueError(f"{out} holds a different sweep ({before.get('name')!r}); use another --out")
    else:
        saved_spec.write_text(yaml.safe_dump(current, sort_keys=False))
    ray = start_ray(address, workers)
    cpus = float(ray.cluster_resources().get("CPU", 0.0))
    if spec.cpus_per_trial > cpus:  # Tune would wait for ever for a trial that cannot be placed
        raise ValueError(f"cpus_per_trial {spec.cpus_per_trial:g} is more than the {cpus:g} CPUs Ray has")
    from ray import tune
    from ray.tune.search.basic_variant import BasicVariantGenerator

    class Stream(tune.Callback):
        """Rewrites the tables each time a trial finishes, so results stream into ``out``."""

        def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            row = trial.last_result.get("row")
            if row and json.loads(row).get("key") not in _streamed_keys(out):
                with (out / "trials.jsonl").open("a") as handle:
                    handle.write(row + "\n")
            write_results(spec, out)

    storage = (out / "tune").resolve()
    trainable = tune.with_resources(_trial_trainable(), {"cpu": spec.cpus_per_trial})
    run_config = tune.RunConfig(
        name="tune",
        storage_path=str(storage.parent),
        callbacks=[Stream()],
        verbose=1 if verbose else 0,
        failure_config=tune.FailureConfig(max_failures=0),
    )
    # Resuming never reads Tune's own state back: it is pickled, and a pickle in a folder someone hands
    # you runs their code. A resumed sweep starts Tune afresh on the same trials (the search is seeded),
    # and every finished trial returns its result.json at once.
    if storage.is_dir():
        shutil.rmtree(storage)
    tuner = tune.Tuner(
        trainable,
        param_space=param_space(spec, out),
        tune_config=tune.TuneConfig(
            num_samples=spec.samples if spec.search == "random" else 1,
            search_alg=BasicVariantGenerator(random_state=spec.search_seed, max_concurrent=workers or 0),
        ),
        run_config=run_config,
    )
    results = tuner.fit()
    write_results(spec, out)
    failed = [str(error).strip().splitlines()[-1][:200] for error in results.errors]
    if failed:
        raise ValueError(f"{len(failed)} trial(s) failed (the others are in {out}): {failed[0]}")
    rows = rank(spec, collect(out))
    if len(rows) < spec.trials:
        raise SweepInterrupted(
            f"interrupted with {len(rows)} of {spec.trials} trials finished; the same command resumes it"
        )
    return rows
