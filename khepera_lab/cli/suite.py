"""The ``evaluate`` and ``sweep`` subcommands: the layout suite, robustness, and Ray Tune sweeps."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from khepera_lab.cli.options import SEED, CliError, fault_arguments, faults_from, policy_controllers
from khepera_lab.experiments.layouts import FORMATION_FRAME, PASS_CLEARANCE, REVERSAL_HOLD, SLOT_TOLERANCE
from khepera_lab.model.validation import cli_float, cli_int, cli_path


def add_evaluate(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "evaluate",
        help="run the evaluation suite: random formation layouts under controller sets and modes",
        description="Run a seeded family of random formation layouts (2-4 followers, wedge/line/column, "
        "0-4 obstacles, some across the followers' lanes, slots near walls) under each controller set and "
        "cooperation mode, and write DIR/runs.csv (one row per layout, set and mode), DIR/summary.json, "
        "DIR/summary.md and DIR/evaluation.png. The same seed gives the same table.",
    )
    parser.add_argument(
        "--layouts", type=cli_int("--layouts", 1, 10_000), default=50, help="how many layouts (default: 50)"
    )
    parser.add_argument("--seed", type=SEED, default=2025, help="the suite's seed (default: 2025)")
    parser.add_argument(
        "--sets", default="villela,ddpg", help="comma-separated controller sets (default: villela,ddpg)"
    )
    parser.add_argument(
        "--ddpg",
        metavar="POLICY",
        help="the ddpg set runs this trained policy (a folder 'train' or the lab's Download wrote, or a "
        ".safetensors checkpoint) instead of the shipped pair; added to --sets if it has no ddpg",
    )
    parser.add_argument(
        "--set-file",
        action="append",
        default=[],
        metavar="FILE",
        help="a YAML file with your own controller set (name, leader, follower); may be repeated",
    )
    parser.add_argument(
        "--modes", choices=["on", "off", "both"], default="both", help="cooperation modes (default: both)"
    )
    parser.add_argument(
        "--seeds",
        nargs="+",
        type=cli_path("--seeds"),
        metavar="FOLDER",
        help="instead of --sets: one trained seed per folder (follower/ and leader/ policy folders, as "
        "benchmarks/seeds.py writes them), each run against --sets' first set (default villela); reports "
        "each seed and the mean over seeds with a 95%% bootstrap interval, and names the median seed",
    )
    parser.add_argument(
        "--out",
        type=cli_path("--out"),
        default=Path("runs/evaluate"),
        help="output folder (default: runs/evaluate)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    fault_arguments(parser, robots=False)
    _ray_options(parser, what="layouts")
    suite_arguments(parser)
    parser.add_argument(
        "--robustness",
        action="store_true",
        help="instead: sweep packet loss (0, 0.1, 0.3, 0.5, 0.8) and IR noise (off, the Webots table, the "
        "table plus 10%% dropout), cooperative, and write DIR/robustness.csv, .json, .md and .png",
    )
    parser.set_defaults(handler=_evaluate)


def _bounded_option(
    parser: argparse.ArgumentParser, flag: str, bounds: tuple[float, float], default: float, metavar: str, text: str
) -> None:
    """A number option of the suite, refused in one line outside ``bounds`` (inclusive)."""
    parser.add_argument(flag, type=cli_float(flag, *bounds), default=default, metavar=metavar, help=text)


def suite_arguments(parser: argparse.ArgumentParser) -> None:
    """The suite's settings as options (``evaluate`` and ``benchmarks/seeds.py``): the liveness fallback,
    the reversal hysteresis, the slot tolerance, the formation's frame and its giving way; :func:`suite_settings` reads
    them back."""
    parser.add_argument(
        "--no-fallback",
        action="store_true",
        help="run the layouts without the liveness fallback (a stuck robot is not handed to Villela's "
        "law; the controllers alone, as the recipe's validations judge them)",
    )
    parser.add_argument(
        "--no-pass-by",
        action="store_true",
        help="the fallback without its pass-by (its law pivots a robot at an obstacle as the layer makes it; "
        "see FallbackConfig.pass_by)",
    )
    parser.add_argument(
        "--no-drift",
        action="store_true",
        help="the fallback without its drift test (a robot that drives away from its target is left to its "
        "controller; see FallbackConfig.drift)",
    )
    _bounded_option(
        parser, "--reversal-hold", (0.0, 5.0), REVERSAL_HOLD, "S",
        f"the wheel-reversal hysteresis of every layout, seconds (default: {REVERSAL_HOLD}; 0: off, the "
        "controllers' own commands; see SmoothingConfig)",
    )
    _bounded_option(
        parser, "--slot-tolerance", (0.0, 1.0), SLOT_TOLERANCE, "M",
        f"every layout's formation.slot_tolerance, metres (default: {SLOT_TOLERANCE}, the distance the "
        "suite counts as arrived; 0: the leader is told eq. 7's d_s exactly)",
    )
    parser.add_argument(
        "--formation-frame",
        choices=("route", "leader"),
        default=FORMATION_FRAME,
        help=f"every layout's formation.frame (default: {FORMATION_FRAME}, the slots face the route to the "
        "goal; leader: the paper's, they turn with the leader)",
    )
    _bounded_option(
        parser, "--pass-clearance", (0.0, 0.35), PASS_CLEARANCE, "M",
        f"every layout's formation.pass_clearance, metres (default: {PASS_CLEARANCE}: a follower whose "
        "leader is in the way to its slot goes round the leader's back; 0: straight at its slot)",
    )


def suite_settings(args: argparse.Namespace) -> dict:
    """The :class:`~khepera_lab.experiments.layouts.SuiteConfig` fields :func:`suite_arguments` set."""
    return {
        "fallback": not args.no_fallback,
        "pass_by": not args.no_pass_by,
        "drift": not args.no_drift,
        "reversal_hold": args.reversal_hold,
        "slot_tolerance": args.slot_tolerance,
        "formation_frame": args.formation_frame,
        "pass_clearance": args.pass_clearance,
    }


def _evaluate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from khepera_lab.controllers.sets import CONTROLLER_SETS, load_controller_set
    from khepera_lab.experiments.evaluation import (
        SUMMARY_HEADER,
        SuiteConfig,
        layout_jobs,
        run_suite,
        summarise,
        summary_rows,
        write_evaluation,
    )
    from khepera_lab.experiments.tables import markdown_table

    if not 1 <= args.layouts <= 10_000:
        raise CliError(f"--layouts must be between 1 and 10000, got {args.layouts}")
    sets: list = [s.strip() for s in args.sets.split(",") if s.strip()]
    unknown = [s for s in sets if s not in CONTROLLER_SETS]
    if unknown:
        raise CliError(f"unknown controller set(s) {unknown} (known: {', '.join(CONTROLLER_SETS)})")
    if args.ddpg is not None:
        trained = policy_controllers(args.ddpg)
        sets = [trained if s == "ddpg" else s for s in sets] if "ddpg" in sets else [*sets, trained]
    sets += [load_controller_set(path) for path in args.set_file]
    if not sets:
        raise CliError("--sets and --set-file name no controller set")
    names = [s if isinstance(s, str) else s.name for s in sets]
    if len(set(names)) != len(names):
        raise CliError(f"controller set names must be unique, got {names}")
    if args.out.exists() and not args.out.is_dir():
        raise CliError(f"--out {args.out} is a file, not a folder")
    if args.robustness:
        ignored = [name for name, given in (("--fault", args.fault), ("--workers", args.workers is not None),
                                            ("--address", args.address is not None), ("--seeds", bool(args.seeds)))
                   if given]
        if ignored:
            raise CliError(f"--robustness sweeps its own faults in one process; it takes no {', '.join(ignored)}")
        from khepera_lab.experiments.robustness import run_robustness, write_robustness

        suite = SuiteConfig(seed=args.seed, layouts=args.layouts, **suite_settings(args))
        with tqdm(desc="robustness", unit="run", disable=args.no_progress) as bar:
            rows = run_robustness(suite, sets, on_run=lambda: bar.update())
        paths = write_robustness(rows, args.out, suite)
        print(paths["md"].read_text())
        print(f"wrote {', '.join(str(p) for p in paths.values())}")
        return 0
    modes = {"on": [True], "off": [False], "both": [False, True]}[args.modes]
    from khepera_lab.model.scenario import FaultsConfig

    if args.seeds:
        return _evaluate_seeds(args, sets[0], modes, faults_from(args, FaultsConfig()))

    config = SuiteConfig(
        seed=args.seed, layouts=args.layouts, faults=faults_from(args, FaultsConfig()), **suite_settings(args)
    )
    total = len(layout_jobs(config, sets, modes))
    with tqdm(total=total, desc="evaluate", unit="run", disable=args.no_progress) as bar:
        if args.workers is None and args.address is None:
            runs = run_suite(config, sets, modes, on_run=lambda run: bar.update())
        else:
            from khepera_lab.experiments.distributed import run_suite_on_ray, stop_ray

            try:
                runs = run_suite_on_ray(
                    config, sets, modes, workers=args.workers, address=args.address, on_run=lambda run: bar.update()
                )
            finally:
                stop_ray()
    paths = write_evaluation(runs, config, args.out)
    print(markdown_table(SUMMARY_HEADER, summary_rows(summarise(runs))))
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def _evaluate_seeds(args: argparse.Namespace, baseline: object, modes: list[bool], faults: object) -> int:
    """``evaluate --seeds``: every seed's pair against the baseline; per seed and over seeds."""
    import json
    from dataclasses import asdict

    from tqdm import tqdm

    from khepera_lab.experiments.evaluation import SuiteConfig, run_suite, suite_record, write_evaluation
    from khepera_lab.experiments.seeds import seed_report, seed_table

    if args.out.exists() and not args.out.is_dir():
        raise CliError(f"--out {args.out} exists and is not a folder")
    config = SuiteConfig(
        seed=args.seed, layouts=args.layouts, faults=faults, **suite_settings(args)
    )
    total = args.layouts * len(modes) * (1 + len(args.seeds))
    with tqdm(total=total, desc="evaluate", unit="run", disable=args.no_progress) as bar:
        on_ray = args.workers is not None or args.address is not None
        runner = run_suite
        if on_ray:
            from functools import partial

            from khepera_lab.experiments.distributed import run_suite_on_ray

            runner = partial(run_suite_on_ray, workers=args.workers, address=args.address)
        try:
            report = seed_report(args.seeds, config, modes, baseline, on_run=lambda run: bar.update(), run=runner)
        except (FileNotFoundError, ValueError) as error:
            raise CliError(str(error).splitlines()[0]) from None
        finally:
            if on_ray:
                from khepera_lab.experiments.distributed import stop_ray

                stop_ray()
    paths = write_evaluation(report.runs, config, args.out)
    table = seed_table(report)
    paths["seeds"] = args.out / "seeds.md"
    paths["seeds"].write_text(table)
    paths["seeds_json"] = args.out / "seeds.json"
    per_seed = {name: {mode: asdict(s) for mode, s in by.items()} for name, by in report.per_seed.items()}
    paths["seeds_json"].write_text(
        json.dumps(
            {"suite": suite_record(config), "per_seed": per_seed, "aggregate": report.aggregate,
             "median_seed": report.median_seed},
            indent=2,
        )
        + "\n"
    )
    print(table)
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def _ray_options(parser: argparse.ArgumentParser, *, what: str) -> None:
    parser.add_argument(
        "--workers",
        type=cli_int("--workers", 1, 1024),
        default=None,
        help=f"spread the {what} over Ray on this many CPUs at a time (local Ray: this many cores; "
        "needs pip install 'khepera-lab[sweep]')",
    )
    parser.add_argument(
        "--address",
        default=None,
        type=_ray_address,
        help="an existing Ray cluster: auto, HOST:PORT or ray://HOST:10001 (default: a local Ray)",
    )


