"""The ``khepera-lab`` command line: ``main`` (run, compare, scenarios, report, serve, surface),
``suite`` (evaluate, sweep), ``train``, ``deploy`` (export, bridge) and the shared ``options``.

``main`` and ``build_parser`` are importable from here (``khepera_lab.cli:main`` is the console script);
they load ``khepera_lab.cli.command`` only when used, so importing ``khepera_lab.cli.options`` stays light.
"""

from __future__ import annotations

from typing import Any

__all__ = ["build_parser", "main"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from khepera_lab.cli import command as module

        return getattr(module, name)
    raise AttributeError(f"module 'khepera_lab.cli' has no attribute {name!r}")
