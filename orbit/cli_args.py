"""Argument parsing shared by every ``curiosity`` command: value types that fail with a
one-line message naming the problem, and flags generated from a component's frozen config
dataclass, so that the dataclass stays the single source of each default and help text.

A generated flag defaults to None ("not given"), and :func:`given_values` collects only the
flags that were given: the command then builds its config from those, over a stored config
(``train --resume``) or over the dataclass defaults. ``--help`` shows each field's default and
the first sentence of its docstring, read from the dataclass's source, so nothing is copied.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import itertools
import textwrap
from collections.abc import Callable, Iterable
from typing import Any


def _int_at_least(text: str, low: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected a {what} integer, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int_at_least(text, 0, "non-negative")


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _int_at_least(text, 1, "positive")


def parse_range(text: str) -> tuple[int, int]:
    """argparse type: ``"12"`` -> (12, 12); ``"10-15"`` -> (10, 15)."""
    try:
        lo, _, hi = text.partition("-")
        bounds = (int(lo), int(hi) if hi else int(lo))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or A-B, got {text!r}") from None
    if bounds[0] < 0 or bounds[1] < bounds[0]:
        raise argparse.ArgumentTypeError(f"expected 0 <= A <= B, got {text!r}")
    return bounds


def split_names(text: str) -> tuple[str, ...]:
    """The names of a comma-separated list, blanks dropped (possibly none)."""
    return tuple(n.strip() for n in text.split(",") if n.strip())


def parse_names(text: str) -> tuple[str, ...]:
    """argparse type: a comma-separated list of at least one name, e.g. ``ask2stay20gap10``."""
    names = split_names(text)
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated names, got {text!r}")
    return names


def _numbers(text: str, cast: Callable[[str], Any], what: str) -> tuple[Any, ...]:
    """A comma-separated list of ``cast`` values, possibly empty; ArgumentTypeError naming
    ``what`` was expected."""
    try:
        return tuple(cast(n) for n in split_names(text))
    except ValueError:
        message = f"expected comma-separated {what}, got {text!r}"
        raise argparse.ArgumentTypeError(message) from None


def parse_floats(text: str) -> tuple[float, ...]:
    """argparse type: a comma-separated list of numbers, possibly empty (``--averages ''``)."""
    return _numbers(text, float, "numbers")


def parse_ints(text: str) -> tuple[int, ...]:
    """argparse type: a comma-separated list of whole numbers, possibly empty."""
    return _numbers(text, int, "whole numbers")


def parse_bool(text: str) -> bool:
    """argparse type: yes/no, true/false, on/off or 1/0."""
    value = {"yes": True, "true": True, "on": True, "1": True,
             "no": False, "false": False, "off": False, "0": False}.get(text.lower())  # fmt: skip
    if value is None:
        raise argparse.ArgumentTypeError(f"expected yes or no, got {text!r}")
    return value


def port(text: str) -> int:
    """argparse type: a TCP/UDP port number, 0 meaning any free one."""
    value = _int_at_least(text, 0, "non-negative")
    if value > 65535:
        raise argparse.ArgumentTypeError(f"port must be in [0, 65535] (0: any free), got {value}")
    return value


def host_port(text: str) -> tuple[str, int]:
    """argparse type: ``HOST:PORT`` (``mqtt://`` allowed in front; no host: 127.0.0.1)."""
    host, _, number = text.removeprefix("mqtt://").rpartition(":")
    try:
        return host or "127.0.0.1", int(number)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}") from None


TYPES: dict[str, Callable[[str], Any]] = {
    "int": int,
    "float": float,
    "bool": parse_bool,
    "str": str,
    "int | None": int,
    "float | None": float,
    "str | None": str,
    "tuple[int, int]": parse_range,
    "tuple[str, ...]": parse_names,
    "tuple[float, ...]": parse_floats,
    "tuple[int, ...]": parse_ints,
}
"""argparse types by a field's annotation (the configs use ``from __future__ import
annotations``, so annotations are these strings)."""


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Each field's docstring (the string literal after it in the class body), by name."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, after in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _first_sentence(text: str) -> str:
    head, dot, _ = text.partition(". ")
    return (head + dot).rstrip(". ").replace("%", "%%") or "see the config's docs"


def _shown(value: Any) -> str:
    if isinstance(value, tuple):
        sep = "-" if len(value) == 2 and all(isinstance(v, int) for v in value) else ","
        return sep.join(map(str, value)) or "none"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return "none" if value is None else str(value)


def flag_of(name: str) -> str:
    """The flag of a config field: ``n_envs`` -> ``--n-envs``."""
    return "--" + name.replace("_", "-")


def add_config_flags(
    parser: argparse.ArgumentParser,
    cls: type,
    names: Iterable[str],
    types: dict[str, Callable[[str], Any]] | None = None,
    flags: dict[str, str] | None = None,
) -> None:
    """One flag per named field of the dataclass ``cls``, each defaulting to None; ``types``
    overrides the annotation's type (e.g. ``positive_int`` for a count), ``flags`` the flag's
    name (e.g. ``--standoff`` for ``distance_m``)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    docs = field_docs(cls)
    for name in names:
        f = fields[name]
        missing = f.default is dataclasses.MISSING
        default = f.default_factory() if missing else f.default  # type: ignore[misc]
        kind = (types or {}).get(name) or TYPES[str(f.type)]
        text = f"{_first_sentence(docs.get(name, ''))} (default {_shown(default)})"
        flag = (flags or {}).get(name) or flag_of(name)
        metavar = flag.removeprefix("--").upper().replace("-", "_")
        parser.add_argument(flag, dest=name, type=kind, default=None, metavar=metavar, help=text)


def given_values(args: argparse.Namespace, names: Iterable[str]) -> dict[str, Any]:
    """The config fields whose flags were given."""
    return {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}


def config_error(
    parser: argparse.ArgumentParser,
    exc: ValueError,
    names: Iterable[str],
    flags: dict[str, str] | None = None,
) -> None:
    """Report a config's ValueError as an argument error naming the flag at fault (config
    messages start with the field's name, e.g. "budget must be >= 1", or with
    ``Class.field``)."""
    field = str(exc).split(" ", 1)[0].rsplit(".", 1)[-1]
    flag = ((flags or {}).get(field) or flag_of(field)) if field in set(names) else "options"
    parser.error(f"{flag}: {exc}")


__all__ = [
    "add_config_flags",
    "config_error",
    "field_docs",
    "given_values",
    "host_port",
    "non_negative_int",
    "parse_bool",
    "parse_floats",
    "parse_names",
    "parse_range",
    "port",
    "positive_int",
    "split_names",
]
