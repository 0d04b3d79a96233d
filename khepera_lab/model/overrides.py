"""One reader for ``FIELD=VALUE`` settings: ``train --task/--ddpg``, ``--fault`` of ``run``/``evaluate``,
and the fixed and swept settings of a sweep spec.

``VALUE`` is read as a YAML scalar or flow value (YAML 1.2's core schema, so ``010`` is ten and ``3e-5`` a
number): ``0.3``, ``3e-5``, ``true``, ``none``, ``[64, 64]``. It is then checked against the field's type,
which says what it may be:

* a number: an integer or decimal (``nan`` and ``inf`` are refused); a whole number: an integer;
* true or false: also ``on``/``off``, ``yes``/``no``, ``1``/``0``, in any case;
* a list: ``[a, b]`` or ``a,b`` (``blackout=5,20``);
* text (a policy name or a path): VALUE as written, unless YAML reads it as a string of its own (quoted);
* a field that may be empty takes ``none`` (any case), ``null`` or nothing (``blackout=``).

Unknown fields and bad values are refused with an :class:`~khepera_lab.model.validation.InputError`, one
line that names the option, the field and the value (``--task distance_weight: 'many' is not a finite
number``). The field types come from the config classes themselves (:func:`dataclass_settings`,
:func:`model_settings`), so a new field is settable without touching this module.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import ConfigDict, TypeAdapter, ValidationError

from khepera_lab.model.validation import InputError, check_depth, shown

MAX_VALUE_CHARS = 1000
"""The longest VALUE read (a checkpoint path is the longest one expected)."""
_NONE_WORDS = ("none", "null", "~", "")
_BOOL_WORDS = {"true": True, "false": False, "on": True, "off": False, "yes": True, "no": False}


class _CoreLoader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's core schema for plain scalars: null, true/false, decimal,
    0o octal and 0x hex integers, floats with or without a dot; everything else is a string (no 1.1
    surprises such as ``010`` = 8, ``12:30`` = 750 or a date)."""


