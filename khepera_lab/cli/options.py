"""What the ``khepera-lab`` subcommands share: one-line errors, typed seeds and durations, fault options."""

from __future__ import annotations

import argparse
import sys

from khepera_lab.model.validation import cli_float, cli_int, one_line

DURATION = cli_float("--duration", 0.0, 86_400.0, low_open=True)
SEED = cli_int("--seed", 0, 2**63 - 1)


class CliError(Exception):
    """A user error the CLI reports in one line, exiting with status 2."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (``prog: error: ...``) and exit with status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {one_line(message)}\n")
        raise SystemExit(2)


def fault_arguments(parser: argparse.ArgumentParser, robots: bool = True) -> None:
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


def faults_from(args: argparse.Namespace, base):
    from khepera_lab.sim.faults import fault_options

    if not args.fault and not getattr(args, "robot_fault", []):
        return None
    return fault_options(base, args.fault, getattr(args, "robot_fault", []))
