"""The ``serve`` subcommand's arguments. Imports nothing heavy: the server is imported when it runs."""

from __future__ import annotations

import argparse


def add_serve_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "serve",
        help="start the browser lab",
        description="Start the browser lab. Until the viser lab lands this runs the scenario headless "
        "and prints its metrics.",
    )
    parser.add_argument(
        "scenario",
        nargs="?",
        default="formation",
        metavar="SCENARIO_OR_FILE",
        help="a built-in scenario or a scenario file (default: formation)",
    )
    parser.set_defaults(handler=_serve)


def _serve(args: argparse.Namespace) -> int:
    from khepera_lab.experiment import run_scenario
    from khepera_lab.metrics import format_metrics
    from khepera_lab.scenario import load_scenario

    print(format_metrics(run_scenario(load_scenario(args.scenario)).metrics))
    return 0
