"""What the ``khepera-lab`` subcommands share: one-line errors, typed seeds and durations, fault options."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from khepera_lab.model.validation import cli_float, cli_int, one_line

if TYPE_CHECKING:
    from khepera_lab.controllers.sets import ControllerSet
    from khepera_lab.model.scenario import FaultsConfig

DURATION = cli_float("--duration", 0.0, 86_400.0, low_open=True)
SEED = cli_int("--seed", 0, 2**63 - 1)


class CliError(Exception):
    """A user error the CLI reports in one line, exiting with status 2."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (``prog: error: ...``) and exit with status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {one_line(message)}\n")
        raise SystemExit(2)


def policy_controllers(policy: str) -> ControllerSet:
    """``--ddpg POLICY``: the DDPG set that runs a trained policy (see
    :func:`khepera_lab.controllers.sets.policy_set`); a missing or bad checkpoint is one line."""
    from khepera_lab.controllers.sets import policy_set

    try:
        return policy_set(policy)
    except (OSError, ValueError) as error:
        raise CliError(f"--ddpg {one_line(policy, 80)}: {one_line(str(error), 200)}") from None


def fault_arguments(parser: argparse.ArgumentParser, robots: bool = True) -> None:
    """Add ``--fault`` (and, with ``robots``, ``--robot-fault``) to a subcommand."""
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a sensor or radio fault: packet_loss=0.3, latency_steps=4, blackout=5,20, ir_dropout=0.1, "
        "ir_table_noise=true, drop_timeout=2 (VALUE read as YAML, as train's --task; may be repeated; see "
        "FaultsConfig)",
    )
    if robots:
        parser.add_argument(
            "--robot-fault",
            action="append",
            default=[],
            metavar="ROBOT:KIND@T",
            help="a robot fault at T seconds: follower_1:stop@5, follower_2:wheel@3 (may be repeated)",
        )


def faults_from(args: argparse.Namespace, base: FaultsConfig) -> FaultsConfig | None:
    """``base`` with the ``--fault FIELD=VALUE`` settings (read by :mod:`khepera_lab.model.overrides`,
    the reader of ``train --task``) and the ``--robot-fault`` events; None when neither is given."""
    from khepera_lab.model.overrides import model_settings, parse_assignments, validated_model
    from khepera_lab.model.scenario import FaultsConfig
    from khepera_lab.sim.faults import SCALAR_FIELDS, fault_options

    robot_faults = getattr(args, "robot_fault", [])
    if not args.fault and not robot_faults:
        return None
    values = parse_assignments(args.fault, model_settings(FaultsConfig, SCALAR_FIELDS), "--fault")
    faults = validated_model(FaultsConfig, {**base.model_dump(), **values}, "--fault")
    return fault_options(faults, [], robot_faults)
