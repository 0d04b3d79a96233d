"""The ``khepera-lab`` command line: run, compare, scenarios, report, evaluate, sweep, serve, train, surface."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from khepera_lab.frame import PhysicsError
from khepera_lab.robot import HARDWARE_MAX_WHEEL_SPEED
from khepera_lab.scenario import ScenarioError, builtin_names, load_scenario, save_scenario
from khepera_lab.validation import InputError, cli_float, cli_int, cli_path, one_line

DURATION = cli_float("--duration", 0.0, 86_400.0, low_open=True)
SEED = cli_int("--seed", 0, 2**63 - 1)


class CliError(Exception):
    """A user error the CLI reports in one line, exiting with status 2."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (``prog: error: ...``) and exit with status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {one_line(message)}\n")
        raise SystemExit(2)


def _scenario_argument(parser: argparse.ArgumentParser, default: str | None = None) -> None:
    parser.add_argument(
        "scenario",
        nargs="?" if default else None,
        default=default,
        metavar="SCENARIO_OR_FILE",
        help=f"a built-in scenario ({', '.join(builtin_names())}) or a YAML/JSON scenario file"
        + (f" (default: {default})" if default else ""),
    )


def _cooperative_flag(parser: argparse.ArgumentParser) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--cooperative",
        dest="cooperative",
        action="store_true",
        default=None,
        help="the leader slows down for the followers (paper eq. 6)",
    )
    group.add_argument(
        "--no-cooperative", dest="cooperative", action="store_false", help="the leader ignores the followers"
    )


# -------------------------------------------------------------------------------------------- run
def _add_run(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "run",
        help="run a scenario headless and write its trajectory and metrics",
        description="Run a scenario headless for its duration. Writes DIR/trajectory.csv (one row per robot "
        "per control step), DIR/trajectory.parquet, DIR/metrics.json and DIR/scenario.yaml (the scenario "
        "as run), and prints the metrics table.",
    )
    _scenario_argument(parser)
    parser.add_argument("--duration", type=DURATION, help="simulated seconds (default: the scenario's)")
    parser.add_argument("--seed", type=SEED, help="random seed (default: the scenario's)")
    parser.add_argument(
        "--out",
        type=cli_path("--out"),
        default=Path("runs/latest"),
        help="output folder (default: runs/latest)",
    )
    parser.add_argument(
        "--controllers", choices=["villela", "ddpg"], help="use this controller for every robot"
    )
    _cooperative_flag(parser)
    _fault_options(parser)
    parser.set_defaults(handler=_run)


def _fault_options(parser: argparse.ArgumentParser, robots: bool = True) -> None:
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a sensor or radio fault: packet_loss=0.3, latency_steps=4, blackout=5,20, ir_dropout=0.1, "
        "ir_table_noise=true, drop_timeout=2 (may be repeated; see FaultsConfig)",
    )
    if robots:
        parser.add_argument(
            "--robot-fault",
            action="append",
            default=[],
            metavar="ROBOT:KIND@T",
            help="a robot fault at T seconds: follower_1:stop@5, follower_2:wheel@3 (may be repeated)",
        )


def _faults_from(args: argparse.Namespace, base):
    from khepera_lab.faults import fault_options

    if not args.fault and not getattr(args, "robot_fault", []):
        return None
    return fault_options(base, args.fault, getattr(args, "robot_fault", []))


def _run(args: argparse.Namespace) -> int:
    from khepera_lab.experiment import stream_scenario, with_overrides
    from khepera_lab.metrics import format_metrics
    from khepera_lab.recorder import TrajectoryWriter

    loaded = load_scenario(args.scenario)
    scenario = with_overrides(
        loaded,
        cooperative=args.cooperative,
        controller_set=args.controllers,
        duration=args.duration,
        seed=args.seed,
        faults=_faults_from(args, loaded.faults),
    )
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    with TrajectoryWriter(out / "trajectory.csv", out / "trajectory.parquet") as writer:
        metrics = stream_scenario(scenario, writer.write)
    metrics.write_json(out / "metrics.json")
    save_scenario(scenario, out / "scenario.yaml")
    print(format_metrics(metrics))
    print(f"wrote {out}/trajectory.csv, trajectory.parquet, metrics.json, scenario.yaml")
    return 0