_CoreLoader.yaml_implicit_resolvers = {}
for _tag, _pattern, _first in (
    ("tag:yaml.org,2002:null", r"^(?:~|null|Null|NULL|)$", ["~", "n", "N", ""]),
    ("tag:yaml.org,2002:bool", r"^(?:true|True|TRUE|false|False|FALSE)$", list("tTfF")),
    ("tag:yaml.org,2002:int", r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$", list("-+0123456789")),
    (
        "tag:yaml.org,2002:float",
        r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$",
        list("-+.0123456789"),
    ),
):
    _CoreLoader.add_implicit_resolver(_tag, re.compile(_pattern), _first)


def _construct_int(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> int:
    text = str(loader.construct_scalar(node))
    if text.startswith(("0o", "0x")):
        return int(text[2:], 8 if text[1] == "o" else 16)
    return int(text)


def _construct_float(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> float:
    text = str(loader.construct_scalar(node)).lower()
    return float(text.replace(".inf", "inf").replace(".nan", "nan"))


_CoreLoader.add_constructor("tag:yaml.org,2002:int", _construct_int)
_CoreLoader.add_constructor("tag:yaml.org,2002:float", _construct_float)


def read_value(text: str, label: str) -> object:
    """``text`` read as a YAML scalar or flow value (see the module docstring); ``label`` names it in
    the one-line error a value that is not YAML (or is too long or too deep) gets."""
    if len(text) > MAX_VALUE_CHARS:
        raise InputError(f"{label}: a value of {len(text)} characters is longer than {MAX_VALUE_CHARS}")
    try:
        value = yaml.load(text, Loader=_CoreLoader)  # a SafeLoader: builds plain values only
    except (yaml.YAMLError, ValueError, RecursionError):  # ValueError: an int of more than 4300 digits
        raise InputError(f"{label}: {shown(text)} is not a YAML value") from None
    check_depth(value, label)
    return value


# ------------------------------------------------------------------------------------ field types
def dataclass_settings(cls: type, exclude: Iterable[str] = ()) -> dict[str, Any]:
    """The settable fields of a dataclass and their types (resolved from its annotations)."""
    hints = typing.get_type_hints(cls, include_extras=True)  # with their bounds (Annotated)
    skip = set(exclude)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.name not in skip}


def model_settings(cls: type, names: Iterable[str]) -> dict[str, Any]:
    """The named fields of a pydantic model and their types, with their constraints (ranges), so a value
    out of range is refused as the model would refuse it."""
    fields = cls.model_fields  # type: ignore[attr-defined]
    return {
        name: Annotated[fields[name].annotation, *fields[name].metadata] if fields[name].metadata
        else fields[name].annotation
        for name in names
    }  # fmt: skip


def _strip(annotation: Any) -> Any:
    """``annotation`` without ``Annotated`` wrappers."""
    while typing.get_origin(annotation) is Annotated:
        annotation = typing.get_args(annotation)[0]
    return annotation


def _options(annotation: Any) -> tuple[Any, ...]:
    """The members of a union (the type itself if it is not one), ``Annotated`` stripped."""
    annotation = _strip(annotation)
    if typing.get_origin(annotation) in (Union, types.UnionType):
        return tuple(_strip(a) for a in typing.get_args(annotation))
    return (annotation,)


def _is_sequence(annotation: Any) -> bool:
    return typing.get_origin(annotation) in (tuple, list)


def describe(annotation: Any) -> str:
    """What a value of ``annotation`` must be, in words (for error messages)."""
    words = []
    for option in _options(annotation):
        if option is type(None):
            words.append("none")
        elif option is bool:
            words.append("true or false")
        elif option is int:
            words.append("a whole number")
        elif option is float:
            words.append("a finite number")
        elif option is str:
            words.append("a name")
        elif typing.get_origin(option) is Literal:
            words.append("one of " + ", ".join(shown(c) for c in typing.get_args(option)))
        elif _is_sequence(option):
            items = [a for a in typing.get_args(option) if a is not Ellipsis]
            if len(items) == 1 or len({_strip(a) for a in items}) == 1:
                count = "" if Ellipsis in typing.get_args(option) or len(items) == 1 else f"{len(items)} "
                words.append(f"a list of {count}{_plural(describe(items[0]))}" if items else "a list")
            else:
                words.append(f"a list of {len(items)} values")
        else:
            words.append(f"a {getattr(option, '__name__', str(option))}")
    return " or ".join(words)


def _plural(words: str) -> str:
    return {
        "a finite number": "numbers",
        "a whole number": "whole numbers",
        "a name": "names",
        "true or false": "true/false values",
    }.get(words, words)


_FINITE = ConfigDict(allow_inf_nan=False)


def _as_written(value: object) -> str:
    """A value read from a file as an assignment would write it (``true``, ``[1, 2]``, ``0.3``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def check_value(value: object, annotation: Any, label: str, text: str | None = None) -> Any:
    """``value`` (read by :func:`read_value` from ``text``, or read from a YAML file) as a value of
    ``annotation`` (see the module docstring for what each type takes), or an InputError naming
    ``label`` and the value as written."""
    written = _as_written(value) if text is None else text
    options = _options(annotation)
    literal = any(typing.get_origin(o) is Literal for o in options)
    if isinstance(value, str) and value.strip().lower() in _NONE_WORDS and type(None) in options:
        value = None
    elif isinstance(value, str) and "," in value and any(_is_sequence(o) for o in options):
        value = [read_value(part.strip(), label) for part in value.split(",")]  # a,b is [a, b]
    elif isinstance(value, str) and value.strip().lower() in _BOOL_WORDS and bool in options:
        value = _BOOL_WORDS[value.strip().lower()]
    elif isinstance(value, str):  # Python's own reading of a number (1_000): what the options always took
        for kind in (int, float):
            if kind in options:
                try:
                    value = kind(value)
                    break
                except ValueError:
                    continue
    elif value is not None and not isinstance(value, list | dict) and (str in options or literal):
        value = written.strip()  # a name or a path is taken as written (a policy called 2024)
    if isinstance(value, bool) and bool not in options and ({int, float} & set(options)):
        raise InputError(f"{label}: {shown(written)} is not {describe(annotation)}")  # true is not 1
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"{label}: {shown(written)} is not {describe(annotation)}")
    try:
        return TypeAdapter(annotation, config=_FINITE).validate_python(value)
    except ValidationError as error:
        problem = error.errors()[0]
        if problem["type"] in _CONSTRAINTS:  # a range: the model's own words
            message = str(problem["msg"]).removeprefix("Value error, ")
            message = message[0].lower() + message[1:]
            raise InputError(f"{label}: {message}, got {shown(written)}") from None
        raise InputError(f"{label}: {shown(written)} is not {describe(annotation)}") from None


_CONSTRAINTS = ("greater_than", "greater_than_equal", "less_than", "less_than_equal", "value_error")


# --------------------------------------------------------------------------------- FIELD=VALUE
def split_assignment(assignment: str, settings: Mapping[str, Any], option: str) -> tuple[str, str]:
    """(FIELD, VALUE) of ``FIELD=VALUE``, both stripped; refused unless FIELD is one of ``settings``."""
    name, sep, text = assignment.partition("=")
    name = name.strip()
    if not sep or name not in settings:
        known = ", ".join(sorted(settings))
        raise InputError(f"{option} {shown(assignment)}: expected FIELD=VALUE with FIELD one of {known}")
    return name, text.strip()


def parse_assignments(assignments: Sequence[str], settings: Mapping[str, Any], option: str) -> dict[str, Any]:
    """``FIELD=VALUE`` assignments (``option`` is the command-line option they came with, for errors),
    each VALUE read and checked against its field's type in ``settings``; the last of a field wins."""
    values: dict[str, Any] = {}
    for assignment in assignments:
        name, text = split_assignment(assignment, settings, option)
        label = f"{option} {name}"
        values[name] = check_value(read_value(text, label), settings[name], label, text)
    return values


def check_values(values: Mapping[str, object], settings: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Settings already read (a YAML mapping: a sweep spec's ``fixed`` and ``parameters``), each checked
    against its field's type as an assignment's VALUE is; ``prefix`` names their section in errors."""
    checked = {}
    for name, value in values.items():
        if name not in settings:
            known = ", ".join(sorted(settings))
            raise InputError(f"{prefix}{name}: unknown setting (known: {known})")
        checked[name] = check_value(value, settings[name], f"{prefix}{name}")
    return checked


def validated_model(cls: type, data: Mapping[str, Any], option: str) -> Any:
    """A pydantic model from ``data`` (settings already checked one by one): the checks that span fields
    (a blackout's start before its end) refused in one line naming the option and the field."""
    try:
        return cls.model_validate(dict(data))  # type: ignore[attr-defined]
    except ValidationError as error:
        first = error.errors()[0]
        message = str(first["msg"]).removeprefix("Value error, ")
        if not first["loc"]:  # a check across fields: its message names them
            raise InputError(f"{option}: {message}") from None
        where = ".".join(str(p) for p in first["loc"])
        raise InputError(f"{option} {where}: {message} (got {shown(first.get('input'))})") from None
