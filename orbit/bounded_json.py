"""JSON from peers and files that cannot break its reader.

Python's ``json`` recurses per nesting level (a 200 kB ``[[[...]]]`` raises RecursionError),
converts integers of any length (over 4,300 digits raise ValueError, shorter ones turn into
floats that overflow later) and reads any size. Everything a peer sends (operator replies, the
console's MQTT and WebSocket messages) and every scene file is decoded here instead, with the
size bounded before parsing, number lengths while parsing and the nesting depth after, so the
only error is a :class:`JSONLimitError` (a ValueError) that says what was wrong.
"""

from __future__ import annotations

import json
import math
from typing import Any

MAX_NUMBER_CHARS = 40
"""Longest number literal accepted: a float64 needs 17 significant digits and an exponent."""


class JSONLimitError(ValueError):
    """A document refused before or while decoding; the message names the limit or the fault."""


def nesting_depth(doc: Any) -> int:
    """How deeply arrays and objects nest in a decoded document (a scalar: 0), without
    recursion."""
    deepest, stack = 0, [(doc, 1)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, dict | list):
            deepest = max(deepest, depth)
            stack.extend(
                (child, depth + 1) for child in (node.values() if isinstance(node, dict) else node)
            )
    return deepest


def _int(text: str) -> int:
    if len(text) > MAX_NUMBER_CHARS:
        raise JSONLimitError(f"a number of {len(text)} digits (at most {MAX_NUMBER_CHARS})")
    return int(text)


def _float(text: str) -> float:
    if len(text) > MAX_NUMBER_CHARS:
        raise JSONLimitError(f"a number of {len(text)} characters (at most {MAX_NUMBER_CHARS})")
    value = float(text)
    if not math.isfinite(value):
        raise JSONLimitError(f"a number out of range: {text}")
    return value


def _constant(name: str) -> Any:
    raise JSONLimitError(f"non-standard constant {name}")


def loads(data: bytes | str, *, max_bytes: int, max_depth: int) -> Any:
    """Decode ``data`` as strict JSON (no NaN or Infinity), refusing more than ``max_bytes``,
    nesting deeper than ``max_depth`` and number literals over :data:`MAX_NUMBER_CHARS`."""
    raw = data.encode("utf-8", errors="surrogatepass") if isinstance(data, str) else bytes(data)
    if len(raw) > max_bytes:
        raise JSONLimitError(f"{len(raw)} bytes (at most {max_bytes})")
    try:
        text = raw.decode("utf-8")
        doc = json.loads(text, parse_int=_int, parse_float=_float, parse_constant=_constant)
    except UnicodeDecodeError as exc:
        raise JSONLimitError(f"not UTF-8 ({exc.reason})") from exc
    except JSONLimitError:
        raise
    except RecursionError:  # the C decoder checks its recursion: caught, nothing is broken
        raise JSONLimitError(f"nested too deep (at most {max_depth})") from None
    except ValueError as exc:  # JSONDecodeError is a ValueError
        raise JSONLimitError(str(exc)) from exc
    depth = nesting_depth(doc)
    if depth > max_depth:
        raise JSONLimitError(f"nested {depth} deep (at most {max_depth})")
    return doc


__all__ = ["MAX_NUMBER_CHARS", "JSONLimitError", "loads", "nesting_depth"]