# ---------------------------------------------------------------------------------------- compare
def _add_compare(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "compare",
        help="run a scenario under several controller sets and print a table like the paper's Table 1",
        description="Run the same scenario (same starts, same seed) under each controller set and print "
        "IAE/ISE per robot and in total, with ratios to the first set.",
    )
    _scenario_argument(parser)
    parser.add_argument(
        "--sets", default="villela,ddpg", help="comma-separated controller sets (default: villela,ddpg)"
    )
    parser.add_argument(
        "--modes",
        choices=["scenario", "on", "off", "both"],
        default="scenario",
        help="cooperation modes to run (default: the scenario's own)",
    )
    parser.add_argument("--duration", type=DURATION, help="simulated seconds (default: the scenario's)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the table")
    parser.set_defaults(handler=_compare)


def _compare(args: argparse.Namespace) -> int:
    from khepera_lab.experiment import CONTROLLER_SETS, compare, comparison_table

    sets = [s.strip() for s in args.sets.split(",") if s.strip()]
    unknown = [s for s in sets if s not in CONTROLLER_SETS]
    if unknown or not sets:
        raise CliError(f"unknown controller set(s) {unknown} (known: {', '.join(CONTROLLER_SETS)})")
    modes = {"scenario": None, "on": [True], "off": [False], "both": [False, True]}[args.modes]
    rows = compare(load_scenario(args.scenario), sets, modes, args.duration)
    if args.json:
        print(
            json.dumps(
                [
                    {
                        "controllers": r.controller_set,
                        "cooperative": r.cooperative,
                        "metrics": r.metrics.to_dict(),
                    }
                    for r in rows
                ],
                indent=2,
            )
        )
    else:
        print(comparison_table(rows))
    return 0


# -------------------------------------------------------------------------------------- scenarios
def _add_scenarios(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "scenarios",
        help="list the built-in scenarios, or write one to a file to edit",
        description="Without arguments, list the built-in scenarios. With --export NAME FILE, write a "
        "built-in scenario to a YAML/JSON file that you can edit and run.",
    )
    parser.add_argument("--export", nargs=2, metavar=("NAME", "FILE"), help="write a scenario to FILE")
    parser.set_defaults(handler=_scenarios)


def _scenarios(args: argparse.Namespace) -> int:
    if args.export:
        name, path = args.export
        save_scenario(load_scenario(name), path)
        print(f"wrote {path}")
        return 0
    for name in builtin_names():
        description = " ".join(load_scenario(name).description.split())
        print(f"{name:<10} {description}")
    return 0


# ----------------------------------------------------------------------------------------- report
def _add_report(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "report",
        help="regenerate the paper's results: figures, Table 1, control surfaces",
        description="Run every scenario with Villela and the shipped DDPG policies (with and without "
        "cooperation when it has followers) and write figures like the paper's, Table 1 beside the "
        "paper's values, per-robot tables and an index.md. Seeded: the same command gives the same numbers.",
    )
    parser.add_argument(
        "--out", type=cli_path("--out"), default=Path("report"), help="output folder (default: report)"
    )
    parser.add_argument(
        "--scenarios",
        default="formation,obstacles,single",
        help="comma-separated built-in names or scenario files (default: formation,obstacles,single)",
    )
    parser.add_argument(
        "--format", default="png", help="comma-separated figure formats: png, svg, pdf (default: png)"
    )
    parser.add_argument(
        "--duration", type=DURATION, help="simulated seconds per run (default: each scenario's)"
    )
    parser.set_defaults(handler=_report)


