"""The ``khepera-lab`` command line: run, compare, scenarios, report, evaluate, sweep, serve, train, surface,
export, bridge."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from khepera_lab.cli.options import (
    DURATION,
    SEED,
    CliError,
    OneLineParser,
    fault_arguments,
    faults_from,
    policy_controllers,
)
from khepera_lab.cli.suite import add_evaluate, add_sweep
from khepera_lab.model.robot import HARDWARE_MAX_WHEEL_SPEED
from khepera_lab.model.scenario import ScenarioError, builtin_names, load_scenario, save_scenario
from khepera_lab.model.validation import InputError, cli_float, cli_int, cli_path, one_line
from khepera_lab.sim.frame import PhysicsError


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
    parser.add_argument(
        "--ddpg",
        metavar="POLICY",
        help="drive the robots with this trained policy: a folder 'train' (or the lab's Download) wrote, "
        "a .safetensors checkpoint or a shipped name (a follower policy drives every robot; a cooperative "
        "leader policy the cooperative leader)",
    )
    _cooperative_flag(parser)
    fault_arguments(parser)
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from khepera_lab.experiments.metrics import format_metrics
    from khepera_lab.experiments.recorder import TrajectoryWriter
    from khepera_lab.experiments.runs import stream_scenario, with_overrides

    loaded = load_scenario(args.scenario)
    if args.ddpg is not None and args.controllers is not None:
        raise CliError("--ddpg and --controllers both choose the controllers: give one")
    controllers = policy_controllers(args.ddpg) if args.ddpg is not None else args.controllers
    scenario = with_overrides(
        loaded,
        cooperative=args.cooperative,
        controller_set=controllers,
        duration=args.duration,
        seed=args.seed,
        faults=faults_from(args, loaded.faults),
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
    from khepera_lab.experiments.runs import CONTROLLER_SETS, compare, comparison_table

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

    from khepera_lab.experiments.report import report_plan, write_report

    formats = [f.strip().lower() for f in args.format.split(",") if f.strip()]
    bad = [f for f in formats if f not in ("png", "svg", "pdf")]
    if bad or not formats:
        raise CliError(f"unknown figure format(s) {bad} (known: png, svg, pdf)")
    scenarios = [load_scenario(name.strip()) for name in args.scenarios.split(",") if name.strip()]
    if not scenarios:
        raise CliError("--scenarios names no scenario")
    if args.out.exists() and not args.out.is_dir():
        raise CliError(f"--out {args.out} is a file, not a folder")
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
    from khepera_lab.controllers.surface import control_surface, controller_by_name, write_surface_csv
    from khepera_lab.model.robot import KheperaIV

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
        from khepera_lab.experiments.plotting import plot_control_surface, save_figure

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
    from khepera_lab.cli.deploy import add_deploy_parsers
    from khepera_lab.cli.train import add_rl_parsers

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
    add_evaluate(sub)
    add_sweep(sub)
    _serve_parser()(sub)
    add_rl_parsers(sub)
    _add_surface(sub)
    add_deploy_parsers(sub)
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