def _ray_address(text: str) -> str:
    if text != "auto" and not re.fullmatch(r"(ray://)?[A-Za-z0-9_.\-\[\]:]{1,200}:\d{1,5}", text):
        raise argparse.ArgumentTypeError(f"expected auto, HOST:PORT or ray://HOST:PORT, got {text!r:.80}")
    return text


# ------------------------------------------------------------------------------------------ sweep
def add_sweep(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "sweep",
        help="train and evaluate many policies on Ray Tune (a grid or random search over train settings)",
        description="Run the sweep SPEC (YAML: name, role, steps, seeds, search, parameters, evaluation, "
        "rank_by) on Ray Tune: every trial trains a DDPG policy and evaluates it on the layout suite against "
        "Villela. Results stream into DIR (trials/, trials.jsonl, results.csv, ranked.md, sweep.png); the "
        "same command resumes an interrupted sweep. Needs pip install 'khepera-lab[sweep]'.",
    )
    parser.add_argument("spec", metavar="SPEC.yaml", type=cli_path("SPEC"), help="the sweep spec")
    parser.add_argument("--out", type=cli_path("--out"), required=True, help="the sweep's folder")
    _ray_options(parser, what="trials")
    parser.add_argument(
        "--export-best",
        type=cli_path("--export-best"),
        default=None,
        metavar="FOLDER",
        help="copy the best trial's policy folder here (e.g. assets/policies/NAME) when the sweep ends",
    )
    parser.add_argument("--verbose", action="store_true", help="show Ray Tune's own progress table")
    parser.set_defaults(handler=_sweep)


def _sweep(args: argparse.Namespace) -> int:
    from khepera_lab.experiments.distributed import check_ray, stop_ray
    from khepera_lab.rl.sweep import (
        SweepInterrupted,
        check_export_destination,
        export_policy,
        load_sweep_spec,
        run_sweep,
    )

    spec = load_sweep_spec(args.spec)
    if args.export_best is not None:
        check_export_destination(args.export_best)
    check_ray()
    try:
        import torch  # noqa: F401
    except ImportError:
        raise ValueError("a sweep trains policies, which needs torch: pip install 'khepera-lab[train]'") from None
    print(f"sweep {spec.name}: {spec.trials} trials of {spec.steps} steps, ranked by {spec.rank_by}")
    try:
        run_sweep(spec, args.out, address=args.address, workers=args.workers, verbose=args.verbose)
    except SweepInterrupted as stopped:
        print(f"khepera-lab sweep: {stopped}", file=sys.stderr)
        return 130
    finally:
        stop_ray()
    print((args.out / "ranked.md").read_text())
    if args.export_best is not None:
        print(f"best policy exported to {export_policy(spec, args.out, args.export_best)}")
    return 0