def _report(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from khepera_lab.report import report_plan, write_report

    formats = [f.strip().lower() for f in args.format.split(",") if f.strip()]
    bad = [f for f in formats if f not in ("png", "svg", "pdf")]
    if bad or not formats:
        raise CliError(f"unknown figure format(s) {bad} (known: png, svg, pdf)")
    scenarios = [load_scenario(name.strip()) for name in args.scenarios.split(",") if name.strip()]
    if not scenarios:
        raise CliError("--scenarios names no scenario")
    total = sum(len(report_plan(s)) + 1 for s in scenarios)
    with tqdm(total=total, desc="report", unit="step") as bar:

        def progress(what: str) -> None:
            bar.set_postfix_str(what)
            bar.update()

        index = write_report(
            scenarios, args.out, formats=formats, duration=args.duration, on_progress=progress
        )
    print(f"wrote {index}")
    return 0


# --------------------------------------------------------------------------------------- evaluate
def _add_evaluate(sub: argparse._SubParsersAction) -> None:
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
        "--out",
        type=cli_path("--out"),
        default=Path("runs/evaluate"),
        help="output folder (default: runs/evaluate)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    _fault_options(parser, robots=False)
    _ray_options(parser, what="layouts")
    parser.add_argument(
        "--robustness",
        action="store_true",
        help="instead: sweep packet loss (0, 0.1, 0.3, 0.5, 0.8) and IR noise (off, the Webots table, the "
        "table plus 10%% dropout), cooperative, and write DIR/robustness.csv, .json, .md and .png",
    )
    parser.set_defaults(handler=_evaluate)


def _evaluate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from khepera_lab.controllers.sets import CONTROLLER_SETS, load_controller_set
    from khepera_lab.evaluation import (
        SUMMARY_HEADER,
        SuiteConfig,
        layout_jobs,
        run_suite,
        summarise,
        summary_rows,
        write_evaluation,
    )
    from khepera_lab.tables import markdown_table

    if not 1 <= args.layouts <= 10_000:
        raise CliError(f"--layouts must be between 1 and 10000, got {args.layouts}")
    sets: list = [s.strip() for s in args.sets.split(",") if s.strip()]
    unknown = [s for s in sets if s not in CONTROLLER_SETS]
    if unknown:
        raise CliError(f"unknown controller set(s) {unknown} (known: {', '.join(CONTROLLER_SETS)})")
    sets += [load_controller_set(path) for path in args.set_file]
    if not sets:
        raise CliError("--sets and --set-file name no controller set")
    names = [s if isinstance(s, str) else s.name for s in sets]
    if len(set(names)) != len(names):
        raise CliError(f"controller set names must be unique, got {names}")
    if args.robustness:
        from khepera_lab.robustness import run_robustness, write_robustness

        with tqdm(desc="robustness", unit="run", disable=args.no_progress) as bar:
            rows = run_robustness(args.seed, args.layouts, sets, on_run=lambda: bar.update())
        paths = write_robustness(rows, args.out, layouts=args.layouts, seed=args.seed)
        print(paths["md"].read_text())
        print(f"wrote {', '.join(str(p) for p in paths.values())}")
        return 0
    modes = {"on": [True], "off": [False], "both": [False, True]}[args.modes]
    from khepera_lab.scenario import FaultsConfig

    config = SuiteConfig(seed=args.seed, layouts=args.layouts, faults=_faults_from(args, FaultsConfig()))
    total = len(layout_jobs(config, sets, modes))
    with tqdm(total=total, desc="evaluate", unit="run", disable=args.no_progress) as bar:
        if args.workers is None and args.address is None:
            runs = run_suite(config, sets, modes, on_run=lambda run: bar.update())
        else:
            from khepera_lab.distributed import run_suite_on_ray, stop_ray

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
    import re

    if text != "auto" and not re.fullmatch(r"(ray://)?[A-Za-z0-9_.\-\[\]:]{1,200}:\d{1,5}", text):
        raise argparse.ArgumentTypeError(f"--address: expected auto, HOST:PORT or ray://HOST:PORT, got {text!r:.80}")
    return text


# ------------------------------------------------------------------------------------------ sweep
def _add_sweep(sub: argparse._SubParsersAction) -> None:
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
    from khepera_lab.distributed import import_ray, stop_ray
    from khepera_lab.sweep import SweepInterrupted, export_policy, load_sweep_spec, run_sweep

    spec = load_sweep_spec(args.spec)
    import_ray()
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


# ---------------------------------------------------------------------------------------- surface
def _add_surface(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "surface",
        help="write a controller's control surface v_L(e, d), v_R(e, d) as PNG or CSV",
        description="Sample a controller over a grid of heading error e and distance d (paper Fig. 18-19) "
        "after saturation at the wheel limit, and write the two surfaces as a PNG (3D plots) or a CSV.",
    )
    parser.add_argument(
        "controller",
        metavar="CONTROLLER",
        help="villela, ddpg (the shipped policy), or a DDPG policy name or checkpoint path",
    )
    parser.add_argument("--out", type=cli_path("--out"), required=True, help="output file, .png or .csv")
    parser.add_argument(
        "--wheel-limit",
        type=cli_float("--wheel-limit", 0.0, HARDWARE_MAX_WHEEL_SPEED, low_open=True),
        default=0.1,
        help="wheel speed saturation in m/s (default: 0.1)",
    )
    parser.add_argument(
        "--d-max",
        type=cli_float("--d-max", 0.0, 100.0, low_open=True),
        default=1.0,
        help="largest distance of the grid in m (default: 1)",
    )
    parser.add_argument(
        "--d-s",
        type=cli_float("--d-s", 0.0, 100.0),
        default=0.0,
        help="followers' summed error d_s for a cooperative leader; > 0 samples the cooperative policy",
    )
    parser.add_argument(
        "--resolution",
        type=cli_int("--resolution", 2, 401),
        nargs=2,
        default=(61, 41),
        metavar=("N_E", "N_D"),
        help="grid points along e and d (2-401 each)",
    )
    parser.set_defaults(handler=_surface)


def _surface(args: argparse.Namespace) -> int:
    from khepera_lab.robot import KheperaIV
    from khepera_lab.surface import control_surface, controller_by_name, write_surface_csv

    suffix = args.out.suffix.lower()
    if suffix not in (".png", ".csv"):
        raise CliError(f"--out must end in .png or .csv, got {args.out}")
    robot = KheperaIV(max_wheel_speed=args.wheel_limit)
    controller = controller_by_name(args.controller, robot, cooperative=args.d_s > 0)
    surface = control_surface(
        controller,
        wheel_limit=args.wheel_limit,
        d_range=(0.0, args.d_max),
        resolution=tuple(args.resolution),
        d_s=args.d_s,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".csv":
        write_surface_csv(surface, args.out)
    else:
        from khepera_lab.plotting import plot_control_surface, save_figure

        title = f"control surface: {args.controller}" + (f" (d_s = {args.d_s:g} m)" if args.d_s > 0 else "")
        save_figure(plot_control_surface(surface, title=title, z_limit=args.wheel_limit), args.out)
    print(f"wrote {args.out}")
    return 0


# ------------------------------------------------------------------------------------------- main
def _serve_parser() -> Callable[[argparse._SubParsersAction], None]:
    """The browser lab's ``serve`` parser: the only place the core reaches the lab (``app/``).

    In a wheel the lab is the package ``khepera_lab_app``; in a checkout it is the ``app/`` folder
    beside ``khepera_lab/``.
    """
    try:
        from khepera_lab_app.cli import add_serve_parser  # type: ignore[import-not-found]
    except ModuleNotFoundError as error:
        if error.name != "khepera_lab_app":
            raise
        from app.cli import add_serve_parser
    return add_serve_parser


def build_parser() -> argparse.ArgumentParser:
    """The whole ``khepera-lab`` command line."""
    from khepera_lab.rl.cli import add_rl_parsers

    parser = OneLineParser(
        prog="khepera-lab",
        description="Cooperative formation control of Khepera IV robots: a pymunk simulation, the Villela "
        "and DDPG controllers, and a browser lab (viser).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_run(sub)
    _add_compare(sub)
    _add_scenarios(sub)
    _add_report(sub)
    _add_evaluate(sub)
    _add_sweep(sub)
    _serve_parser()(sub)
    add_rl_parsers(sub)
    _add_surface(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except (ScenarioError, CliError, InputError, ValueError, OSError) as error:
        print(f"khepera-lab {args.command}: error: {one_line(str(error))}", file=sys.stderr)
        return 2
    except PhysicsError as error:
        print(f"khepera-lab {args.command}: stopped: {one_line(str(error))}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except Exception as error:  # a bug of ours: still one line, and a different status
        print(
            f"khepera-lab {args.command}: internal error: {type(error).__name__}: {one_line(str(error))}",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
