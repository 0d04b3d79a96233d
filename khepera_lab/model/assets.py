"""Where the shipped assets live: ``<checkout>/assets`` in a checkout, ``khepera_lab/_assets`` in a wheel.

Imports nothing heavy (no torch): the ``ddpg`` controller finds the shipped policies through it, and
``train`` writes where it points.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import khepera_lab


def assets_dir() -> Path:
    """The folder of shipped assets: the wheel's packaged copy first, then the checkout's ``assets/``."""
    try:
        packaged = Path(str(resources.files("khepera_lab") / "_assets"))
    except (ModuleNotFoundError, TypeError):  # a namespace or zipped package: fall back to the checkout
        packaged = None
    if packaged is not None and packaged.is_dir():
        return packaged
    return Path(khepera_lab.__file__).resolve().parents[1] / "assets"


def policies_dir() -> Path:
    """The folder of shipped DDPG policies: one folder per policy (``follower/policy.safetensors``, ...)."""
    return assets_dir() / "policies"


def resolve_policy(name_or_path: str | Path) -> Path:
    """A shipped policy by name (``follower``, ``leader``) or a checkpoint path, as an existing file.

    Raises ``FileNotFoundError`` naming both places it looked.
    """
    text = str(name_or_path)
    candidates = [Path(text)]
    if "/" not in text and "\\" not in text:
        stem = text.removesuffix(".safetensors")
        candidates[:0] = [
            policies_dir() / stem / "policy.safetensors",
            policies_dir() / f"{stem}.safetensors",
        ]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
        if candidate.is_dir() and (candidate / "policy.safetensors").is_file():
            return candidate / "policy.safetensors"
    looked = ", ".join(str(c) for c in candidates)
    raise FileNotFoundError(f"no DDPG policy {text!r} (looked for {looked})")
