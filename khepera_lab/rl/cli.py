"""The ``train`` and ``surface`` subcommands (filled in by the DDPG work)."""

from __future__ import annotations

import argparse


def add_rl_parsers(sub: argparse._SubParsersAction) -> None:
    return None
