"""One validation layer for everything that comes from outside: files, command-line options, GUI values,
commands and checkpoint metadata.

Every input is treated as hostile (the lab runs on classroom networks). The rules, in one place:

* numbers are finite and inside physical ranges; choices are one of their choices;
* sizes are bounded: file bytes (:data:`MAX_FILE_BYTES`), nesting depth (:data:`MAX_DEPTH`), list
  lengths, grid resolutions, simulated work (:data:`MAX_ROBOT_STEPS`);
* names are short and plain (:data:`NAME_PATTERN`), so they are safe in file paths and scene paths;
* paths stay where they belong (:func:`confined_path`);
* a problem is reported in one line that names the field and the bad value (:func:`shown`), never a
  traceback; the command line exits with status 2.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

MAX_FILE_BYTES = 1_000_000
"""The largest scenario, controller-set or sweep file read (bytes)."""
MAX_DEPTH = 16
"""The deepest nesting of mappings and lists accepted in a file or in checkpoint metadata."""
MAX_ROBOTS = 200
MAX_OBSTACLES = 500
MAX_ROBOT_STEPS = 50_000_000
"""Control steps × robots a scenario may ask for (about 4 days of simulated time for 3 robots)."""
MAX_SHOWN = 60
"""Characters of a bad value shown in an error message."""
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
"""Names of scenarios, robots, obstacles and controller sets: safe as file and scene path parts."""


class InputError(ValueError):
    """A value from outside that is refused; the message is one line naming the field and the value."""


def shown(value: object) -> str:
    """A value as it may appear in a one-line message: repr, on one line, at most MAX_SHOWN characters."""
    try:
        text = repr(value)
    except Exception:  # a hostile __repr__
        text = f"<{type(value).__name__}>"
    text = text.replace("\n", "\\n").replace("\r", "\\r")
    return text if len(text) <= MAX_SHOWN else text[: MAX_SHOWN - 1] + "…"


def one_line(text: str, limit: int = 400) -> str:
    """``text`` with line breaks replaced and cut at ``limit`` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def finite_number(value: object, field: str, low: float, high: float, *, low_open: bool = False) -> float:
    """``value`` as a float in [low, high] (or (low, high] with ``low_open``); bools are not numbers."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{field} must be a number, got {shown(value)}")
    try:
        number = float(value)
    except OverflowError:
        raise InputError(f"{field} must be a finite number, got {shown(value)}") from None
    if not math.isfinite(number):
        raise InputError(f"{field} must be a finite number, got {shown(value)}")
    too_low = number <= low if low_open else number < low
    if too_low or number > high:
        bracket = "(" if low_open else "["
        raise InputError(f"{field} must be in {bracket}{low:g}, {high:g}], got {shown(value)}")
    return number


def whole_number(value: object, field: str, low: int, high: int) -> int:
    """``value`` as an int in [low, high]."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(f"{field} must be a whole number, got {shown(value)}")
    if not low <= value <= high:
        raise InputError(f"{field} must be between {low} and {high}, got {shown(value)}")
    return int(value)


def one_of(value: object, field: str, choices: tuple | list) -> Any:
    """``value`` if it is one of ``choices`` (compared by equality and type)."""
    for choice in choices:
        if type(value) is type(choice) and value == choice:
            return choice
    listed = ", ".join(shown(c) for c in choices[:12]) + (", …" if len(choices) > 12 else "")
    raise InputError(f"{field} must be one of {listed}; got {shown(value)}")


def nesting_depth(data: object, limit: int = MAX_DEPTH) -> int:
    """How deeply lists and mappings nest in ``data`` (iteratively; stops counting past ``limit``)."""
    deepest = 0
    stack: list[tuple[object, int]] = [(data, 0)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list | tuple):
            depth += 1
            deepest = max(deepest, depth)
            if depth > limit:
                return depth
            children = item.values() if isinstance(item, dict) else item
            stack.extend((child, depth) for child in children)
    return deepest


def check_depth(data: object, source: str, limit: int = MAX_DEPTH) -> None:
    if nesting_depth(data, limit) > limit:
        raise InputError(f"{source}: nested more than {limit} levels deep")


def read_text_file(path: Path, what: str, limit: int = MAX_FILE_BYTES) -> str:
    """A small UTF-8 text file; refuses non-files, big files and undecodable bytes in one line."""
    try:
        if not path.is_file():
            raise InputError(f"{path}: not a readable {what} file")
        size = path.stat().st_size
        if size > limit:
            raise InputError(f"{path}: {size} bytes is more than the {limit} a {what} file may have")
        with path.open("rb") as handle:
            data = handle.read(limit + 1)
    except OSError as error:
        raise InputError(f"{path}: cannot read: {one_line(error.strerror or str(error))}") from None
    if len(data) > limit:
        raise InputError(f"{path}: more than the {limit} bytes a {what} file may have")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise InputError(f"{path}: not UTF-8 text (byte {error.start})") from None


def confined_path(base: Path, *parts: str) -> Path:
    """``base / parts...``, refused if it would lead outside ``base`` (``..``, absolute parts, links)."""
    target = base.joinpath(*parts)
    root = base.resolve()
    resolved = target.resolve()
    if resolved != root and root not in resolved.parents:
        raise InputError(f"{shown(str(Path(*parts)))} would write outside {base}")
    return target


# ------------------------------------------------------------------------------------ command line
def cli_float(field: str, low: float, high: float, *, low_open: bool = False):
    """An argparse ``type=`` for a finite float in range, with the one-line error of this module."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {shown(text)}") from None
        try:
            return finite_number(value, field, low, high, low_open=low_open)
        except InputError as error:
            message = str(error).removeprefix(f"{field} ").replace(shown(value), shown(text))
            raise argparse.ArgumentTypeError(message) from None

    parse.__name__ = field
    return parse


def cli_int(field: str, low: int, high: int):
    """An argparse ``type=`` for a whole number in range (refuses 5,000-digit numbers quickly)."""

    def parse(text: str) -> int:
        if len(text) > 24:
            raise argparse.ArgumentTypeError(f"must be between {low} and {high}, got {shown(text)}")
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {shown(text)}") from None
        try:
            return whole_number(value, field, low, high)
        except InputError as error:
            raise argparse.ArgumentTypeError(str(error).removeprefix(f"{field} ")) from None

    parse.__name__ = field
    return parse


def cli_path(field: str):
    """An argparse ``type=`` for a non-empty path without NUL bytes."""

    def parse(text: str) -> Path:
        if not text.strip() or "\x00" in text:
            raise argparse.ArgumentTypeError(f"must be a path, got {shown(text)}")
        return Path(text)

    parse.__name__ = field
    return parse
